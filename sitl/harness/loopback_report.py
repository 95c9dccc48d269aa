"""The report of a loopback run (:func:`sitl.harness.loopback.run_loopback`), from what the processes wrote.

Three sources: the SITL's truth log and report (ground truth, touchdown), the daemon's
flight log (plan reference and controller internals) and the daemon's event log
(detection, first override, plan).  The controller rows are matched to the truth samples
at their time, and the figures are the offline runner's (:func:`sitl.harness.metrics.tracking_metrics`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from failsafe.model.record import FlightRecord
from failsafe.tools.logs import IDX, ctrl_rows
from sitl.harness.metrics import tracking_metrics
from sitl.harness.scenario import Scenario


def truth_index(t_truth_s: np.ndarray, t_rows_s: np.ndarray, period_s: float) -> np.ndarray:
    """For each controller row, the index of the truth sample at its time (-1 if none within a
    quarter period).  The rows carry their time as float32, which past about 16 s cannot hold
    the microseconds; the nearest sample is unambiguous, the samples being a period apart."""
    t_truth_s = np.asarray(t_truth_s, float)
    t_rows_s = np.asarray(t_rows_s, float)
    if t_truth_s.size == 0:
        return np.full(t_rows_s.shape, -1, dtype=np.int64)
    j = np.clip(np.searchsorted(t_truth_s, t_rows_s), 1, max(1, t_truth_s.size - 1))
    lo = np.maximum(j - 1, 0)
    hi = np.minimum(j, t_truth_s.size - 1)
    best = np.where(np.abs(t_truth_s[hi] - t_rows_s) < np.abs(t_truth_s[lo] - t_rows_s), hi, lo)
    return np.where(np.abs(t_truth_s[best] - t_rows_s) <= 0.25 * period_s, best, -1).astype(np.int64)


def build_loopback_report(sc: Scenario, out: Path, tail, finished: str, wall_time_s: float) -> tuple[dict, FlightRecord]:
    """The report and the flight record of the run in ``out`` (``tail``: the daemon's :class:`~sitl.harness.loopback.EventTail`;
    ``finished``: how the harness saw it end)."""
    srep = json.loads((out / "sitl.json").read_text())
    truth = np.load(out / "truth.npy")
    rows = np.array(ctrl_rows(out / "failsafe.tlog"))
    detected, first, planned = tail.first("detected"), tail.first("first_override"), tail.first("planned")
    end = tail.first("done") or tail.first("aborted")
    failures = [f for f in srep.get("failures", []) if f.get("kind") != "ok"]
    t_inject = failures[0]["t_s"] if failures else 0.0
    rec = FlightRecord(running_motors=(0, 0), controller=sc.controller)
    if len(rows):
        rec.running_motors = (int(rows[0][IDX["running_motor_a"]]), int(rows[0][IDX["running_motor_b"]]))
        match = truth_index(truth[:, 0], rows[:, IDX["time_s"]], sc.control_period_s)
        for r, i in zip(rows, match):
            if i < 0:
                continue
            rec.append(r[IDX["time_s"]], truth[i, 1:4], (r[IDX["ref_n_m"]], r[IDX["ref_e_m"]], r[IDX["ref_d_m"]]), r[IDX["attitude_error_rad"]],
                       r[IDX["uncontrolled_angle_rad"]], truth[i, 13], r[IDX["motor1_rad_s"] : IDX["motor4_rad_s"] + 1], bool(r[IDX["saturated"]]))  # fmt: skip
    a = rec.arrays()
    t = a["t_s"]
    plan_t0 = planned["sim_time_s"] if planned else (t[0] if len(t) else 0.0)
    descent = plan_t0 + (planned["descent_start_s"] if planned else math.inf)
    tracked = t <= descent
    touch = [td for td in srep.get("touchdowns", []) if td["t_s"] >= t_inject]
    td = touch[0] if touch else None
    outcome = td["outcome"] if td else ("timeout" if finished == "timeout" else "diverged")
    site = planned["site_ned_m"] if planned else None
    # sink below the plan, with the plan moved to start at the altitude of the injection
    # (it starts from the state measured a sample after it, which may already be lower)
    z_inject = float(np.interp(t_inject, truth[:, 0], truth[:, 3])) if len(truth) else 0.0
    offset = (planned["start_pos_ned_m"][2] - z_inject) if planned else 0.0
    sink = a["pos_ned_m"][tracked][:, 2] - a["ref_pos_ned_m"][tracked][:, 2] + offset if len(t) else np.array([])
    applied = srep.get("offboard", {}).get("first_applied_t_s")
    second = None
    if sc.loopback.second_failed_motor is not None:
        # the daemon's word on the second failure, and how long after it failed (sim time)
        said = tail.first("second_failure_out_of_scope") or tail.first("second_failure_same_axis")
        t_second = failures[1]["t_s"] if len(failures) > 1 else t_inject
        unflyable = tail.first("unflyable")
        second = {
            "motor": sc.loopback.second_failed_motor,
            "failed_at_s": t_second,
            "event": said["event"] if said else None,
            "reported_after_ms": (said["time_s"] - t_second) * 1e3 if said else float("nan"),
            "unflyable_after_ms": (said["time_s"] + unflyable["after_s"] - t_second) * 1e3 if said and unflyable else None,
        }
    report = {
        "scenario": sc.name,
        "controller": sc.controller,
        "gyroscopics": sc.gyroscopics,
        "mode": "loopback",
        "outcome": outcome,
        **tracking_metrics(rec, descent),
        "touchdown_speed_m_s": td["vertical_speed_m_s"] if td else float("nan"),
        "touchdown_tilt_deg": td["tilt_deg"] if td else float("nan"),
        "touchdown_position_error_m": math.dist(td["pos_ned_m"][:2], site[:2]) if td and site else float("nan"),
        "max_altitude_loss_m": max(0.0, float(np.max(sink))) if sink.size else float("nan"),
        "detection_latency_ms": (detected["time_s"] - t_inject) * 1e3 if detected else float("nan"),
        "engage_latency_ms": first["engage_latency_ms"] if first and first.get("engage_latency_ms") is not None else float("nan"),
        "override_in_effect_ms": (applied - t_inject) * 1e3 if applied is not None else float("nan"),
        # the daemon's last event, not when the harness stopped the SITL (that depends on the wall clock)
        "sim_time_s": end["sim_time_s"] if end and end.get("sim_time_s") is not None else srep["sim_time_s"],
        "wall_time_s": wall_time_s,
        "seed": sc.seed,
        "failed_motor": sc.failed_motor,
        "second_failure": second,
        "daemon_result": finished,
    }
    return report, rec
