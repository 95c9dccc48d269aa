"""What the operator sees (issue 12): the GCS hears the failsafe through the vehicle.

The real ``sitl run`` and ``failsafe run`` processes on loopback UDP, with a plain
pymavlink peer on the SITL's GCS link playing the ground station.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from failsafe import __version__
from failsafe.adapters.px4_mavlink import overrides_refused
from failsafe.core import events as ev
from failsafe.mavlink import dialect as d
from failsafe.mavlink.codec import statustext_chunks
from sitl.harness.processes import free_udp_ports
from tests.sitl_proc import ROOT, MavClient, SitlProcess

from .conftest import FAILSAFE_DATA, SITL_DATA
from .daemon_proc import CoreLink, DaemonProcess, Vehicle

BIN = Path(sys.executable).parent  # the console scripts of the environment running the tests
HOVER = str(SITL_DATA / "starts" / "hover.toml")
DAEMON_COMPONENT = 191


def _gcs_texts(msgs, component: int) -> list[tuple[int, str]]:
    """(severity, text) of the STATUSTEXTs from ``component``, MAVLink 2 chunks joined."""
    out, parts = [], {}
    for m in msgs:
        if m.get_type() != "STATUSTEXT" or m.get_srcComponent() != component:
            continue
        if m.id == 0:
            out.append((m.severity, m.text))
            continue
        parts.setdefault(m.id, []).append((m.chunk_seq, m.text))
        if len(m.text) < 50:
            out.append((m.severity, "".join(t for _, t in sorted(parts.pop(m.id)))))
    return out


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """One real flight: ``sitl run`` hovering at 10 m and ``failsafe run`` in lockstep; a pymavlink
    GCS on the SITL's GCS port injects motor 2's failure and listens until the failsafe is done."""
    tmp = tmp_path_factory.mktemp("flight")
    (dport,) = free_udp_ports(1)
    daemon = DaemonProcess(dport, tmp / "failsafe.tlog")
    daemon.cmd += ["--lockstep", "--name", "hover10_motor2"]
    sitl = SitlProcess("--lockstep", "--start", HOVER, "--param", "SYS_FAILURE_EN=1",
                       onboard_remote=dport, gcs_remote=free_udp_ports(1)[0])  # fmt: skip
    gcs = MavClient(system_id=255, component_id=190)
    gcs.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # lockstep runs ~10x real time: keep every frame
    seen: list = []
    try:
        daemon.start()
        sitl.start()
        gcs.connect(sitl.gcs_port)
        gcs.heartbeat()
        daemon.wait_event("vehicle_found", timeout=20)
        time.sleep(0.5)
        ack = gcs.command(d.MAV_CMD_INJECT_FAILURE, 101, 1, 2, seen=seen)
        assert ack.result == d.MAV_RESULT_ACCEPTED
        beat = time.monotonic()
        end = beat + 120  # wall; about 25 s unloaded, lockstep slows down on a busy machine
        done = False
        while time.monotonic() < end and not done:
            # keep only the STATUSTEXTs: the 100 Hz streams would make every pass slower and the socket overflow
            new = [m for m in gcs.recv(0.5) if m.get_type() == "STATUSTEXT"]
            seen += new
            done = any(m.get_srcComponent() == DAEMON_COMPONENT and m.text.startswith("Failsafe done") for m in new)
            if time.monotonic() - beat > 1.0:
                beat = time.monotonic()
                gcs.heartbeat()
    finally:
        sitl.stop()
        daemon.stop()
        gcs.close()
    return {"seen": seen, "daemon": daemon, "sitl": sitl, "tlog": tmp / "failsafe.tlog"}


@pytest.mark.slow
def test_gcs_hears_the_failsafe_sequence_for_an_injected_failure(flight):
    """The daemon's STATUSTEXTs reach the GCS, forwarded by the vehicle as PX4 forwards a companion's, in order."""
    seen, daemon, sitl = flight["seen"], flight["daemon"], flight["sitl"]
    said = _gcs_texts(seen, DAEMON_COMPONENT)
    texts = [t for _, t in said]
    steps = [
        "Failsafe: motor 2 stopped",
        "Failsafe engaged: motors 2+",
        "Failsafe landing at",
        "Failsafe touchdown",
        "Failsafe done",
    ]
    # the daemon's first STATUSTEXT on the wire says which build guards the vehicle (read from its flight log: the GCS
    # may join the SITL's GCS link after it was forwarded)
    from failsafe.daemon.tlog import HEADER_PREFIX, read_tlog

    sent = [m.text for _, m in read_tlog(flight["tlog"]) if m.get_type() == "STATUSTEXT"
            and m.get_srcComponent() == DAEMON_COMPONENT and not m.text.startswith(HEADER_PREFIX)]  # fmt: skip
    assert sent[0] == f"Failsafe {__version__} monitoring (reduced_attitude)", sent[:3]
    where = [next((i for i, t in enumerate(texts) if t.startswith(s)), None) for s in steps]
    assert None not in where and where == sorted(where), (texts, [e["event"] for e in daemon.events()], sitl.log_text()[-1500:])
    sev = dict((t, s) for s, t in said)
    assert sev[texts[where[0]]] == d.MAV_SEVERITY_CRITICAL and sev[texts[where[4]]] == d.MAV_SEVERITY_NOTICE
    assert "ETA" in texts[where[2]]
    # the vehicle's own STATUSTEXT about the failure came first, from the autopilot component
    assert any("otor 2" in t for _, t in _gcs_texts(seen, 1)), _gcs_texts(seen, 1)
    # nothing said the daemon was blind: it heard the vehicle and its ESCs
    assert not any(e["event"] in ("no_vehicle", "no_esc_telemetry", "overrides_unsupported") for e in daemon.events())


@pytest.mark.slow
def test_failsafe_plot_title_names_flight_controller_airframe_and_outcome(flight, tmp_path):
    from failsafe.tools.logs import record_from_tlog
    from failsafe.tools.plots import plot_fig3

    record, title = record_from_tlog(flight["tlog"])
    assert title.startswith("hover10_motor2: reduced_attitude on paper_x, landed ("), title
    # the figure: its title, the labelled 3-D axes and the two propeller curves drawn differently
    (svg,) = plot_fig3(record, tmp_path, title=title, fmt="svg")
    text = svg.read_text()
    for label in (title.split(" (")[0], "x (north) [m]", "y (east) [m]", "altitude [m]", "propeller 4", "propeller 3"):
        assert label in text, label
    assert "stroke-dasharray" in text  # the second propeller is dashed over the first
    # and the command as a user runs it
    r = _run(str(BIN / "failsafe"), "plot", str(flight["tlog"]), "--out", str(tmp_path / "png"))
    assert r.returncode == 0 and (tmp_path / "png" / "fig3.png").stat().st_size > 20_000, r.stderr


def test_gcs_text_covers_every_step_and_names_the_reason():
    assert ev.Detected(3, "propeller_loss", "rpm_high", 1.0).gcs_text() == (
        d.MAV_SEVERITY_CRITICAL, "Failsafe: motor 3 propeller lost (rpm high)")  # fmt: skip
    sev, text = ev.Aborted("vehicle disarmed during landing").gcs_text()
    assert sev == d.MAV_SEVERITY_CRITICAL and text.endswith("vehicle disarmed during landing")
    assert ev.Planned([1.24, -0.3, 0.0], 9.6, 5.0, 2, [0, 0, -5.0], [0, 0, 0]).gcs_text()[1] == (
        "Failsafe landing at N+1.2 E-0.3 m, ETA 10 s")  # fmt: skip
    assert ev.VehicleFound("127.0.0.1:14580", __version__, "reduced_attitude").gcs_text() == (
        d.MAV_SEVERITY_INFO, f"Failsafe {__version__} monitoring (reduced_attitude)")  # fmt: skip
    assert ev.Monitoring("vehicle armed again").gcs_text() is None  # not every event is the GCS's
    # the core's severities are MAVLink's (the core does not import pymavlink)
    for name in ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO"):
        assert getattr(ev, f"SEVERITY_{name}") == getattr(d, f"MAV_SEVERITY_{name}")
    chunks = statustext_chunks("x" * 120, 7)
    assert [(i, s, len(p)) for i, s, p in chunks] == [(7, 0, 50), (7, 1, 50), (7, 2, 20)]
    assert statustext_chunks("y" * 100, 8)[-1] == (8, 2, b"")  # an exact multiple of 50 ends with an empty chunk


def test_overrides_refused_by_px4_1_14_and_other_autopilots():
    px4 = d.MAV_AUTOPILOT_PX4
    assert overrides_refused(px4, (1 << 24) | (13 << 16) | (3 << 8) | 255) is None
    assert "v1.14.0" in overrides_refused(px4, (1 << 24) | (14 << 16) | 255)
    assert "ARDUPILOTMEGA" in overrides_refused(d.MAV_AUTOPILOT_ARDUPILOTMEGA, 4 << 24)


@pytest.mark.slow
def test_daemon_warns_when_no_vehicle_is_heard(tmp_path):
    """The real process: its blind-warning task runs on its own clock with nothing on the port."""
    daemon = DaemonProcess(free_udp_ports(1)[0], tmp_path / "f.tlog")
    try:
        daemon.start()
        ev = daemon.wait_event("no_vehicle", timeout=15)
    finally:
        daemon.stop()
    assert ev["silent_s"] >= 5.0 and "cannot be protected" in ev["note"] and ev["connect"].startswith("udpin://")


def test_daemon_warns_on_the_link_without_esc_telemetry_and_on_a_px4_that_refuses_overrides():
    """A vehicle that sends HEARTBEAT and state but no ESC telemetry, and says it is PX4 v1.14: the daemon's
    policy logs both and tells the GCS through the vehicle link (each once), and says when ESC telemetry returns."""
    v = CoreLink()
    v.status()
    assert v.events("vehicle_found")
    v.send(d.MAVLink_autopilot_version_message(0, (1 << 24) | (14 << 16) | 255, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                               0, 0, 0, [0] * 18))  # fmt: skip
    for k in range(700):  # 7 s of state samples, no ESC_STATUS / ESC_INFO
        if k % 100 == 0:
            v.status()
        v.t_us += 10_000
        for msg in (v.attitude(), v.position(), v.imu()):
            v.send(msg)
        v.advance(0.01)
    (ovr,) = v.events("overrides_unsupported")
    (esc,) = v.events("no_esc_telemetry")
    assert "v1.14" in ovr["autopilot"] and esc["silent_s"] >= 5.0
    said = _gcs_texts(v.received, DAEMON_COMPONENT)
    assert (d.MAV_SEVERITY_ERROR, "Failsafe inoperative: PX4 v1.14.0 (SET_ACTUATOR_CONTROL_TARGET was removed in v1.14) "
            "takes no actuator overrides") in said, said  # fmt: skip
    assert [t for s, t in said if "no ESC telemetry" in t] == ["Failsafe: no ESC telemetry for 5 s, IMU detection only"]
    assert esc["model_detector"] and "IMU model detector alone" in esc["note"]
    without = ev.NoEscTelemetry(5.0, False)  # with the model detector off, it is blind
    assert (
        without.gcs_text() == (d.MAV_SEVERITY_WARNING, "Failsafe blind: no ESC telemetry for 5 s")
        and "cannot be detected" in without.note
    )
    v.send(v.esc_status())
    v.advance(1.0)
    assert v.events("no_esc_telemetry_cleared")


# ---- logs that open in standard tools ------------------------------------------------------------
@pytest.fixture(scope="module")
def daemon_tlog(tmp_path_factory):
    """A .tlog the real daemon wrote while a vehicle peer sent it 0.5 s of hover telemetry."""
    tmp = tmp_path_factory.mktemp("tlog")
    (port,) = free_udp_ports(1)
    daemon = DaemonProcess(port, tmp / "failsafe.tlog")
    v = Vehicle(port)
    try:
        daemon.start()
        v.fly(0.5)
    finally:
        daemon.stop()
        v.close()
    return tmp / "failsafe.tlog"


def _run(*argv, timeout=120):
    return subprocess.run([*argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_plain_mavlogdump_does_not_know_esc_status(daemon_tlog):
    """The problem the documented route solves: pymavlink's dialects have no ESC_STATUS."""
    r = _run(str(BIN / "mavlogdump.py"), "--dialect", "common", str(daemon_tlog))
    assert r.returncode == 0, r.stderr
    assert "UNKNOWN_291" in r.stdout and "ESC_STATUS {" not in r.stdout


