"""Resilience figures (issue 11): hover_failure from 5 m, real time, real processes, the
impairment relay on the onboard link.  Prints one line per run and a table of N landed of M.

    .venv/bin/python bench/resilience.py loss --loss 0.2 --runs 10
    .venv/bin/python bench/resilience.py delay --runs 3           # 20 +- 10 ms, reordering, 10 % loss
    .venv/bin/python bench/resilience.py delay --scenario hover_failure_x --runs 3   # the same, the product's airframe
    .venv/bin/python bench/resilience.py blackout --blackout 1.0 --runs 2
    .venv/bin/python bench/resilience.py link --delay-ms 20 --jitter-ms 10 --reorder --loss 0 --tau 0.05 --runs 3
    .venv/bin/python bench/resilience.py kill --after 3 --runs 2   # kill -9 mid-landing, restarted at once
    .venv/bin/python bench/resilience.py sigterm --runs 2

Slow (about 30 s of wall time a run) and load-sensitive: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from failsafe.model.resources import data_dir  # noqa: E402
from sitl.harness.loopback import EventTail, run_loopback  # noqa: E402
from sitl.harness.relay import Impairment  # noqa: E402
from sitl.harness.scenario import LinkSpec, load_scenario  # noqa: E402

SCENARIO = data_dir("sitl") / "scenarios" / "hover_failure.toml"


def events(out: Path) -> list[dict]:
    t = EventTail(out / "failsafe.jsonl")
    t.poll()
    return t.events


def first(evs, name):
    return next((e for e in evs if e.get("event") == name), None)


def with_link(sc, link: LinkSpec | None):
    return dataclasses.replace(sc, loopback=dataclasses.replace(sc.loopback, link=link))


def with_tau(sc, tau_s: float | None):
    """The motor lag of issue 8 (both time constants, for the daemon's model and the SITL's plant)."""
    if tau_s is None:
        return sc
    act = dataclasses.replace(sc.actuation, motor_time_constant_up_s=tau_s, motor_time_constant_down_s=tau_s)
    return dataclasses.replace(sc, actuation=act)


def impaired_run(link: LinkSpec, out: Path, tau_s: float | None = None, scenario: Path = SCENARIO) -> dict:
    sc = with_tau(with_link(load_scenario(scenario), link), tau_s)
    report, _ = run_loopback(sc, out, lockstep=False, progress=lambda *a: None)
    evs = events(out)
    conf = first(evs, "control_confirmed")
    return {
        "outcome": report["outcome"],
        # sim time from the failure: detected, and the first override the vehicle applied (the reaction)
        "detection_ms": report.get("detection_latency_ms"),
        "override_in_effect_ms": report.get("override_in_effect_ms"),
        "engage_time_ms": conf["engage_time_ms"] if conf else None,
        "mode_requests": conf["mode_requests"] if conf else None,
        "confirmed_by": conf["by"] if conf else None,
        "max_altitude_loss_m": round(report["max_altitude_loss_m"], 3),
        "touchdown_speed_m_s": round(report["touchdown_speed_m_s"], 3),
        "stale_spells": sum(e["event"] == "telemetry_stale" for e in evs),
        "relay": report.get("link", {}).get("relay"),
        **(blackout_cost(out) if link.blackout_s > 0 else {}),
    }


def _wall(e: dict) -> float:
    from datetime import datetime

    return datetime.fromisoformat(e["ts"].replace("Z", "+00:00")).timestamp()


def process_run(case: str, after_s: float, seed: int, out: Path, failsafe: str | None = None) -> dict:
    """kill -9 (restarted at once, as systemd with RestartSec=0) or SIGTERM, ``after_s`` of wall
    time after the daemon's plan; real time, the relay (no impairment) on the onboard link.  ``failsafe``:
    the daemon's command (default: the one beside this interpreter), e.g. a wheel install's."""
    import asyncio
    import subprocess
    from contextlib import ExitStack

    from sitl.harness.loopback import BIN, Ports, failsafe_config, fly_up, relay_argv, sitl_config
    from sitl.harness.processes import Processes

    sc = with_link(load_scenario(SCENARIO), LinkSpec(seed=seed))
    lb = sc.loopback
    out.mkdir(parents=True, exist_ok=True)
    ports = Ports.fresh(relay=True)
    s_cfg, f_cfg = sitl_config(sc, ports, out), failsafe_config(sc, ports, out, lockstep=False)
    procs = Processes()
    rec: dict = {}
    with ExitStack() as stack:
        stack.callback(procs.close)
        procs.start("relay", relay_argv(lb.link, ports, out), out / "relay.log")
        procs.start(
            "sitl", [str(BIN / "sitl"), "run", "--config", str(s_cfg), "--report", str(out / "sitl.json")], out / "sitl.log"
        )

        def daemon(k: int):
            return procs.start(f"failsafe{k}", [failsafe or str(BIN / "failsafe"), "run", "--config", str(f_cfg), "--log-format", "json",
                                                "--tlog", str(out / f"failsafe{k}.tlog")], out / f"failsafe{k}.jsonl")  # fmt: skip

        d1 = daemon(1)
        t1 = EventTail(out / "failsafe1.jsonl")
        t0 = time.monotonic()
        while t1.first("started") is None:
            t1.poll()
            if time.monotonic() - t0 > 60:
                raise RuntimeError("daemon 1 did not start")
            time.sleep(0.05)
        asyncio.run(
            fly_up(f"udpin://127.0.0.1:{ports.gcs_client}", lb.takeoff_altitude_m, lb.settle_s, lb.timeout_s, lambda *a: None)
        )
        subprocess.run([str(BIN / "failsafe"), "inject", "--motor", str(sc.failed_motor), "--connect",
                        f"udpin://127.0.0.1:{ports.gcs_client}"], capture_output=True, timeout=60, check=True)  # fmt: skip
        while t1.first("planned") is None:
            t1.poll()
            if time.monotonic() - t0 > 120:
                raise RuntimeError("daemon 1 never planned")
            time.sleep(0.01)
        time.sleep(after_s)
        tail = t1
        if case == "kill":
            t_kill = time.time()
            os.killpg(d1.pid, signal.SIGKILL)
            d1.wait(5)
            daemon(2)  # at once
            tail = EventTail(out / "failsafe2.jsonl")
            rec["kill_unix_s"] = t_kill
        else:
            os.killpg(d1.pid, signal.SIGTERM)
        end = time.monotonic() + 60
        result = None
        while result is None and time.monotonic() < end:
            for e in tail.poll():
                if e["event"] in ("done", "aborted"):
                    result = e["event"]
                elif e["event"] == "vehicle_statustext" and str(e.get("text", "")).startswith("Touchdown: crashed"):
                    result = "crashed"
            time.sleep(0.02)
        if case == "sigterm":
            rec["exit_status"] = d1.wait(30)
        time.sleep(0.3)
        for n in ("failsafe2", "failsafe1", "sitl", "relay"):
            procs.stop(n)
        tail.poll()
    srep = json.loads((out / "sitl.json").read_text())
    td = [t for t in srep.get("touchdowns", []) if t["t_s"] > 1.0]
    rec["outcome"] = td[-1]["outcome"] if td else "in_air"
    rec["daemon_result"] = result
    rec["touchdown_speed_m_s"] = td[-1]["vertical_speed_m_s"] if td else None
    evs = tail.events
    if case == "kill":
        res, first_ov = first(evs, "resuming"), first(evs, "first_override")
        if res and res.get("fast_path_first_frame_unix_s"):
            rec["kill_to_first_frame_ms"] = round((res["fast_path_first_frame_unix_s"] - rec["kill_unix_s"]) * 1e3, 1)
            rec["exec_to_first_frame_ms"] = res["fast_path_first_frame_since_exec_ms"]
        if first_ov:
            rec["kill_to_first_override_ms"] = round((_wall(first_ov) - rec["kill_unix_s"]) * 1e3, 1)
            rec["exec_to_first_override_ms"] = first_ov.get("since_exec_ms")
        st = first(evs, "started")
        if st:
            rec["kill_to_started_ms"] = round((_wall(st) - rec["kill_unix_s"]) * 1e3, 1)
        cut = [e for e in first_events(out / "failsafe2.jsonl") if "override stream lost" in str(e.get("text", ""))]
        rec["vehicle_cut_motors"] = bool(cut)
    else:
        names = [e["event"] for e in evs]
        rec["events"] = [
            n
            for n in names
            if n in ("stop_deferred", "touchdown", "done", "landing_finished_before_stop", "stop_forced", "aborted", "stopped")
        ]
    return rec


def blackout_cost(out: Path) -> dict:
    """Altitude the blackout cost: the sink below the plan from the start of the stale spell to
    2 s after telemetry resumed, less the sink when it began (truth from the SITL, the plan's
    reference from the daemon's flight log, interpolated across the gap)."""
    import numpy as np

    from failsafe.tools.logs import IDX, ctrl_rows

    evs = events(out)
    planned = first(evs, "planned")
    stale = next(
        (e for e in evs if e["event"] == "telemetry_stale" and planned and e["sim_time_s"] > planned["sim_time_s"]), None
    )
    if stale is None:
        return {}
    resumed = next((e for e in evs if e["event"] == "telemetry_resumed" and e["time_s"] >= stale["sim_time_s"]), None)
    truth = np.load(out / "truth.npy")
    rows = np.array(ctrl_rows(out / "failsafe.tlog"))
    t_ref, z_ref = rows[:, IDX["time_s"]], rows[:, IDX["ref_d_m"]]
    t0 = stale["sim_time_s"]
    t1 = (resumed["time_s"] if resumed else t0) + 2.0
    sel = (truth[:, 0] >= t0) & (truth[:, 0] <= t1)
    err = truth[sel, 3] - np.interp(truth[sel, 0], t_ref, z_ref)  # + = below the plan
    return {"blackout_sim_s": round((resumed["time_s"] - t0) if resumed else float("nan"), 3),
            "blackout_altitude_cost_m": round(float(err.max() - err[0]), 3) if err.size else None}  # fmt: skip


def first_events(path: Path) -> list[dict]:
    t = EventTail(path)
    t.poll()
    return t.events


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("case", choices=("loss", "delay", "link", "blackout", "none", "kill", "sigterm"))
    ap.add_argument("--after", type=float, default=3.0, help="kill/sigterm: wall seconds after the plan")
    ap.add_argument("--loss", type=float, default=0.2)
    ap.add_argument("--blackout", type=float, default=1.0)
    ap.add_argument("--direction", choices=("to_daemon", "to_vehicle", "both"), default="to_daemon")
    ap.add_argument("--delay-ms", type=float, default=20.0, help="link: mean one-way delay, both directions")
    ap.add_argument("--jitter-ms", type=float, default=10.0, help="link: delay uniform in delay +- jitter")
    ap.add_argument(
        "--reorder", action=argparse.BooleanOptionalAction, default=True, help="link: each datagram's delay drawn on its own"
    )
    ap.add_argument(
        "--jitter-dir",
        choices=("both", "to_daemon", "to_vehicle"),
        default="both",
        help="link: the direction(s) with the jitter and loss (the other gets the delay alone)",
    )
    ap.add_argument("--tau", type=float, default=None, help="motor time constant, s, up and down (default: the airframe's)")
    ap.add_argument("--scenario", default="hover_failure",
                    help="loss/delay/link/blackout/none: a shipped scenario (sitl/data/scenarios/NAME.toml); "
                         "hover_failure_x is the product's airframe (issue 19's relay acceptance)")  # fmt: skip
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--seed0", type=int, default=1)
    ap.add_argument("--json", help="append each run's record here (JSON lines)")
    ap.add_argument("--failsafe", metavar="COMMAND", help="kill/sigterm: the daemon to run, e.g. a wheel install's bin/failsafe")
    ap.add_argument("--busy", action="store_true", help="keep one core busy with a spinning process during each run")
    args = ap.parse_args()
    busy = None
    if args.busy:
        import subprocess

        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    rows = []
    for k in range(args.runs):
        seed = args.seed0 + k
        link = None
        if args.case in ("kill", "sigterm"):
            label = args.case
        elif args.case == "loss":
            imp = Impairment(loss=args.loss)
            link = LinkSpec(to_daemon=imp, to_vehicle=imp, seed=seed)
            label = f"{args.loss:.0%} loss both ways"
        elif args.case == "delay":
            imp = Impairment(loss=0.1, delay_s=0.02, jitter_s=0.01, reorder=True)
            link = LinkSpec(to_daemon=imp, to_vehicle=imp, seed=seed)
            label = "20 +- 10 ms, reordering, 10% loss"
        elif args.case == "link":
            imp = Impairment(loss=args.loss, delay_s=args.delay_ms * 1e-3, jitter_s=args.jitter_ms * 1e-3, reorder=args.reorder)
            clean = Impairment(delay_s=args.delay_ms * 1e-3)  # the other direction: the delay alone
            link = LinkSpec(to_daemon=imp if args.jitter_dir != "to_vehicle" else clean,
                            to_vehicle=imp if args.jitter_dir != "to_daemon" else clean, seed=seed)  # fmt: skip
            label = (f"{args.delay_ms:g} +- {args.jitter_ms:g} ms{', reordering' if args.reorder else ''}, "
                     f"{args.loss:.0%} loss" + ("" if args.jitter_dir == "both" else f" (jitter and loss {args.jitter_dir} only)"))  # fmt: skip
        elif args.case == "blackout":
            link = LinkSpec(seed=seed, blackout_s=args.blackout, blackout_after_plan_s=2.0, blackout_direction=args.direction)
            label = f"{args.blackout:g} s blackout ({args.direction}) 2 s into the plan"
        else:
            link = LinkSpec(seed=seed)
            label = "relay, no impairment"
        if args.tau is not None:
            label += f", tau {args.tau * 1e3:g} ms"
        out = Path(tempfile.mkdtemp(prefix=f"resil-{args.case}-"))
        t0 = time.monotonic()
        try:
            if args.case in ("kill", "sigterm"):
                label = f"{args.case} {args.after:g} s into the landing"
                rec = process_run(args.case, args.after, seed, out, failsafe=args.failsafe)
            else:
                rec = impaired_run(link, out, args.tau, data_dir("sitl") / "scenarios" / f"{args.scenario}.toml")
        except Exception as exc:  # noqa: BLE001 - a failed run is a result too
            rec = {"outcome": f"error: {type(exc).__name__}: {str(exc)[:200]}"}
        rec.update(case=label, seed=seed, wall_s=round(time.monotonic() - t0, 1), out=str(out))
        rows.append(rec)
        print(json.dumps({k: v for k, v in rec.items() if k != "relay"}), flush=True)
        if args.json:
            with open(args.json, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
    if busy is not None:
        busy.kill()
    landed = sum(r["outcome"] == "landed" for r in rows)
    eng = [r["engage_time_ms"] for r in rows if r.get("engage_time_ms") is not None]
    figs = f"median {sorted(eng)[len(eng) // 2]:.0f}, max {max(eng):.0f}" if eng else "n/a"
    print(f"{rows[0]['case']}: landed {landed} of {len(rows)}; engagement time ms: {figs}")
    for key in ("kill_to_first_frame_ms", "exec_to_first_override_ms", "kill_to_first_override_ms"):
        vals = sorted(r[key] for r in rows if r.get(key) is not None)
        if vals:
            print(f"  {key}: {vals[0]:.0f}-{vals[-1]:.0f} (median {vals[len(vals) // 2]:.0f}) over {len(vals)} runs")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    sys.exit(main())
