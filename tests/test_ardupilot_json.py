"""The JSON physics backend for ArduPilot SITL: protocol, lockstep, PWM map, motor order, parameters.

The protocol facts are those of ArduPilot's libraries/SITL/SIM_JSON.cpp (../shared/ardupilot/reference/).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from failsafe.model.specs import ConfigError
from sitl.backends.ardupilot_json import (
    PACKET_16,
    PACKET_32,
    JsonPhysics,
    PacketError,
    ServoPacket,
    load_backend_config,
    parse_servo_packet,
)
from sitl.backends.external import output_map
from sitl.model.sensors import NoiseConfig

from .conftest import SITL_DATA

ROOT = Path(__file__).resolve().parents[1]
PARM = SITL_DATA / "ardupilot" / "birotor_quad.parm"


@pytest.fixture(scope="module")
def cfg():
    return load_backend_config()


def quiet_core(cfg, airframe=None) -> JsonPhysics:
    sitl = cfg.load_sitl()
    sitl = sitl.replace(noise=NoiseConfig(0.0, 0.0, 0.0, 0.0, 0.0))
    return JsonPhysics(cfg, sitl, airframe or cfg.load_airframe())


def packet(frame: int, pwm=1000, rate: int = 1200, n: int = 16) -> ServoPacket:
    pwms = tuple(pwm) + (0,) * (n - len(pwm)) if isinstance(pwm, tuple) else (pwm,) * n
    return ServoPacket(rate, frame, pwms)


# SIM_JSON.cpp's parser: strstr(section), skip strlen(section)+1, strstr(key), skip strlen(key)+2,
# then sscanf "[%f, %f, %f]" (or a number for the timestamp); the last complete line is parsed.
def parse_like_sim_json(reply: bytes) -> dict:
    text = reply.decode()
    assert text.startswith("\n") and text.endswith("\n"), "a line must be preceded and terminated by a newline"
    line = text.strip("\n")
    assert " " not in line, "no spaces: the parser skips exactly strlen(key)+2 characters"
    out = {}
    for section, key, n in (
        ("", "timestamp", 1),
        ("imu", "gyro", 3),
        ("imu", "accel_body", 3),
        ("", "position", 3),
        ("", "velocity", 3),
        ("", "quaternion", 4),
    ):
        p = line.find(section) + len(section) + 1 if section else 1
        k = line.find(key, p)
        assert k >= 0, key
        rest = line[k + len(key) + 2 :]
        if n == 1:
            out[key] = float(re.match(r"[-+0-9.eE]+", rest).group(0))
        else:
            assert rest.startswith("["), (key, rest[:20])
            out[key] = [float(v) for v in rest[1 : rest.index("]")].split(",")]
            assert len(out[key]) == n
    assert json.loads(line).keys() >= {"timestamp", "imu", "position", "velocity", "quaternion"}
    return out


def test_servo_packets_16_and_32_channels_and_bad_ones():
    p = parse_servo_packet(PACKET_16.pack(18458, 1200, 7, *range(1000, 1016)))
    assert (p.frame_rate_hz, p.frame_count, p.pwm_us[:3], len(p.pwm_us)) == (1200, 7, (1000, 1001, 1002), 16)
    p = parse_servo_packet(PACKET_32.pack(29569, 400, 9, *range(1100, 1132)))
    assert (p.frame_rate_hz, p.frame_count, len(p.pwm_us), p.pwm_us[31]) == (400, 9, 32, 1131)
    with pytest.raises(PacketError, match="magic 1234"):
        parse_servo_packet(struct.pack("<HHI16H", 1234, 1200, 0, *[1000] * 16))
    with pytest.raises(PacketError, match="has 38 bytes"):
        parse_servo_packet(PACKET_16.pack(18458, 1200, 0, *[1000] * 16)[:-2])
    with pytest.raises(PacketError, match="frame_rate 50 Hz"):
        parse_servo_packet(PACKET_16.pack(18458, 50, 0, *[1000] * 16))
    with pytest.raises(PacketError, match="0 bytes"):
        parse_servo_packet(b"")


def test_lockstep_repeats_steps_and_resets(cfg):
    core = quiet_core(cfg)
    r0 = core.handle(packet(0))
    assert parse_like_sim_json(r0)["timestamp"] == 0.0
    assert core.handle(packet(0)) == r0, "a repeated frame_count gets the same reply"
    r1 = core.handle(packet(1))
    assert parse_like_sim_json(r1)["timestamp"] == pytest.approx(1 / 1200, abs=1e-9)
    assert core.handle(packet(1)) == r1 and core.counters["repeated"] == 2
    for f in range(2, 1201):
        core.handle(packet(f))
    assert core.t_s == pytest.approx(1.0, abs=1e-6) and core.counters["frames"] == 1200
    core.handle(packet(1205))  # a jump (a backend restarted mid-run): one step, counted
    assert core.counters["skipped"] == 4
    r = parse_like_sim_json(core.handle(packet(3)))  # ArduPilot restarted
    assert r["timestamp"] == 0.0 and core.counters["resets"] == 1 and core.t_s == 0.0
    assert r["accel_body"] == pytest.approx([0.0, 0.0, -9.81], abs=1e-6), "specific force at rest is -g on z"
    assert r["quaternion"] == pytest.approx([1.0, 0.0, 0.0, 0.0])


def test_frame_rate_sets_the_step(cfg):
    core = quiet_core(cfg)
    core.handle(packet(0, rate=400))
    for f in range(1, 401):
        core.handle(packet(f, rate=400))
    assert core.t_s == pytest.approx(1.0, abs=1e-9)


def test_pwm_maps_linearly_to_rotor_speed(cfg):
    core = quiet_core(cfg)
    w_max = core.physics.af.motor_speed_max_rad_s
    assert list(core.motor_commands((1000, 2000, 1500, 900) + (0,) * 12)) == pytest.approx([0.0, w_max, w_max / 2, 0.0])
    assert list(core.motor_commands((2500,) * 16)) == pytest.approx([w_max] * 4)
    hover_pwm = 1000 + 1000 * core.physics.af.hover_motor_speed_quad_rad_s / w_max
    assert hover_pwm == pytest.approx(1641.8, abs=0.1)  # BUILD.md measured about 1642 with this map


def test_quad_x_motor_order_matches_the_airframe(cfg, paper_airframe):
    assert output_map(cfg.motors, cfg.load_airframe()) == (0, 1, 2, 3)
    with pytest.raises(ConfigError, match="motor 1's angle 180"):
        output_map(cfg.motors, paper_airframe)  # the paper's '+' frame is not ArduPilot's quad-X


def test_thrust_climbs_and_a_fall_is_a_crash(cfg):
    core = quiet_core(cfg)
    core.handle(packet(0))
    f = 1
    for _ in range(1200 * 2):
        core.handle(packet(f, pwm=1800))
        f += 1
    assert core.airborne and core.status()["pos_ned_m"][2] < -2.0
    for _ in range(1200 * 3):
        core.handle(packet(f, pwm=1000))
        f += 1
    td = core.touchdowns[0]
    assert td["outcome"] == "crashed" and td["vertical_speed_m_s"] > 3.0


def test_backend_side_failure_stops_the_motor(cfg):
    core = quiet_core(cfg)
    core.handle(packet(0))
    core.set_failed(2, True)
    for f in range(1, 600):
        core.handle(packet(f, pwm=1600))
    w = core.status()["motor_speed_rad_s"]
    assert w[1] == 0.0 and min(w[0], w[2], w[3]) > 300.0
    with pytest.raises(ValueError, match="motor = 5"):
        core.set_failed(5, True)


def test_a_chipped_propeller_scales_its_thrust_and_drag_and_is_refused_out_of_range(cfg):
    """The backends' ``motor`` request with ``thrust_scale``: that motor's thrust and drag torque scaled in the
    physics (the rotor still turns), 1 restores it; a failure on top of it still stops the rotor."""
    from sitl.backends.backend_io import control_reply
    from sitl.model.physics import H_SCALE

    core = quiet_core(cfg)
    core.handle(packet(0))
    reply = control_reply(core, {"cmd": "motor", "motor": 3, "thrust_scale": 0.8}, {}, ())
    assert reply["ok"] and reply["thrust_scale"] == [1.0, 1.0, 0.8, 1.0]
    assert list(core.physics.plant.health[:, H_SCALE]) == [1.0, 1.0, 0.8, 1.0]
    for f in range(1, 400):
        core.handle(packet(f, pwm=1600))
    w = core.status()["motor_speed_rad_s"]
    assert min(w) > 300.0  # the chipped rotor turns
    core.set_failed(3, True)
    assert core.physics.plant.health[2, H_SCALE] == 0.0
    core.set_failed(3, False)
    assert core.physics.plant.health[2, H_SCALE] == 0.8  # the chip outlives a restored failure
    control_reply(core, {"cmd": "motor", "motor": 3, "thrust_scale": 1.0}, {}, ())
    assert list(core.physics.plant.health[:, H_SCALE]) == [1.0] * 4
    for bad, match in ((0.0, r"thrust_scale = 0.0 out of range \(allowed: > 0 and <= 1\)"), (1.5, "thrust_scale = 1.5"),
                       ("x", "thrust_scale = 'x'")):  # fmt: skip
        assert re.search(match, control_reply(core, {"cmd": "motor", "motor": 3, "thrust_scale": bad}, {}, ())["error"])
    assert "motor = 7 out of range" in control_reply(core, {"cmd": "motor", "motor": 7, "thrust_scale": 0.9}, {}, ())["error"]


def test_a_heavier_plant_than_its_file_falls_faster_at_the_same_outputs_and_is_refused_out_of_range(cfg):
    """The backends' ``mass`` request: the plant's mass over its file's from now on (the autopilot and the daemon keep
    the file); it outlives a reset, and an out-of-range or non-number scale is refused by name."""
    from sitl.backends.backend_io import control_reply
    from sitl.model.physics import P_MASS

    core = quiet_core(cfg)
    core.handle(packet(0))
    af = core.physics.af
    reply = control_reply(core, {"cmd": "mass", "mass_scale": 1.12}, {}, ())
    assert reply["ok"] and reply["mass_kg"] == pytest.approx(1.12 * af.mass_kg)
    assert core.physics.plant.p[P_MASS] == pytest.approx(1.12 * af.mass_kg)
    core.physics.reset()
    assert core.physics.plant.p[P_MASS] == pytest.approx(1.12 * af.mass_kg)
    for bad, match in (
        (0.4, r"mass_scale = 0.4 out of range \(allowed: 0.5..2\)"),
        ("x", "mass_scale = 'x'"),
        (None, "mass_scale = None"),
    ):
        assert re.search(match, control_reply(core, {"cmd": "mass", "mass_scale": bad}, {}, ())["error"])
    assert (
        "'mass'" not in control_reply(core, {"cmd": "weigh"}, {}, ())["error"]
        and "mass" in control_reply(core, {"cmd": "weigh"}, {}, ())["error"]
    )


def test_motor_lag_from_the_airframe_reaches_the_rotors(cfg):
    af = cfg.load_airframe()
    lag_fields = {f.name for f in dataclasses.fields(af)} & {"motor_time_constant_s", "motor_time_constant_up_s"}
    field = sorted(lag_fields)[0]
    changes = {field: 0.04}
    if field == "motor_time_constant_up_s":
        changes["motor_time_constant_down_s"] = 0.04
    core = quiet_core(cfg, dataclasses.replace(af, **changes))
    core.handle(packet(0))
    for f in range(1, 49):  # 40 ms = one time constant at 1200 Hz
        core.handle(packet(f, pwm=1500))
    w = core.status()["motor_speed_rad_s"][0]
    assert w == pytest.approx(315.0 * (1 - math.exp(-1)), rel=0.02)


def read_parm(path: Path) -> dict[str, tuple[float, str]]:
    out = {}
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        body, _, comment = line.partition("#")
        name, value = body.split()
        out[name] = (float(value), comment.strip())
    return out


def test_parameter_file_matches_the_airframe_and_the_backend(cfg):
    parm = read_parm(PARM)
    assert all(comment for _, comment in parm.values()), [k for k, (_, c) in parm.items() if not c]
    v = {k: val for k, (val, _) in parm.items()}
    assert (v["MOT_PWM_MIN"], v["MOT_PWM_MAX"]) == (cfg.pwm.min_us, cfg.pwm.max_us)
    assert (v["FRAME_CLASS"], v["FRAME_TYPE"]) == (1, 1)  # quad-X, the order in json_backend.toml
    af = cfg.load_airframe()
    act = af.hover_motor_speed_quad_rad_s / af.motor_speed_max_rad_s  # throttle = rotor-speed fraction
    assert v["MOT_THST_EXPO"] == 1.0  # thrust ~ throttle^2 under the linear speed map
    hover = ((act - v["MOT_SPIN_MIN"]) / (v["MOT_SPIN_MAX"] - v["MOT_SPIN_MIN"])) ** 2
    assert v["MOT_THST_HOVER"] == pytest.approx(hover, abs=0.002)
    thrust_to_weight = 4 * af.thrust_coeff_n_s2 * af.motor_speed_max_rad_s**2 / (af.mass_kg * af.gravity_m_s2)
    assert thrust_to_weight == pytest.approx(2.43, abs=0.01)


def test_backend_process_answers_lockstep_and_control(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        ctrl_port = s.getsockname()[1]
    log = open(tmp_path / "backend.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "ardupilot-json", "--port", str(port), "--control", f"127.0.0.1:{ctrl_port}"],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while "ready: json bind" not in (tmp_path / "backend.log").read_text():
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "backend.log").read_text()
            time.sleep(0.05)
        ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ap.settimeout(5)
        ap.sendto(b"garbage", ("127.0.0.1", port))  # dropped and counted, never fatal
        replies = []
        for f in (0, 1, 1, 2):
            ap.sendto(PACKET_16.pack(18458, 1200, f, *[1000] * 16), ("127.0.0.1", port))
            replies.append(ap.recv(4096))
        assert replies[1] == replies[2]
        assert parse_like_sim_json(replies[3])["timestamp"] == pytest.approx(2 / 1200, abs=1e-9)
        c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c.settimeout(5)
        c.sendto(json.dumps({"cmd": "motor", "motor": 3, "failed": True}).encode(), ("127.0.0.1", ctrl_port))
        assert json.loads(c.recv(65535))["failed_motors"] == [3]
        c.sendto(b'{"cmd": "status"}', ("127.0.0.1", ctrl_port))
        st = json.loads(c.recv(65535))
        assert st["frame_count"] == 2 and st["bad_packets"] == 1 and st["counters"]["repeated"] == 1
        c.sendto(b'{"cmd": "fly"}', ("127.0.0.1", ctrl_port))
        assert "allowed: status, motor" in json.loads(c.recv(65535))["error"]
        c.sendto(b"not json", ("127.0.0.1", ctrl_port))
        assert "error" in json.loads(c.recv(65535))
        ap.close()
        c.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0
        log.close()
    assert "dropped a datagram" in (tmp_path / "backend.log").read_text()


def test_ardupilot_commands_run_as_fresh_processes():
    """The README's `sitl ardupilot-json` / `ardupilot-fly` / `ardupilot-failsafe` entry points (the flights
    themselves run in test_ardupilot_sitl.py and test_ardupilot_failsafe.py through the same functions;
    `make demo-ardupilot` and `make demo-ardupilot-failsafe` run the commands)."""
    sitl_bin = Path(sys.executable).parent / "sitl"
    for sub in ("ardupilot-json", "ardupilot-fly", "ardupilot-failsafe"):
        r = subprocess.run([str(sitl_bin), sub, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage:" in r.stdout, r.stderr
    for sub in ("ardupilot-fly", "ardupilot-failsafe"):
        r = subprocess.run(
            [str(sitl_bin), sub, "--binary", "/nonexistent/arducopter"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2 and "BUILD.md" in r.stderr and "Traceback" not in r.stderr, (sub, r.stderr)
    r = subprocess.run(
        [str(sitl_bin), "ardupilot-json", "--fail-at", "7@1"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "fail-at" in r.stderr and "motor 1..4" in r.stderr, r.stderr
