"""The SITL's pure cores: allocation, the healthy-quad autopilot, ESCs and failures,
ground contact and touchdown, overrides, noise, wind and the config loader.  No sockets."""

import dataclasses
import math

import numpy as np
import pytest

from failsafe.model.rotation import quat_to_rotmat, tilt_deg
from failsafe.model.specs import ConfigError
from failsafe.model.units import RAD_S_TO_RPM
from sitl.model.config import EstimatorConfig, StartConfig, load_sitl_config, load_start, with_param
from sitl.model.physics import H_SCALE, X_MOTOR, X_OMEGA, X_POS, X_QUAT, X_VEL, Environment, State, derivative
from sitl.vehicle.autopilot import Allocator
from sitl.vehicle.core import Vehicle

from .conftest import FAILSAFE_DATA, SITL_DATA

SITL_TOML = SITL_DATA / "sitl.toml"


@pytest.fixture(scope="module")
def base_cfg():
    return with_param(load_sitl_config(SITL_TOML), "SYS_FAILURE_EN=1")


def quiet(cfg):
    """An ideal vehicle for exact checks: no sensor or rpm noise, and no output, estimator or
    ESC telemetry latency (sitl/data/sitl.toml has realistic ones)."""
    n = dataclasses.replace(
        cfg.noise, pos_variance_m2=0.0, vel_variance_m2_s2=0.0, att_variance_rad2=0.0, omega_variance_rad2_s2=0.0
    )
    return ideal(cfg).replace(noise=n)


def ideal(cfg):
    """No latencies and no rpm noise; the sensor noise is kept."""
    return cfg.replace(
        vehicle=dataclasses.replace(cfg.vehicle, output_latency_s=0.0),
        estimator=EstimatorConfig(attitude_latency_s=0.0, position_latency_s=0.0),
        esc=dataclasses.replace(cfg.esc, telemetry_latency_s=0.0, rpm_noise_sd_rpm=0.0),
    )


def hovering(cfg, z=-10.0, **start):
    return cfg.replace(start=StartConfig(kind="in_air", pos_ned_m=(0.0, 0.0, z), **start))


def run(v: Vehicle, seconds: float):
    for _ in range(int(round(seconds / v.period_s))):
        v.step()


def altitude(v: Vehicle) -> float:
    return v.home_ned_m[2] - float(v.x[X_POS + 2])


@pytest.mark.parametrize("airframe_fixture", ["paper_airframe", "paper_x_airframe"])
def test_allocation_matches_physics(airframe_fixture, request):
    """Thrusts from the allocator give back the requested thrust and body torque in model (1)."""
    af = request.getfixturevalue(airframe_fixture)
    af = dataclasses.replace(af, rotor_inertia_kg_m2=0.0, body_friction_diag_n_m_s=(0.0, 0.0, 0.0))
    alloc = Allocator(af)
    rng = np.random.default_rng(3)
    for _ in range(20):
        thrust = rng.uniform(8.0, 16.0)
        tau = rng.uniform(-0.05, 0.05, 3) * np.array([1.0, 1.0, 0.1])
        t_i, saturated = alloc.thrusts(thrust, *tau)
        assert not saturated
        w = np.sqrt(np.array(t_i) / af.thrust_coeff_n_s2)
        d = derivative(State.at_rest(motor_speed_rad_s=w), w, af)
        assert d.vel_ned_m_s[2] * af.mass_kg == pytest.approx(af.mass_kg * af.gravity_m_s2 - thrust, abs=1e-9)
        assert d.omega_frd_rad_s * np.array(af.inertia_diag_kg_m2) == pytest.approx(tau, abs=1e-9)


def test_allocation_gives_up_yaw_before_roll_pitch(paper_x_airframe):
    alloc = Allocator(paper_x_airframe)
    t_max = alloc.thrust_max_n
    t_i, saturated = alloc.thrusts(3.6 * t_max, 0.0, 0.0, 0.2)
    assert saturated
    assert all(0.0 <= t <= t_max + 1e-12 for t in t_i)
    assert sum(t_i) == pytest.approx(3.6 * t_max, rel=0.05)


def test_rests_on_the_ground_when_idle(base_cfg):
    v = Vehicle(base_cfg)
    x0 = v.x.copy()
    run(v, 20.0)
    assert v.landed_state == "on_ground" and not v.armed
    assert np.max(np.abs(v.x[X_POS : X_POS + 3] - x0[X_POS : X_POS + 3])) < 1e-6
    assert tilt_deg(v.x[X_QUAT : X_QUAT + 4]) < 1e-6
    assert v.touchdowns == []


