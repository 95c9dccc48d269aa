import os
from pathlib import Path

import pytest

from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_dir
from sitl.harness.processes import free_udp_ports

from .daemon_proc import DaemonProcess, Vehicle

ROOT = Path(__file__).resolve().parents[1]
FAILSAFE_DATA = data_dir("failsafe")  # the daemon's shipped defaults (failsafe/data/)
SITL_DATA = data_dir("sitl")  # the SITL's config, scenarios and starts (sitl/data/)


@pytest.fixture(scope="session")
def paper_airframe():
    return load_airframe(FAILSAFE_DATA / "airframes" / "paper.toml")


@pytest.fixture(scope="session")
def paper_x_airframe():
    return load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")


@pytest.fixture
def daemon(tmp_path):
    """The real daemon on a free port and a healthy vehicle it has found; both always torn down."""
    (port,) = free_udp_ports(1)
    proc = DaemonProcess(port, tmp_path / "x.tlog")
    vehicle = None
    try:
        proc.start()
        vehicle = Vehicle(port)
        vehicle.take_off(proc)
        yield proc, vehicle
    finally:
        proc.stop()
        if vehicle is not None:
            vehicle.close()


@pytest.fixture(scope="module")
def mavsdk_system(px4):
    """One MAVSDK client for the module's real PX4 (its ``px4`` fixture): PX4's onboard link answers the first peer
    that talked to it."""
    import asyncio

    from mavsdk import log_subscribe
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    log_subscribe(lambda level, msg, file, line: True)

    async def connect():
        drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await drone.add_any_connection(px4.mavlink_url)
        return drone, await drone.first_autopilot(timeout_s=30.0)

    drone, system = asyncio.run(connect())
    assert system is not None, "MAVSDK did not discover PX4"
    yield system


# ---- workers (make check runs pytest -n 2, make test -n 3): real-time tests run alone --------------------------
def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "exclusive: a real-time test whose timing the other worker's load would distort; under pytest-xdist it "
        "waits until no other test runs, and no other test starts until it ends",
    )


@pytest.fixture(autouse=True)
def _exclusive_or_shared(request, tmp_path_factory):
    """Under xdist every test holds a shared lock on one file for its run, an ``exclusive`` test an exclusive one
    (a readers-writer lock across the worker processes); without xdist nothing is locked."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield
        return
    import fcntl

    path = tmp_path_factory.getbasetemp().parent / "exclusive.lock"  # the workers' basetemps share this parent
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX if request.node.get_closest_marker("exclusive") else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


# the longest modules first (booted firmware, real-time flights): the workers then end together instead of one
# waiting for the other's last long file; within a module the order is kept
LONGEST_FIRST = ("test_px4_dds_daemon", "test_ardupilot_failsafe", "test_px4_sitl", "test_ardupilot_sitl", "test_wheel",
                 "test_loopback", "test_relay", "test_montecarlo", "test_readme_commands", "test_bound", "test_daemon_input",
                 "test_sitl_process", "test_operator")  # fmt: skip


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__.rpartition(".")[2], len(rank)))
