from pathlib import Path

import pytest

from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_dir

ROOT = Path(__file__).resolve().parents[1]
FAILSAFE_DATA = data_dir("failsafe")  # the daemon's shipped defaults (failsafe/data/)
SITL_DATA = data_dir("sitl")  # the SITL's config, scenarios and starts (sitl/data/)


@pytest.fixture(scope="session")
def paper_airframe():
    return load_airframe(FAILSAFE_DATA / "airframes" / "paper.toml")


@pytest.fixture(scope="session")
def paper_x_airframe():
    return load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")