def test_no_tunnelling_when_dropped(base_cfg):
    """Motors off at 8 m: the fall ends on the ground (restoring force), not below it, and is a crash."""
    cfg = hovering(base_cfg, z=-8.0)
    cfg = cfg.replace(wind=dataclasses.replace(cfg.wind, linear_drag_n_s_m=0.0))
    v = Vehicle(cfg)
    v.autopilot.terminate("test: motors cut")
    gear = v.af.landing_gear_height_m
    deepest = -math.inf
    for _ in range(400):
        v.step()
        deepest = max(deepest, float(v.x[X_POS + 2]) + gear)
    assert deepest <= v.env.max_penetration_m + 1e-9
    assert len(v.touchdowns) == 1
    td = v.touchdowns[0]
    assert td["outcome"] == "crashed"
    fall_m = 8.0 - gear
    assert td["vertical_speed_m_s"] == pytest.approx(math.sqrt(2 * 9.81 * fall_m), rel=0.01)  # speed at first contact
    assert abs(float(v.x[X_VEL + 2])) < 1e-3  # resting again


def test_takeoff_hold_and_land(base_cfg):
    cfg = with_param(quiet(base_cfg), "MIS_TAKEOFF_ALT=5")
    v = Vehicle(cfg)
    assert v.arm(1).ok
    assert v.landed_state == "on_ground"
    res = v.takeoff(float("nan"))
    assert res.ok, res.text
    states = set()
    for _ in range(800):
        v.step()
        states.add(v.landed_state)
    assert {"takeoff", "in_air"} <= states
    assert v.mode == "hold"
    alts, xy = [], []
    for _ in range(500):
        v.step()
        alts.append(altitude(v))
        xy.append(math.hypot(v.x[0], v.x[1]))
    assert max(abs(a - 5.0) for a in alts) < 0.02
    assert max(xy) < 0.05
    assert v.land().ok
    run(v, 12.0)
    assert [td["outcome"] for td in v.touchdowns] == ["landed"]
    assert v.touchdowns[0]["vertical_speed_m_s"] == pytest.approx(0.7, abs=0.15)  # MPC_LAND_SPEED
    assert not v.armed and v.landed_state == "on_ground"
    texts = [e.text for e in v.drain_events()]
    assert any(t.startswith("Touchdown: landed") for t in texts)
    assert "Landed: disarmed" in texts


def test_takeoff_altitude_from_command_and_limits(base_cfg):
    v = Vehicle(quiet(base_cfg))
    assert v.takeoff(float("nan")).code == "denied"  # not armed
    v.arm(1)
    bad = v.takeoff(v.home_amsl_m + 500.0)
    assert bad.code == "denied" and "out of range" in bad.text and "0.5..100" in bad.text
    assert v.takeoff(v.home_amsl_m + 3.0).ok
    run(v, 10.0)
    assert altitude(v) == pytest.approx(3.0, abs=0.03)


def test_arming_refused_with_a_failed_motor(base_cfg):
    v = Vehicle(base_cfg)
    assert v.inject_failure(101, 1, 3).ok
    res = v.arm(1)
    assert res.code == "denied" and "motor 3 failed" in res.text
    assert not v.armed
    assert v.inject_failure(101, 0, 3).ok  # restore
    assert v.arm(1).ok


def test_failure_injection_needs_sys_failure_en(base_cfg):
    v = Vehicle(with_param(base_cfg, "SYS_FAILURE_EN=0"))
    res = v.inject_failure(101, 1, 1)
    assert res.code == "denied" and "SYS_FAILURE_EN" in res.text
    assert v.failed_motors == ()
    v2 = Vehicle(base_cfg)
    assert v2.inject_failure(101, 1, 5).code == "denied"
    assert v2.inject_failure(101, 7, 1).code == "unsupported"
    assert v2.inject_failure(0, 1, 1).code == "unsupported"
    assert v2.inject_failure(101, 1, 0).ok
    assert v2.failed_motors == (1, 2, 3, 4)