def test_failsafe_logdump_decodes_esc_status(daemon_tlog):
    r = _run(str(BIN / "failsafe"), "logdump", str(daemon_tlog), "--types", "ESC_STATUS")
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stdout.splitlines() if "ESC_STATUS" in x]
    assert len(lines) >= 20, r.stdout[-2000:]
    assert all("rpm : [" in x and "current : [" in x for x in lines), lines[:3]
    assert "UNKNOWN" not in r.stdout


def test_mavlogdump_csv_and_mavgraph_through_failsafe_mavtool(daemon_tlog, tmp_path):
    r = _run(str(BIN / "failsafe"), "mavtool", "mavlogdump.py", "--format", "csv", "--types", "ESC_STATUS", str(daemon_tlog))
    assert r.returncode == 0, r.stderr
    header, first = r.stdout.splitlines()[:2]
    assert header == "timestamp,ESC_STATUS.index,ESC_STATUS.time_usec,ESC_STATUS.rpm,ESC_STATUS.voltage,ESC_STATUS.current"
    assert first.split(",")[3].startswith("[") and int(first.split(",")[3].strip("[")) > 1000, first
    png = tmp_path / "rpm.png"
    r = _run(
        str(BIN / "failsafe"),
        "mavtool",
        "mavgraph.py",
        "--output",
        str(png),
        str(daemon_tlog),
        "ESC_STATUS.rpm[0]",
        "ESC_STATUS.rpm[1]",
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert png.stat().st_size > 5000


def test_logdump_missing_file_is_one_line(tmp_path):
    r = _run(str(BIN / "failsafe"), "logdump", str(tmp_path / "nope.tlog"))
    assert r.returncode == 1 and r.stderr.strip() == f"error: log {str(tmp_path / 'nope.tlog')!r}: no such file"


# ---- clean exits --------------------------------------------------------------------------------
def _closed_stdout(*argv):
    """Run ``argv`` with stdout a pipe whose reader is already gone (``| head`` that has finished)."""
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run([*argv], cwd=ROOT, stdout=w, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(w)
    return p


def test_failsafe_airframe_into_a_closed_pipe_is_one_line():
    p = _closed_stdout(str(BIN / "failsafe"), "airframe", "failsafe/data/airframes/paper.toml")
    assert p.returncode == 141, p.stderr
    assert p.stderr.strip() == "failsafe: output closed early (broken pipe), stopped"


def test_failsafe_plot_missing_file_is_one_line(tmp_path):
    r = _run(str(BIN / "failsafe"), "plot", str(tmp_path / "missing.tlog"), "--out", str(tmp_path))
    assert r.returncode == 1
    assert r.stderr.strip() == f"error: {tmp_path / 'missing.tlog'}: no such file"


# ---- failsafe airframe judges flyability ---------------------------------------------------------
def _variant(tmp_path, key: str, value: str):
    text = (FAILSAFE_DATA / "airframes" / "paper_x.toml").read_text()
    lines = [f"{key} = {value}" if line.startswith(f"{key} ") else line for line in text.splitlines()]
    path = tmp_path / f"{key}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_flyability_of_the_paper_vehicle_and_of_two_that_cannot_hover_as_birotors(tmp_path):
    from failsafe.model.airframe import load_airframe
    from failsafe.model.flyability import flyability, load_limits

    limits = load_limits(FAILSAFE_DATA / "flyability.toml")
    assert all(c.ok for c in flyability(load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml"), limits))
    slow = {c.name: c for c in flyability(load_airframe(_variant(tmp_path, "motor_speed_max_rad_s", "300.0")), limits)}
    assert not slow["quad_hover"].ok and "needs 404 rad/s" in slow["quad_hover"].text
    assert not slow["birotor_thrust_to_weight"].ok and "0.275" in slow["birotor_thrust_to_weight"].text
    heavy = {c.name: c for c in flyability(load_airframe(_variant(tmp_path, "mass_kg", "3.0")), limits)}
    assert not heavy["birotor_thrust_to_weight"].ok and "0.486" in heavy["birotor_thrust_to_weight"].text
    calm = {c.name: c for c in flyability(load_airframe(_variant(tmp_path, "drag_coeff_n_m_s2", "4e-7")), limits)}
    assert not calm["spin_equilibrium"].ok and "3.74 rad/s" in calm["spin_equilibrium"].text


@pytest.mark.parametrize(("key", "value", "reason"), [
    ("motor_speed_max_rad_s", "300.0", "quad hover needs 404 rad/s per motor, motor_speed_max_rad_s = 300"),
    ("mass_kg", "3.0", "birotor thrust-to-weight 0.486, needs >= 1.103"),
])  # fmt: skip
def test_failsafe_airframe_exits_1_with_the_reason(tmp_path, key, value, reason):
    r = _run(str(BIN / "failsafe"), "airframe", str(_variant(tmp_path, key, value)))
    assert r.returncode == 1, r.stdout
    (line,) = r.stderr.splitlines()
    assert line.startswith("error: airframe paper_x cannot hover as a birotor after a motor failure: ") and reason in line


def test_failsafe_airframe_passes_the_shipped_airframes():
    for name in ("paper.toml", "paper_x.toml"):
        r = _run(str(BIN / "failsafe"), "airframe", f"failsafe/data/airframes/{name}")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "can hover as a birotor after a motor failure" in r.stdout


def test_failsafe_design_runs_as_a_command():
    r = _run(str(BIN / "failsafe"), "design", "--airframe", "failsafe/data/airframes/paper.toml")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "stable over thrust 0.8-1.2 and mass +-10%: yes" in r.stdout


# ---- the SITL behaves like PX4 where a client notices ---------------------------------------------
@pytest.fixture
def px4_like(tmp_path):
    """The real ``sitl run`` (lockstep, no companion: as fast as it can) and a pymavlink GCS on its GCS port."""
    onboard_port, gcs_port = free_udp_ports(2)
    sitl = SitlProcess("--lockstep", onboard_remote=onboard_port, gcs_remote=gcs_port)
    gcs = MavClient(system_id=255, component_id=190)
    try:
        sitl.start()
        gcs.connect(sitl.gcs_port)
        gcs.heartbeat()
        yield sitl, gcs
    finally:
        sitl.stop()
        gcs.close()


def test_autopilot_version_is_px4_1_13_which_obeys_overrides(px4_like):
    _, gcs = px4_like
    seen = []
    ack = gcs.command(d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_AUTOPILOT_VERSION, seen=seen)
    assert ack.result == d.MAV_RESULT_ACCEPTED
    m = next((m for m in seen if m.get_type() == "AUTOPILOT_VERSION"), None) or gcs.wait("AUTOPILOT_VERSION")
    v = m.flight_sw_version
    assert (v >> 24, v >> 16 & 0xFF, v & 0xFF) == (1, 13, d.FIRMWARE_VERSION_TYPE_OFFICIAL)
    assert overrides_refused(d.MAV_AUTOPILOT_PX4, v) is None


def test_takeoff_5_as_mavproxy_sends_it_climbs_to_mis_takeoff_alt(px4_like):
    """MAVProxy's ``takeoff 5`` is NAV_TAKEOFF with param7 = 5 (AMSL, far below home): PX4 raises it
    to home + MIS_TAKEOFF_ALT and says so."""
    _, gcs = px4_like
    assert gcs.command(d.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == d.MAV_RESULT_ACCEPTED
    seen = []
    ack = gcs.command(d.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), 5.0, seen=seen)
    assert ack.result == d.MAV_RESULT_ACCEPTED
    m = gcs.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 2400, timeout=20, seen=seen)
    texts = [(m.severity, m.text) for m in seen if m.get_type() == "STATUSTEXT"]
    assert (d.MAV_SEVERITY_CRITICAL, "Using minimum takeoff altitude: 2.50 m") in texts, texts
    later = gcs.wait("GLOBAL_POSITION_INT", lambda x: x.time_boot_ms > m.time_boot_ms + 5000, timeout=20)
    assert abs(later.relative_alt - 2500) < 100  # holds MIS_TAKEOFF_ALT (mm)


def test_refusals_answer_at_once_with_names(px4_like):
    _, gcs = px4_like
    # a mode it does not fly: the refusal names it
    seen = []
    ack = gcs.command(d.MAV_CMD_DO_SET_MODE, d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4, seen=seen)
    assert ack.result == d.MAV_RESULT_DENIED
    text = gcs.wait("STATUSTEXT", lambda m: "not supported" in m.text, seen=seen).text
    assert text.startswith("Mode AUTO.MISSION (4/4) not supported"), text
    # an out-of-range parameter: PARAM_ERROR, then PARAM_VALUE with the unchanged value
    gcs.drain()
    gcs.send(d.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 500.0, d.MAV_PARAM_TYPE_REAL32))
    got = []
    gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", timeout=3, seen=got)
    err = [m for m in got if m.get_type() == "PARAM_ERROR"]
    assert [(m.param_id, m.error) for m in err] == [("MIS_TAKEOFF_ALT", d.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)]
    assert got[-1].param_value == pytest.approx(2.5)
    # missions and fences: refused explicitly, downloads are empty
    for mtype in (d.MAV_MISSION_TYPE_MISSION, d.MAV_MISSION_TYPE_FENCE):
        gcs.send(d.MAVLink_mission_count_message(1, 1, 3, mtype), drain=True)
        ack = gcs.wait("MISSION_ACK", timeout=3)
        assert (ack.type, ack.mission_type) == (d.MAV_MISSION_UNSUPPORTED, mtype)
        gcs.send(d.MAVLink_mission_request_list_message(1, 1, mtype), drain=True)
        count = gcs.wait("MISSION_COUNT", timeout=3)
        assert (count.count, count.mission_type) == (0, mtype)


def test_gps_raw_int_reports_a_fix(px4_like):
    _, gcs = px4_like
    m = gcs.wait("GPS_RAW_INT", timeout=10)
    assert m.fix_type == d.GPS_FIX_TYPE_3D_FIX and m.satellites_visible >= 6 and m.lat != 0 and m.eph < 200


def test_auto_disarm_after_landing_outside_land_mode():
    """COM_DISARM_LAND: landed in OFFBOARD (a companion flew it down) and left armed, it disarms 2 s later."""
    import dataclasses

    from sitl.model.config import load_sitl_config, load_start
    from sitl.vehicle.core import Vehicle as SimVehicle

    cfg = load_sitl_config(SITL_DATA / "sitl.toml")
    start = dataclasses.replace(load_start(SITL_DATA / "starts" / "hover.toml"), pos_ned_m=(0.0, 0.0, -0.5))
    v = SimVehicle(cfg.replace(start=start))
    low = (0.62,) * 4  # 93 % of the hover thrust: it sinks onto the ground at about 0.7 m/s
    v.set_override(low)
    assert v.set_mode("offboard").ok
    landed_t = None
    for _ in range(1000):
        v.set_override(low)
        v.step()
        if landed_t is None and v.touchdowns:
            landed_t = v.touchdowns[-1]["t_s"]
        if not v.armed:
            break
    assert landed_t is not None and v.touchdowns[-1]["outcome"] == "landed"
    assert not v.armed and v.t_s - landed_t == pytest.approx(2.0, abs=0.02)
    assert any(e.text == "Disarmed by landing (COM_DISARM_LAND 2 s)" for e in v.drain_events())


@pytest.mark.slow
def test_mavsdk_gets_value_out_of_range_for_a_refused_param():
    import asyncio

    from mavsdk import log_subscribe
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.param import ParamAsync, ParamError

    log_subscribe(lambda level, msg, file, line: True)

    async def go(port):
        drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:  # destroyed here, in its loop: left to the garbage collector it aborts a later test's process
            await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await drone.first_autopilot(timeout_s=15.0)
            t0 = time.monotonic()
            with pytest.raises(ParamError) as err:
                await ParamAsync(system).set_param_float("MIS_TAKEOFF_ALT", 500.0)
            return str(err.value), time.monotonic() - t0
        finally:
            drone.destroy()

    onboard_port, gcs_port = free_udp_ports(2)
    with SitlProcess("--speed", "1", onboard_remote=onboard_port, gcs_remote=gcs_port):
        text, took_s = asyncio.run(go(gcs_port))
    assert text.startswith("VALUE_OUT_OF_RANGE") and took_s < 1.0, (text, took_s)


# ---- clean exits and progress ---------------------------------------------------------------------
def ctrl_c_as_at_a_terminal():
    """In the child before exec: SIGINT as a terminal leaves it.  A test run started in the
    background of a non-interactive shell (``cmd &``) inherits SIGINT ignored, and Python then
    keeps ignoring it, as it should (this made these tests fail in such a run)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("delay_s", [0.3, 2.5])
def test_ctrl_c_in_sitl_run_is_one_line_and_exit_130(delay_s):
    """Early (during the imports) or while it serves: one line on stderr, exit 130, no traceback."""
    p = subprocess.Popen([str(BIN / "sitl"), "run", "--onboard-bind", "127.0.0.1:0", "--gcs-bind", "127.0.0.1:0"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=ctrl_c_as_at_a_terminal)  # fmt: skip
    try:
        time.sleep(delay_s)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "sitl: interrupted (SIGINT)", err


def test_failsafe_run_logs_sigint_as_sigint_and_exits_130(tmp_path):
    daemon = DaemonProcess(free_udp_ports(1)[0], tmp_path / "f.tlog")
    try:
        daemon.start()
        daemon.proc.send_signal(signal.SIGINT)
        daemon.proc.wait(10)
    finally:
        daemon.stop()
    assert daemon.proc.returncode == 130
    (ev,) = daemon.events("shutdown")
    assert ev["reason"] == "SIGINT"
    assert "Traceback" not in daemon.log_text()


@pytest.mark.exclusive  # real time: a loopback take-off under MAVSDK (timed out beside a solve in the CI run of 82d7445)
@pytest.mark.slow
def test_ctrl_c_in_sitl_scenario_stops_the_children(tmp_path):
    """Ctrl-C in a loopback scenario while MAVSDK takes off: one line, exit 130, sitl and failsafe stopped."""
    work = tmp_path / "work"
    p = subprocess.Popen([str(BIN / "sitl"), "scenario", "sitl/data/scenarios/hover_failure.toml", "--work-dir", str(work)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=ctrl_c_as_at_a_terminal)  # fmt: skip
    try:
        end = time.monotonic() + 60
        while not (work / "failsafe.jsonl").exists() or '"started"' not in (work / "failsafe.jsonl").read_text():
            assert time.monotonic() < end and p.poll() is None
            time.sleep(0.1)
        children = [pid for pid in _pids_with(str(work)) if pid != p.pid]
        assert len(children) == 2, children  # sitl run and failsafe run
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines() == ["sitl: interrupted (SIGINT)"], err
    time.sleep(0.5)
    assert not [pid for pid in children if _alive(pid)], children


def _pids_with(text: str) -> list[int]:
    out = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if text in (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    out.append(int(proc.name))
            except OSError:
                continue
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("cmd", [["scenario", "sitl/data/scenarios/case_a.toml", "--offline"], ["run"],
                                 ["min-altitude", "sitl/data/scenarios/hover_failure.toml"]])  # fmt: skip
def test_negative_seed_names_the_flag(cmd):
    r = _run(str(BIN / "sitl"), *cmd, "--seed", "-5")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].endswith("error: argument --seed: -5 is out of range (allowed: 0..4294967295)")


def test_sitl_table_shows_a_counter_each_result_and_an_eta(tmp_path):
    (tmp_path / "case_a.toml").symlink_to(SITL_DATA / "scenarios" / "case_a.toml")
    r = _run(str(BIN / "sitl"), "table", "--scenarios", str(tmp_path))
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stdout.splitlines() if x.startswith("[")]
    assert [x.split("]")[0] + "]" for x in lines] == ["[1/4]", "[2/4]", "[3/4]", "[4/4]"]
    assert "case_a (offline) reduced_attitude, physical: landed" in lines[2] and "ETA" in lines[0]
    assert lines[-1].endswith("ETA done)")


def test_case_b_yaw_rate_never_settles_and_says_so():
    from sitl.harness.offline import run_offline
    from sitl.harness.scenario import load_scenario

    r, _ = run_offline(load_scenario(SITL_DATA / "scenarios" / "case_b.toml"))
    assert r["yaw_rate_settling_s"] is None and r["yaw_rate_settled"] is False
    a, _ = run_offline(load_scenario(SITL_DATA / "scenarios" / "case_a.toml"))
    assert a["yaw_rate_settled"] is True and a["yaw_rate_settling_s"] <= 1.0
