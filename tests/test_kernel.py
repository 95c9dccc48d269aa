"""The simulation kernel's pieces (sitl/model/{wind,sensors,failures,mismatch,touchdown,start}.py and the
backends' ExternalPhysics), each against an independent computation where one exists."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from failsafe.model.rotation import frd_from_ned, quat_from_euler
from failsafe.model.specs import ConfigError, from_dict
from sitl.backends import backend_io
from sitl.backends.external import NOISE_STREAM_ARDUPILOT, ExternalPhysics
from sitl.model.config import load_sitl_config
from sitl.model.failures import MOTOR_OFF, PROPELLER_LOSS, UNDRIVEN, apply_health, motor_health, motor_speed_commands
from sitl.model.mismatch import Mismatch
from sitl.model.physics import E_WIND, H_LIMIT, H_SCALE, X_MOTOR, X_POS, X_QUAT, X_VEL, Environment, Plant, State, derivative
from sitl.model.sensors import MeanAcceleration, NoiseConfig, NoiseLayout, StateNoise, WhiteNoise, specific_force_frd
from sitl.model.start import flying_state, rest_down_m, resting_state
from sitl.model.touchdown import AIRBORNE_CLEARANCE_M, AIRBORNE_MIN_S, AirborneTracker, Ground, Touchdown
from sitl.model.wind import Wind, WindConfig

from .conftest import SITL_DATA

ATTITUDES_DEG = [(0.0, 0.0, 0.0), (10.0, -5.0, 30.0), (-40.0, 25.0, -120.0), (179.0, 1.0, 90.0)]


def scipy_quat(euler_deg) -> Rotation:
    """The same attitude from scipy: intrinsic Z-Y-X (yaw, pitch, roll), body FRD -> NED."""
    roll, pitch, yaw = euler_deg
    return Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)


# ---- wind -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("sd", "tau", "dt"), [(1.0, 2.0, 0.01), (2.5, 0.5, 0.004), (0.3, 10.0, 1.0 / 1200)])
def test_gusts_are_the_ar1_recurrence_of_their_own_generator(sd, tau, dt):
    wind = Wind((1.0, -2.0, 0.5), sd, tau, np.random.default_rng(7))
    ref_rng = np.random.default_rng(7)
    phi = math.exp(-dt / tau)
    g = np.zeros(3)
    for _ in range(200):
        g = phi * g + sd * math.sqrt(1.0 - phi * phi) * ref_rng.standard_normal(3)
        assert_allclose(wind.step(dt), np.array([1.0, -2.0, 0.5]) + g, rtol=0.0, atol=0.0)


@pytest.mark.parametrize(("sd", "tau"), [(2.0, 2.0), (0.7, 0.2)])
def test_gusts_have_the_configured_spread_and_correlation(sd, tau):
    dt = 0.01
    wind = Wind((0.0, 0.0, 0.0), sd, tau, np.random.default_rng(3))
    g = np.array([wind.step(dt) for _ in range(60000)])
    assert_allclose(g.std(axis=0), [sd] * 3, rtol=0.1)
    lag1 = [np.corrcoef(g[:-1, i], g[1:, i])[0, 1] for i in range(3)]
    assert_allclose(lag1, [math.exp(-dt / tau)] * 3, atol=0.02)


def test_calm_wind_draws_nothing_and_blows_the_mean_into_the_environment():
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    wind = Wind((3.0, 0.0, -1.0), 0.0, 2.0, rng)
    env = Environment().to_vector()
    for _ in range(10):
        wind.blow(env, 0.01)
    assert rng.bit_generator.state == before
    assert_allclose(env[E_WIND : E_WIND + 3], [3.0, 0.0, -1.0], rtol=0.0)
    wind.mean_ned_m_s = np.array([0.0, 1.0, 0.0])  # changed at run time
    wind.blow(env, 0.01)
    assert_allclose(env[E_WIND : E_WIND + 3], [0.0, 1.0, 0.0], rtol=0.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mean_ned_m_s": (1.0, 2.0)}, "mean_ned_m_s"),
        ({"mean_ned_m_s": (1.0, math.nan, 0.0)}, "mean_ned_m_s"),
        ({"gust_sd_m_s": -0.1}, "gust_sd_m_s"),
        ({"gust_sd_m_s": math.inf}, "gust_sd_m_s"),
        ({"gust_time_constant_s": 0.0}, "gust_time_constant_s"),
    ],
)
def test_wind_rejects_bad_parameters(kwargs, match):
    args = {"mean_ned_m_s": (0.0, 0.0, 0.0), "gust_sd_m_s": 1.0, "gust_time_constant_s": 2.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        Wind(rng=np.random.default_rng(0), **args)


@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan])
def test_gusts_reject_a_bad_step(dt):
    with pytest.raises(ValueError, match="dt_s"):
        Wind((0.0, 0.0, 0.0), 1.0, 2.0, np.random.default_rng(0)).step(dt)


@pytest.mark.parametrize("ground", [None, 0.0, -3.5])
def test_wind_config_makes_the_environment(ground):
    cfg = WindConfig((1.0, 2.0, 3.0), 0.25, 0.5, 2.0)
    env = cfg.environment(ground)
    assert env.wind_ned_m_s == (1.0, 2.0, 3.0) and env.linear_drag_n_s_m == 0.25
    assert env.ground == (ground is not None) and env.ground_down_m == (ground or 0.0)


def test_wind_config_is_calm_by_default_and_strict():
    assert WindConfig() == from_dict(WindConfig, {})
    with pytest.raises(ConfigError, match=r"gust_sd_m_s = -1.0 is out of range"):
        from_dict(WindConfig, {"gust_sd_m_s": -1.0})
    with pytest.raises(ConfigError, match=r"gusts = 3 is an unknown key"):
        from_dict(WindConfig, {"gusts": 3})


# ---- sensors ----------------------------------------------------------------------------------


def test_a_draw_is_truth_plus_sd_times_the_layout_slice():
    layout = NoiseLayout([("pos", 3, 0.1), ("baro", 1, 2.0), ("att", 3, 0.0)])
    assert layout.size == 7 and layout.sd("baro") == 2.0
    n = WhiteNoise(layout, np.random.default_rng(11)).draw()
    r = np.random.default_rng(11).standard_normal(7)
    assert_allclose(n.add("pos", (1.0, 2.0, 3.0)), np.array([1.0, 2.0, 3.0]) + 0.1 * r[0:3], rtol=0.0, atol=0.0)
    assert_allclose(n.add("baro", (400.0,)), [400.0 + 2.0 * r[3]], rtol=0.0, atol=0.0)
    # the same channel twice: the same noise on each value
    assert_allclose(np.subtract(n.add("pos", (0.0, 0.0, 0.0)), 0.1 * r[0:3]), 0.0, atol=0.0)
    q = quat_from_euler(0.1, 0.2, 0.3)
    assert n.turn("att", q) == q  # sd 0: unchanged


@pytest.mark.parametrize("sd", [1e-3, 0.02, 0.3])
def test_the_attitude_noise_turns_by_the_drawn_rotation_vector(sd):
    layout = NoiseLayout([("att", 3, sd)])
    q = quat_from_euler(0.4, -0.3, 2.0)
    n = WhiteNoise(layout, np.random.default_rng(2)).draw()
    rotvec = sd * np.random.default_rng(2).standard_normal(3)
    w, x, y, z = n.turn("att", q)
    qs = Rotation.from_quat([q[1], q[2], q[3], q[0]]) * Rotation.from_rotvec(rotvec)  # body-axis perturbation
    assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), qs.as_matrix(), atol=1e-12)


@pytest.mark.parametrize(
    ("channels", "match"),
    [
        ([("pos", 3, 0.1), ("pos", 3, 0.2)], "given twice"),
        ([("pos", 0, 0.1)], "components"),
        ([("pos", 3.0, 0.1)], "components"),
        ([("pos", 3, -0.1)], "sd = -0.1 is out of range"),
        ([("pos", 3, math.nan)], "out of range"),
    ],
)
def test_a_layout_rejects_bad_channels(channels, match):
    with pytest.raises(ValueError, match=match):
        NoiseLayout(channels)


def test_a_draw_rejects_unknown_channels_and_wrong_shapes():
    n = WhiteNoise(NoiseLayout([("pos", 3, 0.1), ("baro", 1, 0.1)]), np.random.default_rng(0)).draw()
    with pytest.raises(KeyError, match="'vel' is not in the layout"):
        n.add("vel", (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="'pos' has 3 components"):
        n.add("pos", (0.0, 0.0))
    with pytest.raises(ValueError, match="'baro' has 1 components"):
        n.turn("baro", (1.0, 0.0, 0.0, 0.0))


def test_the_noise_tables_lay_out_the_telemetry_channels_in_draw_order():
    cfg = load_sitl_config(SITL_DATA / "sitl.toml").noise
    assert [c[:2] for c in cfg.layout().channels] == [("pos", 3), ("vel", 3), ("att", 3), ("omega", 3), ("accel", 3)]
    assert_allclose([c[2] for c in cfg.layout().channels], cfg.sd, rtol=0.0)
    state = StateNoise(pos_variance_m2=4.0, omega_variance_rad2_s2=0.09)
    assert [(c[0], c[2]) for c in state.layout().channels] == [("pos", 2.0), ("vel", 0.0), ("att", 0.0), ("omega", 0.3)]
    assert NoiseConfig() == from_dict(NoiseConfig, {})  # no noise unless given
    with pytest.raises(ConfigError, match=r"accel_variance_m2_s4 = 101.0 is out of range"):
        from_dict(NoiseConfig, {"accel_variance_m2_s4": 101.0})
    with pytest.raises(ConfigError, match=r"accel_variance_m2_s4 = 0.0 is an unknown key"):
        from_dict(StateNoise, {"accel_variance_m2_s4": 0.0})  # a scenario's state noise has no accelerometer


@pytest.mark.parametrize("euler_deg", ATTITUDES_DEG)
@pytest.mark.parametrize("accel", [(0.0, 0.0, 0.0), (1.5, -2.0, 0.3), (0.0, 0.0, 9.81)])
def test_specific_force_is_the_acceleration_less_gravity_in_body_axes(euler_deg, accel):
    q = quat_from_euler(*(math.radians(a) for a in euler_deg))
    g = 9.81
    r = scipy_quat(euler_deg).as_matrix()  # body -> NED
    expected = r.T @ (np.array(accel) - np.array([0.0, 0.0, g]))
    assert_allclose(specific_force_frd(q, accel, g), expected, atol=1e-12)
    assert_allclose(frd_from_ned(q, (1.0, 2.0, 3.0)), r.T @ np.array([1.0, 2.0, 3.0]), atol=1e-12)


def test_specific_force_at_rest_level_reads_minus_g_on_z():
    assert specific_force_frd((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 9.81) == (0.0, 0.0, -9.81)


@pytest.mark.parametrize("dt", [0.001, 0.004, 0.01])
def test_mean_acceleration_is_the_velocity_difference_over_the_interval(dt):
    acc = MeanAcceleration(np.array([1.0, 2.0, 3.0]))
    v1 = np.array([1.5, 1.0, 3.0])
    assert_allclose(acc.end(v1, dt), (v1 - [1.0, 2.0, 3.0]) / dt, rtol=1e-15)
    acc.start(v1)
    v1[:] = 0.0  # start copied it
    assert_allclose(acc.end(np.zeros(3), dt), -np.array([1.5, 1.0, 3.0]) / dt, rtol=1e-15)


@pytest.mark.parametrize("dt", [0.0, -1.0, math.nan])
def test_mean_acceleration_rejects_a_bad_interval(dt):
    with pytest.raises(ValueError, match="dt_s"):
        MeanAcceleration(np.zeros(3)).end(np.zeros(3), dt)


# ---- failures ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "expected"),
    [(None, (1.0, 600.0)), (MOTOR_OFF, (0.0, 0.0)), (PROPELLER_LOSS, (0.0, 840.0)), (UNDRIVEN, (1.0, 0.0))],
)
def test_motor_health_of_each_failure_kind(kind, expected):
    assert_allclose(motor_health(kind, 600.0, 1.4), expected, rtol=1e-15)


def test_unknown_failure_kinds_and_bad_health_inputs_are_rejected(paper_x_airframe):
    with pytest.raises(ValueError, match="'engine_fire' is not known"):
        motor_health("engine_fire", 600.0)
    plant = Plant(paper_x_airframe, State.at_rest())
    with pytest.raises(ValueError, match="kinds has 3 entries"):
        apply_health(plant, [None] * 3)
    with pytest.raises(ValueError, match="unloaded_speed_ratio = 0.5 is out of range"):
        apply_health(plant, [None] * 4, 0.5)


def test_apply_health_sets_the_plant_and_stops_a_lag_free_rotor_at_once(paper_airframe, paper_x_airframe):
    w_max = paper_x_airframe.motor_speed_max_rad_s
    lagged = Plant(paper_x_airframe, State.at_rest(motor_speed_rad_s=(300.0,) * 4))
    apply_health(lagged, [None, MOTOR_OFF, PROPELLER_LOSS, UNDRIVEN], 1.4)
    assert_allclose(lagged.health[:, H_SCALE], [1.0, 0.0, 0.0, 1.0])
    assert_allclose(lagged.health[:, H_LIMIT], [w_max, 0.0, 1.4 * w_max, 0.0])
    assert_allclose(lagged.x[X_MOTOR : X_MOTOR + 4], [300.0] * 4)  # the lag spins them down
    free = Plant(paper_airframe, State.at_rest(motor_speed_rad_s=(300.0,) * 4))
    apply_health(free, [None, MOTOR_OFF, None, UNDRIVEN])
    assert_allclose(free.x[X_MOTOR : X_MOTOR + 4], [300.0, 0.0, 300.0, 0.0])


def test_a_lost_propeller_is_driven_faster():
    assert motor_speed_commands((0.5, 0.5, 1.0, 0.0), [None, PROPELLER_LOSS, MOTOR_OFF, None], 600.0, 1.4) == [
        300.0,
        420.0,
        600.0,
        0.0,
    ]


# ---- mismatch ---------------------------------------------------------------------------------


def test_the_plant_airframe_scales_the_model(paper_x_airframe):
    m = Mismatch(mass_scale=1.1, inertia_scale=(1.2, 0.8, 1.0), thrust_coeff_scale=0.88, drag_coeff_scale=1.3,
                 motor_time_constant_up_s=0.05)  # fmt: skip
    af = m.plant_airframe(paper_x_airframe)
    assert af.mass_kg == pytest.approx(1.1 * paper_x_airframe.mass_kg, rel=1e-15)
    assert af.thrust_coeff_n_s2 == pytest.approx(0.88 * paper_x_airframe.thrust_coeff_n_s2, rel=1e-15)
    assert af.drag_coeff_n_m_s2 == pytest.approx(1.3 * paper_x_airframe.drag_coeff_n_m_s2, rel=1e-15)
    assert_allclose(af.inertia_diag_kg_m2, np.multiply(paper_x_airframe.inertia_diag_kg_m2, (1.2, 0.8, 1.0)), rtol=1e-15)
    assert af.motor_time_constant_up_s == af.motor_time_constant_down_s == 0.05  # down defaults to up
    fast_down = dataclasses.replace(m, motor_time_constant_down_s=0.0)
    assert fast_down.plant_airframe(paper_x_airframe).motor_time_constant_down_s == 0.0  # 0 is a value, not "same as up"
    assert Mismatch().plant_airframe(paper_x_airframe) == paper_x_airframe


def test_a_spin_down_lag_alone_is_rejected(paper_x_airframe):
    with pytest.raises(ValueError, match="motor_time_constant_down_s needs"):
        Mismatch(motor_time_constant_down_s=0.05).plant_airframe(paper_x_airframe)
    with pytest.raises(ConfigError, match=r"mismatch.motor_time_constant_down_s = 0.05 is given alone"):
        from_dict(Mismatch, {"motor_time_constant_down_s": 0.05}, "scenario", prefix="mismatch.")


# ---- start states, ground and touchdown ---------------------------------------------------------


@pytest.mark.parametrize("ground_down_m", [0.0, -2.0, 5.0])
def test_at_rest_height_is_the_static_equilibrium_of_the_contacts(paper_x_airframe, ground_down_m):
    af = paper_x_airframe
    env = Environment(ground=True, ground_down_m=ground_down_m)
    s = resting_state(af, ground_down_m, env.contact_stiffness_n_m, (3.0, -4.0), math.radians(70.0))
    assert_allclose(s.pos_ned_m, [3.0, -4.0, rest_down_m(af, ground_down_m)], rtol=0.0)
    d = derivative(s, np.zeros(4), af, env=env)
    assert_allclose(d.vel_ned_m_s, 0.0, atol=1e-12)  # four springs carry the weight
    assert_allclose(d.omega_frd_rad_s, 0.0, atol=1e-9)
    sunk = af.mass_kg * af.gravity_m_s2 / (4 * env.contact_stiffness_n_m)
    assert rest_down_m(af, ground_down_m) == pytest.approx(ground_down_m - af.landing_gear_height_m + sunk, abs=1e-15)


def test_a_flying_state_from_euler_angles(paper_x_airframe):
    s = flying_state((1.0, 2.0, -3.0), (0.5, 0.0, 0.0), (10.0, -5.0, 30.0), (0.1, 0.2, 0.3), [400.0] * 4)
    w, x, y, z = s.quat_wxyz
    assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), scipy_quat((10.0, -5.0, 30.0)).as_matrix(), atol=1e-12)
    assert_allclose(s.to_vector()[X_POS : X_POS + 3], [1.0, 2.0, -3.0])
    assert_allclose(s.motor_speed_rad_s, [400.0] * 4)


@pytest.mark.parametrize("euler_deg", ATTITUDES_DEG)
def test_the_lowest_point_is_the_deepest_gear_point_or_the_com(paper_x_airframe, euler_deg):
    af = paper_x_airframe
    s = flying_state((0.0, 0.0, -1.0), (0.0, 0.0, 0.0), euler_deg, (0.0, 0.0, 0.0), [0.0] * 4)
    x = s.to_vector()
    r = scipy_quat(euler_deg).as_matrix()
    points = [np.array([m.pos_frd_m[0], m.pos_frd_m[1], af.landing_gear_height_m]) for m in af.motors] + [np.zeros(3)]
    deepest = max(-1.0 + (r @ p)[2] for p in points)
    ground = Ground(af, 0.0)
    assert ground.lowest_down_m(x) == pytest.approx(deepest, abs=1e-12)
    assert ground.lowest_down_m(x.tolist()) == ground.lowest_down_m(x)  # lists and arrays alike
    assert ground.clearance_m(x) == pytest.approx(-deepest, abs=1e-12)
    assert ground.contact(x) == (deepest >= 0.0)


def test_lift_off_needs_clearance_for_a_while_and_the_next_contact_is_the_touchdown(paper_x_airframe):
    af = paper_x_airframe
    tracker = AirborneTracker(Ground(af, 0.0))
    low = flying_state((0.0, 0.0, -af.landing_gear_height_m - AIRBORNE_CLEARANCE_M / 2), (0, 0, 0), (0, 0, 0), (0, 0, 0), [0] * 4)
    high = flying_state(
        (0.0, 0.0, -af.landing_gear_height_m - 2 * AIRBORNE_CLEARANCE_M), (0, 0, 0), (0, 0, 0), (0, 0, 0), [0] * 4
    )
    dt = 0.01
    steps = round(AIRBORNE_MIN_S / dt)
    for _ in range(steps - 1):
        tracker.lift_off(high.to_vector(), dt)
    tracker.lift_off(low.to_vector(), dt)  # too close again: the clock restarts
    assert not tracker.airborne and tracker.clear_time_s == 0.0
    n = 0
    while not tracker.airborne and n < 2 * steps:
        tracker.lift_off(high.to_vector(), dt)
        n += 1
    assert n in (steps, steps + 1)  # AIRBORNE_MIN_S of summed steps (0.01 s ten times sums to just under 0.1 s)
    assert not tracker.touched_down(high.to_vector())
    on = resting_state(af, 0.0, 600.0).to_vector()
    assert tracker.touched_down(on) and not tracker.airborne
    assert not tracker.touched_down(on)  # only the first contact


@pytest.mark.parametrize(
    ("vz", "euler_deg", "outcome"),
    [
        (0.5, (5.0, 0.0, 0.0), "landed"),
        (1.0, (0.0, 30.0, 0.0), "landed"),
        (1.2, (0.0, 0.0, 0.0), "crashed"),
        (0.2, (35.0, 0, 0), "crashed"),
    ],
)
def test_a_touchdown_is_judged_on_the_state_before_contact(vz, euler_deg, outcome):
    before = flying_state((0.0, 0.0, -0.2), (0.0, 0.0, vz), euler_deg, (0.0, 0.0, 0.0), [0.0] * 4).to_vector()
    now = before.copy()
    now[X_POS + 2], now[X_VEL + 2] = -0.1, 0.0
    td = Touchdown.at(2.5, before, now)
    tilt = math.degrees(math.acos(np.clip(np.array(quat_to_matrix_z(before[X_QUAT : X_QUAT + 4])), -1.0, 1.0)))
    assert td.outcome == outcome and td.vertical_speed_m_s == vz
    assert td.tilt_deg == pytest.approx(tilt, abs=1e-9)
    assert td.as_dict() == {
        "t_s": 2.5,
        "outcome": outcome,
        "vertical_speed_m_s": vz,
        "tilt_deg": td.tilt_deg,
        "pos_ned_m": [0.0, 0.0, -0.1],
    }


def quat_to_matrix_z(q) -> float:
    """R[2][2] (body z against NED down) from scipy."""
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()[2, 2]


# ---- the backends' external physics ----------------------------------------------------------------


@pytest.fixture(scope="module")
def sitl_cfg():
    return load_sitl_config(SITL_DATA / "sitl.toml")


def test_external_physics_rests_then_steps_whole_nanoseconds(sitl_cfg, paper_x_airframe):
    core = ExternalPhysics(sitl_cfg, paper_x_airframe, seed=3, noise_stream=NOISE_STREAM_ARDUPILOT)
    assert_allclose(core.plant.x[X_POS + 2], rest_down_m(paper_x_airframe, sitl_cfg.vehicle.ground_down_m), rtol=0.0)
    for _ in range(3):
        core.step(1200, np.zeros(4))
    assert core.t_ns == 3 * 833333 and not core.airborne
    assert_allclose(core.accel_ned, 0.0, atol=1e-3)  # resting
    core.set_failed(2, True)
    assert core.failed_motors == [2] and core.plant.health[1, H_LIMIT] == 0.0
    assert core.status({}, {})["failed_motors"] == [2]


@pytest.mark.parametrize(
    ("wind", "gust", "match"),
    [((1.0, 2.0), 0.0, "wind_ned_m_s"), ((31.0, 0.0, 0.0), 0.0, "wind_ned_m_s"), ((0.0, 0.0, 0.0), 11.0, "gust_sd_m_s")],
)
def test_external_physics_rejects_bad_wind_and_motors(sitl_cfg, paper_x_airframe, wind, gust, match):
    core = ExternalPhysics(sitl_cfg, paper_x_airframe, seed=None, noise_stream=NOISE_STREAM_ARDUPILOT)
    with pytest.raises(ValueError, match=match):
        core.set_wind(wind, gust)
    with pytest.raises(ValueError, match="motor = 5 out of range"):
        core.set_failed(5, True)


@pytest.mark.parametrize(
    ("text", "match"), [("2", "is not valid"), ("x@3", "is not valid"), ("5@1", "out of range"), ("1@-2", "out of range")]
)
def test_fail_at_is_checked(text, match):
    with pytest.raises(ConfigError, match=match):
        backend_io.parse_fail_at(text)
    assert backend_io.parse_fail_at("2@60") == (2, 60.0) and backend_io.parse_fail_at(None) is None


@pytest.mark.parametrize(
    ("text", "match"), [("localhost", "is not HOST:PORT"), ("h:99999", "out of range"), ("h:x", "is not HOST:PORT")]
)
def test_control_address_is_checked(text, match):
    """The backends' --control goes through the one HOST:PORT parser (failsafe.mavlink.parse_host_port)."""
    from failsafe.mavlink import parse_host_port

    with pytest.raises(ValueError, match=match):
        parse_host_port(text, "--control", allow_zero=True)
    assert parse_host_port(":9", "--control") == ("127.0.0.1", 9) and parse_host_port("9", "--control") == ("127.0.0.1", 9)