def test_motor_off_esc_report_and_crash(base_cfg):
    v = Vehicle(hovering(quiet(base_cfg)))
    run(v, 1.0)
    assert v.esc_online == 0b1111 and v.esc_failure_flags == [0, 0, 0, 0]
    v.esc_changed = False
    assert v.inject_failure(101, 1, 2).ok
    assert v.esc_changed  # ESC_INFO goes out at once
    v.step()
    assert v.esc_rpm[1] == 0 and v.esc_current_a[1] == 0.0
    assert v.esc_online == 0b1101
    assert v.esc_failure_flags == [0, 64, 0, 0]  # ESC_FAILURE_GENERIC
    assert v.esc_error_count[1] == 1
    run(v, 5.0)
    assert v.touchdowns and v.touchdowns[0]["outcome"] == "crashed"
    assert not v.armed  # the crash cuts the motors
    texts = [e.text for e in v.drain_events()]
    assert "ESC 2 failure: motor 2 offline" in texts
    assert any(t.startswith("Touchdown: crashed") for t in texts)


def test_propeller_loss_esc_report(base_cfg):
    cfg = hovering(quiet(base_cfg))
    cfg = cfg.replace(vehicle=dataclasses.replace(cfg.vehicle, failure_kind="propeller_loss"))
    v = Vehicle(cfg)
    run(v, 1.0)
    hover_current = v.esc_current_a[0]
    assert v.inject_failure(101, 1, 1).ok
    rpm0 = v.esc_rpm[0]
    v.step()
    cmd_rpm = v.cmd_frac[0] * v.w_max * RAD_S_TO_RPM
    if v.af.motor_lag_free:
        assert v.esc_rpm[0] == pytest.approx(cmd_rpm * cfg.esc.unloaded_speed_ratio, abs=0.5)  # real rotor speed, unloaded
    else:  # the bare rotor spins up towards the unloaded speed with the motor's lag
        assert rpm0 < v.esc_rpm[0] < cmd_rpm * cfg.esc.unloaded_speed_ratio
    assert v.esc_current_a[0] == pytest.approx(cfg.esc.idle_current_a)
    assert v.esc_current_a[0] < 0.2 * hover_current
    assert v.esc_online == 0b1111 and v.esc_failure_flags == [0, 0, 0, 0]  # nothing flagged
    statustexts = [e.text for e in v.drain_events() if e.statustext]
    assert not any("propeller" in t.lower() for t in statustexts)  # the vehicle cannot know
    run(v, 5.0)
    assert v.touchdowns and v.touchdowns[0]["outcome"] == "crashed"


def test_in_air_start_state(base_cfg):
    start = StartConfig(
        kind="in_air", pos_ned_m=(1.0, 2.0, -6.0), vel_ned_m_s=(0.5, 0.0, 0.0), euler_deg=(4.0, -3.0, 30.0), failed_motors=(2,)
    )
    v = Vehicle(quiet(base_cfg).replace(start=start))
    x = v.x
    assert list(x[X_POS : X_POS + 3]) == [1.0, 2.0, -6.0]
    assert x[X_VEL] == 0.5
    r = quat_to_rotmat(x[X_QUAT : X_QUAT + 4])
    assert math.degrees(math.atan2(r[3], r[0])) == pytest.approx(30.0)
    assert v.armed and v.landed_state == "in_air" and v.failed_motors == (2,)
    assert x[X_MOTOR + 1] == 0.0 and v.esc_failure_flags[1] == 64
    assert x[X_OMEGA : X_OMEGA + 3].tolist() == [0.0, 0.0, 0.0]


def test_overrides(base_cfg):
    cfg = with_param(hovering(quiet(base_cfg)), "COM_OF_LOSS_T=0.2")
    v = Vehicle(cfg)
    run(v, 0.5)
    res = v.set_mode("offboard")
    assert res.code == "denied" and "override" in res.text  # no stream yet
    assert v.set_override([0.5, 0.5, 0.5, 0.5, 0, 0, 0, 0]) == "stored"
    assert v.set_mode("offboard").ok and v.mode == "offboard"
    u = v.af.hover_motor_speed_quad_rad_s / v.w_max
    for bad in ([math.nan, u, u, u], [u, u, 1.2, u], [u, -0.1, u, u], [math.inf, u, u, u]):
        assert v.set_override(bad) == "invalid"
    assert v.counters["overrides_invalid"] == 4
    v.step()
    assert v.cmd_frac == (0.5, 0.5, 0.5, 0.5)  # the invalid ones were never applied
    for _ in range(10):
        assert v.set_override([u, u, u, 0.6]) == "applied"
        v.step()
    assert v.cmd_frac == (u, u, u, 0.6)
    # after 10 periods the lagging rotor is within a few time constants of its command
    lag_s = v.af.motor_time_constant_up_s
    assert v.esc_rpm[3] == pytest.approx(
        0.6 * v.w_max * RAD_S_TO_RPM, rel=max(1e-3, 2.0 * math.exp(-0.1 / lag_s) if lag_s else 0.0)
    )
    v.drain_events()
    # the stream stops: after COM_OF_LOSS_T the motors are cut and OFFBOARD is left
    run(v, 0.15)
    assert v.mode == "offboard" and v.armed
    run(v, 0.1)
    assert v.mode != "offboard" and not v.armed
    assert v.cmd_frac == (0.0, 0.0, 0.0, 0.0)
    texts = [e.text for e in v.drain_events()]
    assert any("Offboard override stream lost" in t and "motors cut" in t for t in texts)


