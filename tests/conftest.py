from pathlib import Path

import pytest

from failsafe.model.airframe import load_airframe

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"


@pytest.fixture(scope="session")
def paper_airframe():
    return load_airframe(CONFIG / "airframes" / "paper.toml")


@pytest.fixture(scope="session")
def paper_x_airframe():
    return load_airframe(CONFIG / "airframes" / "paper_x.toml")
