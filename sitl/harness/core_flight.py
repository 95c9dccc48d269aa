"""The daemon's pure machine (failsafe/core/machine.py) flying our physics, no sockets: a propeller lost at a
5 m hover, the engagement, the birotor's capture and descent, and optionally a second propeller lost later.

Each override acts when the machine says it will (``effect_time_s``); the IMU (the gyro and the mean specific
force of the period) closes each 10 ms sample, before the sample itself, as the daemon's policy feeds them.
tests/test_daemon_core.py judges the machine on it; bench/pair_monitor.py times its steps.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from failsafe.control.controllers.base import VehicleState
from failsafe.core.detection import Detection
from failsafe.core.machine import FailsafeMachine, Override, Phase
from failsafe.core.telemetry import Sample
from sitl.model.failures import PROPELLER_LOSS, apply_health
from sitl.model.physics import X_OMEGA, X_POS, X_QUAT, X_VEL, Plant
from sitl.model.sensors import MeanAcceleration, specific_force_frd
from sitl.model.start import flying_state

T0_S, PERIOD_S, PHYSICS_STEPS = 10.0, 0.01, 10


def esc_report(motor: int, time_s: float) -> Detection:
    """An ESC's failure flag for ``motor`` at ``time_s``."""
    return Detection(motor, "propeller_loss", "esc_failure_flags", time_s)


@dataclass
class CoreFlight:
    machine: FailsafeMachine
    log: list = field(default_factory=list)  # (s after the engagement, action)
    peak_pair_cusum_s: float = 0.0  # the pair monitor's highest CUSUM of evidence after an IMU sample
    step_ns: list = field(default_factory=list)  # per sample: the machine's IMU and sample calls (with ``clock``)


def fly_machine(machine: FailsafeMachine, first: int, second: int | None = None, *, second_at_s: float = 0.5,
                report_after_s: float | None = 0.0, seconds: float = 1.0, vehicle_outputs: bool = True,
                report=esc_report, clock=None) -> CoreFlight:  # fmt: skip
    """Fly ``machine`` (armed, not yet engaged) in our physics on its own airframe from a 5 m hover: ``first`` loses
    its propeller and is reported (``report``) at once; ``second`` (if any) loses its propeller ``second_at_s`` later
    and is reported ``report_after_s`` after that (None: never).  ``vehicle_outputs`` False: the machine never heard
    the quad's own outputs.  ``clock`` (e.g. time.perf_counter_ns) times the machine's calls of each sample."""
    af, m = machine.airframe, machine
    wq, wmax = af.hover_motor_speed_quad_rad_s, af.motor_speed_max_rad_s
    plant = Plant(af, flying_state((0.0, 0.0, -5.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), [wq] * 4))
    lost = {first}

    def now_sample(t):
        x = plant.x.tolist()
        st = VehicleState(tuple(x[X_POS : X_POS + 3]), tuple(x[X_VEL : X_VEL + 3]), tuple(x[X_QUAT : X_QUAT + 4]),
                          tuple(x[X_OMEGA : X_OMEGA + 3]))  # fmt: skip
        return Sample(t, int(round(t * 1e6)), st)

    def lose():
        apply_health(plant, [PROPELLER_LOSS if i + 1 in lost else None for i in range(4)])

    m.on_status(True, False, 3, 2, 0.0)
    if vehicle_outputs:
        m.on_outputs(T0_S - 0.5, [wq / wmax] * 4)  # the quad's own outputs: what the rotors have at the engagement
    m.on_sample(now_sample(T0_S), 0.0)
    lose()
    acts = m.on_detection(report(first, T0_S), 0.0) + m.on_status(True, True, 6, None, 0.0)
    out = CoreFlight(m)
    pending, applied = deque(), [wq] * 4
    accel = MeanAcceleration(plant.x[X_VEL : X_VEL + 3])
    reported = False
    for k in range(int(round(seconds / PERIOD_S))):
        t = T0_S + k * PERIOD_S
        for a in acts:
            out.log.append((round(t - T0_S, 3), a))
            if isinstance(a, Override):
                pending.append((m.effect_time_s(m.last_sample), [c * wmax for c in a.controls]))
        if m.phase not in (Phase.ENGAGING, Phase.LANDING):
            break
        accel.start(plant.x[X_VEL : X_VEL + 3])
        for j in range(PHYSICS_STEPS):
            while pending and pending[0][0] <= t + j * plant.dt_s + 1e-9:
                applied = pending.popleft()[1]
            plant.advance(applied, 1)
        t1 = t + PERIOD_S
        if second is not None and second not in lost and t1 - T0_S >= second_at_s:
            lost.add(second)
            lose()
        x = plant.x
        sf = specific_force_frd(x[X_QUAT : X_QUAT + 4], accel.end(x[X_VEL : X_VEL + 3], PERIOD_S), af.gravity_m_s2)
        gyro = tuple(x[X_OMEGA : X_OMEGA + 3])
        sample = now_sample(t1)
        due = second is not None and report_after_s is not None and not reported
        due = due and t1 - T0_S >= second_at_s + report_after_s
        c0 = clock() if clock else 0
        acts = m.on_imu(t1, gyro, sf)
        if m.pair_monitor is not None:
            out.peak_pair_cusum_s = max(out.peak_pair_cusum_s, max(m.pair_monitor.cusum))
        if due:
            reported = True
            acts += m.on_detection(report(second, t1), t1 - T0_S)
        acts += m.on_sample(sample, t1 - T0_S)
        if clock:
            out.step_ns.append(clock() - c0)
    return out