def test_noise_matches_config(base_cfg):
    v = Vehicle(hovering(base_cfg))
    n = base_cfg.noise
    pos, omega = [], []
    for _ in range(3000):
        v.step()
        pos.append(np.array(v.sample.pos_ned_m) - v.x[X_POS : X_POS + 3])
        omega.append(np.array(v.sample.omega_frd_rad_s) - v.x[X_OMEGA : X_OMEGA + 3])
    assert np.std(pos, axis=0) == pytest.approx([math.sqrt(n.pos_variance_m2)] * 3, rel=0.1)
    assert np.std(omega, axis=0) == pytest.approx([math.sqrt(n.omega_variance_rad2_s2)] * 3, rel=0.1)


def windy(cfg, wind=(3.0, 0.0, 0.0), gust_sd=0.0):
    return cfg.replace(wind=dataclasses.replace(cfg.wind, wind_ned_m_s=wind, gust_sd_m_s=gust_sd))


def test_constant_wind_is_rejected_by_position_hold(base_cfg):
    v = Vehicle(hovering(quiet(windy(base_cfg))))
    run(v, 20.0)
    assert math.hypot(v.x[0], v.x[1]) < 0.05
    # leaning into a wind from -x that pushes towards +x: thrust axis tilted to -x
    r = quat_to_rotmat(v.x[X_QUAT : X_QUAT + 4])
    drag = v.env.linear_drag_n_s_m * 3.0
    assert -r[2] == pytest.approx(-drag / (v.af.mass_kg * v.af.gravity_m_s2), abs=0.01)


def test_same_seed_same_flight_other_seed_differs(base_cfg):
    cfg = hovering(windy(base_cfg, wind=(1.0, -0.5, 0.0), gust_sd=1.0))

    def fly(seed):
        v = Vehicle(cfg, seed=seed)
        run(v, 3.0)
        return v.report()

    a, b, c = fly(5), fly(5), fly(6)
    assert a == b
    assert a["trajectory_sha256"] != c["trajectory_sha256"]


def test_gusts_have_the_configured_spread(base_cfg):
    v = Vehicle(hovering(quiet(windy(base_cfg, wind=(0.0, 0.0, 0.0), gust_sd=2.0))))
    g = []
    for _ in range(20000):
        v.step()
        g.append(v.wind.gust_ned_m_s.copy())
    assert np.std(g) == pytest.approx(2.0, rel=0.2)


def test_a_chipped_propeller_scales_its_thrust_the_quad_holds_and_the_esc_flags_nothing(base_cfg):
    """SIM_MOT2_THRUST 0.8: motor 2 gives 80 % of its thrust and drag torque (and draws 80 % of its shaft power); the
    healthy-quad autopilot spins it faster and holds the hover; the ESC telemetry reports nothing wrong."""
    v = Vehicle(hovering(quiet(base_cfg)))
    run(v, 2.0)
    w_before, current_before = float(v.x[X_MOTOR + 1]), v.esc_current_a[1]
    assert v.set_param("SIM_MOT2_THRUST", 0.8).ok
    assert v.plant.health[1, H_SCALE] == pytest.approx(0.8) and v.thrust_scales() == (1.0, 0.8, 1.0, 1.0)
    run(v, 6.0)
    w_after = float(v.x[X_MOTOR + 1])
    assert w_after == pytest.approx(w_before / math.sqrt(0.8), rel=0.05)  # the same thrust needs 1/sqrt(0.8) the speed
    assert abs(altitude(v) - 10.0) < 0.15 and not v.touchdowns  # the integral is still taking up the loss
    assert v.esc_online == 0b1111 and v.esc_failure_flags == [0, 0, 0, 0]
    assert v.esc_current_a[1] > current_before  # 0.8 of the shaft power at a higher speed: more than before
    assert v.set_param("SIM_MOT2_THRUST", 0.0).code == "denied" and v.thrust_scales()[1] == 0.8
    assert v.set_param("SIM_MOT2_THRUST", 1.0).ok and v.plant.health[1, H_SCALE] == 1.0


