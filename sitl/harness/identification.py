"""Identification flights of the SITL vehicle flying an airframe its file does not describe.

* :func:`fly_identification`: in loopback, the real `sitl run` and `failsafe run` on loopback UDP, the
  vehicle flown up through MAVSDK and then through the operator's own ``failsafe manoeuvre`` (a fresh
  process), the daemon's .tlog kept for ``failsafe identify``.  Real time: the manoeuvre is timed by the
  wall clock, as an operator's would be.
* :func:`fly_identification_in_process`: the SITL's vehicle core (its physics, autopilot and sensors) stepped
  in this process through the same schedule, its telemetry encoded by the SITL's own encoders into a .tlog,
  in about a second: for the unit tests and the benchmark.

The SITL flies the scenario's airframe with its [mismatch] (:func:`sitl.harness.loopback.plant_airframe_file`),
the daemon has the unchanged file, as a real vehicle and its airframe file differ.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import time
import tomllib
from contextlib import ExitStack
from pathlib import Path

from failsafe.core import manoeuvre as mv
from failsafe.daemon.tlog import TlogWriter
from failsafe.mavlink import new_encoder
from failsafe.model.resources import data_file
from sitl.harness.loopback import (
    BIN,
    EventTail,
    LoopbackError,
    Ports,
    _check_alive,
    failsafe_config,
    fly_up,
    run_keeping_sigint,
    sitl_config,
)
from sitl.harness.processes import Processes
from sitl.harness.scenario import Scenario
from sitl.model.config import load_sitl_config
from sitl.vehicle import telemetry as tm
from sitl.vehicle.core import Vehicle

# issue 18's vehicle the daemon does not know: the [mismatch] (and the backends' ``plant`` request) of its acceptance
ISSUE_18_PLANT = {"thrust_coeff_scale": 0.88, "inertia_scale": (1.25, 0.85, 1.15), "motor_time_constant_up_s": 0.045,
                  "motor_time_constant_down_s": 0.070}  # fmt: skip


def issue_18_truth(base) -> dict:
    """What identification should find for :data:`ISSUE_18_PLANT` flown on ``base`` (an Airframe), under the airframe
    file's keys (the report's ``identified``): kT scaled, kQ as the file's, the inertia scaled, the plant's lag."""
    p = ISSUE_18_PLANT
    return {
        "thrust_coeff_n_s2": base.thrust_coeff_n_s2 * p["thrust_coeff_scale"],
        "drag_coeff_n_m_s2": base.drag_coeff_n_m_s2,
        "inertia_diag_kg_m2": [i * s for i, s in zip(base.inertia_diag_kg_m2, p["inertia_scale"])],
        "motor_time_constant_up_s": p["motor_time_constant_up_s"],
        "motor_time_constant_down_s": p["motor_time_constant_down_s"],
    }


def relative_errors(identified: dict, truth: dict) -> dict:
    """Each ``truth`` key's identified value (a report's ``identified``: ``{key: {"value": ...}}``) over the truth,
    less 1, to 0.1 %."""
    import numpy as np

    return {k: np.round(np.asarray(identified[k]["value"]) / np.asarray(t) - 1.0, 3).tolist() for k, t in truth.items()}


def fly_identification(sc: Scenario, out_dir: str | Path, *, repeats: int = 1, hover_s: float = 20.0,
                       progress=print) -> Path:  # fmt: skip
    """Take off, hover ``hover_s`` (the hover-thrust acceptance's "plain take-off and 20 s hover"), fly the
    manoeuvre ``repeats`` times, stop; returns the daemon's .tlog."""
    lb = sc.loopback
    if lb is None or lb.start != "ground":
        raise LoopbackError(f'scenario {sc.name}: an identification flight starts on the ground ([loopback] start = "ground")')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ports = Ports.fresh()
    sitl_cfg = sitl_config(sc, ports, out, holds=False)
    fs_cfg = failsafe_config(sc, ports, out, lockstep=False)
    tlog = out / "failsafe.tlog"
    for old in ("sitl.json", "failsafe.tlog", "failsafe.jsonl", "manoeuvre.log"):
        (out / old).unlink(missing_ok=True)
    procs = Processes()
    with ExitStack() as stack:
        stack.callback(procs.close)
        sitl = procs.start("sitl", [str(BIN / "sitl"), "run", "--config", str(sitl_cfg), "--report", str(out / "sitl.json")],
                           out / "sitl.log")  # fmt: skip
        fs = procs.start("failsafe", [str(BIN / "failsafe"), "run", "--config", str(fs_cfg), "--log-format", "json",
                                      "--tlog", str(tlog), "--name", f"{sc.name}-identification"], out / "failsafe.jsonl")  # fmt: skip
        tail = EventTail(out / "failsafe.jsonl")
        deadline = time.monotonic() + lb.timeout_s
        while tail.first("started") is None:
            tail.poll()
            _check_alive(sitl, fs, out)
            if time.monotonic() > deadline:
                raise LoopbackError("the daemon did not start")
            time.sleep(0.05)
        url = f"udpin://127.0.0.1:{ports.gcs_client}"
        progress(f"{sc.name}: identification flight (real time), logs in {out}")
        run_keeping_sigint(fly_up(url, lb.takeoff_altitude_m, hover_s, lb.timeout_s, progress))
        argv = [str(BIN / "failsafe"), "manoeuvre", "--connect", url, "--repeats", str(repeats)]
        progress(f"  {' '.join(argv[1:])}")
        with (out / "manoeuvre.log").open("w") as fh:
            r = subprocess.run(argv, stdout=fh, stderr=subprocess.STDOUT, timeout=120 + 80 * repeats)
        _check_alive(sitl, fs, out)
        if r.returncode != 0:
            raise LoopbackError(f"failsafe manoeuvre exited {r.returncode}: {(out / 'manoeuvre.log').read_text()[-600:]}")
        progress("  manoeuvre flown")
        procs.stop("failsafe")
        procs.stop("sitl")
    return tlog


def fly_identification_in_process(sc: Scenario, tlog_path: str | Path, *, repeats: int = 1, hover_s: float = 20.0,
                                  seed: int = 1, sitl_overrides=None) -> Vehicle:  # fmt: skip
    """Fly the SITL's vehicle core (the scenario's plant: its airframe with its [mismatch]) through a take-off to
    the scenario's takeoff altitude, ``hover_s`` of hover and the manoeuvre, and write HEARTBEAT, HIGHRES_IMU,
    ACTUATOR_OUTPUT_STATUS and ESC_STATUS at the control rate into ``tlog_path`` (stamped with sim time), as
    the daemon's log would hold them.  ``sitl_overrides``: a function of the SITL config returning another
    (e.g. other noise).  Returns the vehicle (its truth, its airframe)."""
    out = Path(tlog_path).parent
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "sitl-in-process.toml"
    import tomli_w

    from sitl.harness.loopback import plant_airframe_file

    cfg = tomllib.loads(data_file("sitl", "sitl.toml").read_text())
    cfg["seed"] = seed
    cfg["vehicle"]["airframe"] = str(plant_airframe_file(sc, out))
    cfg_path.write_text(tomli_w.dumps(cfg))
    sitl_cfg = load_sitl_config(cfg_path)
    if sitl_overrides is not None:
        sitl_cfg = sitl_overrides(sitl_cfg)
    v = Vehicle(sitl_cfg, record_truth=True)
    enc = new_encoder(1, 1)
    Path(tlog_path).unlink(missing_ok=True)  # the writer appends, as the daemon's does
    tlog = TlogWriter(tlog_path)
    encoders = (tm.heartbeat, tm.actuator_output_status, tm.esc_status, tm.highres_imu)  # HIGHRES_IMU closes a sample

    def record() -> None:
        for f in encoders:
            tlog.write(f(v).pack(enc), v.t_us)

    try:
        res = v.arm(1)
        if not res.ok:
            raise RuntimeError(f"the SITL vehicle refused to arm: {res.text}")
        v.takeoff(v.home_amsl_m + sc.loopback.takeoff_altitude_m)
        climb_s = sc.loopback.takeoff_altitude_m / 1.0 + 5.0
        for _ in range(int(round((climb_s + hover_s) / v.period_s))):
            v.step()
            record()
        start = v.sample.pos_ned_m
        yaw0 = tm.euler(v.sample.quat_wxyz)[2]
        steps = mv.schedule(repeats)
        t0, i = v.t_s, 0
        while v.t_s - t0 < mv.duration_s(steps):
            while i < len(steps) and steps[i].at_s <= v.t_s - t0 + 1e-9:
                s = steps[i]
                v.autopilot.goto((start[0] + s.north_m, start[1] + s.east_m, start[2] - s.up_m), v.on_ground,
                                 yaw0 + math.radians(s.yaw_deg))  # fmt: skip
                i += 1
            v.step()
            record()
    finally:
        tlog.close()
    return v


def perturbed(sc: Scenario, **mismatch) -> Scenario:
    """``sc`` with its [mismatch] replaced."""
    from sitl.model.mismatch import Mismatch

    return dataclasses.replace(sc, mismatch=Mismatch(**mismatch))