def test_params(base_cfg):
    v = Vehicle(base_cfg)
    assert v.set_param("MIS_TAKEOFF_ALT", 7.5).ok and v.params["MIS_TAKEOFF_ALT"] == 7.5
    res = v.set_param("MIS_TAKEOFF_ALT", 1000.0)
    assert res.code == "denied" and "MIS_TAKEOFF_ALT" in res.text and "0.5..100" in res.text
    assert v.set_param("SYS_FAILURE_EN", 0.5).code == "denied"
    assert v.set_param("NOPE", 1.0).code == "denied"
    assert v.set_param("COM_OF_LOSS_T", math.nan).code == "denied"


def test_config_errors_name_the_field(tmp_path):
    text = SITL_TOML.read_text()
    bad = tmp_path / "sitl.toml"
    (tmp_path / "airframes").mkdir()
    (tmp_path / "airframes" / "paper_x.toml").write_text((FAILSAFE_DATA / "airframes" / "paper_x.toml").read_text())
    bad.write_text(text.replace("control_period_s = 0.01 ", "control_period_s = 0.0105 "))
    with pytest.raises(ConfigError, match=r"vehicle.control_period_s = 0.0105 .*multiple of vehicle.physics_dt_s"):
        load_sitl_config(bad)
    bad.write_text(text.replace("COM_OF_LOSS_T = 1.0 ", "COM_OF_LOSS_T = -1.0 "))
    with pytest.raises(ConfigError, match=r"params.COM_OF_LOSS_T = -1.0 is out of range \(allowed: >= 0.0 and <= 60.0, in s\)"):
        load_sitl_config(bad)
    bad.write_text(text.replace("[wind]", "[wind]\ngust = 3"))
    with pytest.raises(ConfigError, match=r"wind.gust = 3 is an unknown key"):
        load_sitl_config(bad)
    start = tmp_path / "start.toml"
    start.write_text('kind = "ground"\npos_ned_m = [0.0, 0.0, -3.0]\n')
    with pytest.raises(ConfigError, match=r"pos_ned_m\[2\] = -3.0 is not 0"):
        load_start(start)
    start.write_text('kind = "in_air"\npos_ned_m = [0.0, 0.0, -3.0]\nfailed_motors = [5]\n')
    with pytest.raises(ConfigError, match=r"failed_motors\[0\] = 5 is out of range"):
        load_start(start)
    with pytest.raises(ConfigError, match=r"--param: params.MIS_TAKEOFF_ALT = 0.1 is out of range"):
        with_param(load_sitl_config(SITL_TOML), "MIS_TAKEOFF_ALT=0.1")


def test_shipped_start_files_load():
    for path in sorted((SITL_DATA / "starts").glob("*.toml")):
        st = load_start(path)
        assert st.kind in ("ground", "in_air")


def test_ground_contact_at_rest_matches_physics(base_cfg):
    """The resting height is the static equilibrium of the ground model: no initial bounce."""
    v = Vehicle(base_cfg)
    d = derivative(State.from_vector(v.x), [0.0] * 4, v.af, env=Environment(ground=True))
    assert abs(d.vel_ned_m_s[2]) < 1e-9


def test_disarm_in_the_air_needs_force(base_cfg):
    v = Vehicle(hovering(quiet(base_cfg)))
    res = v.arm(0)
    assert res.code == "denied" and "not landed" in res.text and v.armed
    assert v.arm(1).ok  # already armed
    assert v.arm(0, force=True).ok and not v.armed
    v.autopilot.armed = False
    assert v.arm(1).code == "denied"  # not on the ground


def test_output_latency_holds_a_command_one_period(base_cfg):
    """sitl/data/sitl.toml: a command reaches the motors one control period after it was computed."""
    cfg = with_param(hovering(quiet(base_cfg)), "COM_OF_LOSS_T=0.2")
    cfg = cfg.replace(vehicle=dataclasses.replace(cfg.vehicle, output_latency_s=base_cfg.vehicle.output_latency_s))
    assert base_cfg.vehicle.output_latency_s == pytest.approx(base_cfg.vehicle.control_period_s)
    v = Vehicle(cfg)
    run(v, 0.5)
    hover = v.cmd_frac
    assert v.set_override([0.5, 0.5, 0.5, 0.5]) == "stored"
    assert v.set_mode("offboard").ok
    t_override = v.t_s
    v.step()
    assert v.cmd_frac == pytest.approx(hover)  # still the autopilot's last command
    assert v.offboard_first_applied_t_s is None
    v.step()
    assert v.cmd_frac == (0.5, 0.5, 0.5, 0.5)
    assert v.offboard_first_applied_t_s == pytest.approx(t_override + cfg.vehicle.output_latency_s)


def test_estimator_latency_delays_attitude_and_position_not_the_imu(base_cfg):
    cfg = quiet(base_cfg).replace(estimator=EstimatorConfig(attitude_latency_s=0.004, position_latency_s=0.01))
    v = Vehicle(hovering(cfg, vel_ned_m_s=(2.0, 0.0, 0.0), omega_frd_rad_s=(0.0, 0.0, 1.0)))
    truth = [(v.t_us, v.x.copy())]
    for _ in range(20):
        v.step()
        truth.append((v.t_us, v.x.copy()))
    (_, x_prev), (_, x_now) = truth[-2], truth[-1]
    s = v.sample
    assert s.pos_ned_m == pytest.approx(tuple(x_prev[X_POS : X_POS + 3]), abs=1e-12)  # 10 ms = one sample old
    assert s.vel_ned_m_s == pytest.approx(tuple(x_prev[X_VEL : X_VEL + 3]), abs=1e-12)
    expect_omega = 0.4 * x_prev[X_OMEGA : X_OMEGA + 3] + 0.6 * x_now[X_OMEGA : X_OMEGA + 3]  # 4 ms old, interpolated
    assert s.omega_frd_rad_s == pytest.approx(tuple(expect_omega), abs=1e-12)
    assert s.gyro_frd_rad_s == pytest.approx(tuple(x_now[X_OMEGA : X_OMEGA + 3]), abs=1e-12)  # the IMU is not delayed
    q = 0.4 * x_prev[X_QUAT : X_QUAT + 4] + 0.6 * x_now[X_QUAT : X_QUAT + 4]
    assert s.quat_wxyz == pytest.approx(tuple(q / np.linalg.norm(q)), abs=1e-12)
    assert abs(s.pos_ned_m[0] - x_now[X_POS]) > 0.015  # 2 m/s for 10 ms: the delay is visible


def test_esc_telemetry_latency_and_rpm_noise(base_cfg):
    cfg = hovering(quiet(base_cfg))
    cfg = cfg.replace(esc=dataclasses.replace(cfg.esc, telemetry_latency_s=0.02, rpm_noise_sd_rpm=15.0))
    v = Vehicle(cfg)
    rpm_err = []
    for _ in range(200):
        v.step()
        rpm_err.append(v.esc_rpm[0] - v.x[X_MOTOR] * RAD_S_TO_RPM)
    assert 10.0 < np.std(rpm_err) < 20.0  # 15 rpm, plus 20 ms of the hover's rpm changes
    v.drain_events()
    v.esc_changed = False
    assert v.inject_failure(101, 1, 2).ok
    assert not v.esc_changed and v.esc_failure_flags == [0, 0, 0, 0]  # not yet reported
    v.step()
    assert v.esc_failure_flags == [0, 0, 0, 0] and v.known_failed_motors == ()
    v.step()  # 20 ms after the injection
    assert v.esc_failure_flags == [0, 64, 0, 0] and v.esc_changed and v.known_failed_motors == (2,)
    assert [e.text for e in v.drain_events() if e.statustext] == ["ESC 2 failure: motor 2 offline"]


def test_no_esc_telemetry_tells_nothing(base_cfg):
    cfg = hovering(quiet(base_cfg))
    v = Vehicle(cfg.replace(esc=dataclasses.replace(cfg.esc, telemetry="none")))
    run(v, 0.2)
    assert v.inject_failure(101, 1, 2).ok
    run(v, 0.2)
    assert v.failed_motors == (2,) and v.known_failed_motors == ()
    assert not [e.text for e in v.drain_events() if e.statustext]  # the autopilot cannot know
