"""Monte Carlo throughput: offline runs per second, local processes and a Dask LocalCluster.

    .venv/bin/python bench/montecarlo.py [--runs 40] [--jobs 2] [--seed 0] [--dask-runs N] [--report OUT.json]

Both paths run the same cases (the same seed, the first ``--dask-runs`` of them through
Dask), so the figures compare like with like and the two reports must be identical
(checked here too).  ``--report`` writes the local campaign's report (survival, Wilson
interval, per-factor table), so one long measurement gives both the throughput and the
survival figures.  The machine is shared: say what else ran when quoting a figure (the
load averages before and after are in the output).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from sitl.analysis.montecarlo import build_report, campaign


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dask-runs", type=int, help="runs through the Dask LocalCluster (default: --runs; 0: skip Dask)")
    ap.add_argument("--report", help="write the local campaign's report here (JSON)")
    a = ap.parse_args(argv)
    dask_runs = a.runs if a.dask_runs is None else a.dask_runs
    if not 1 <= a.runs or not 0 <= dask_runs <= a.runs:
        ap.error(f"--runs {a.runs} / --dask-runs {dask_runs}: allowed runs >= 1 and 0 <= dask-runs <= runs")
    out = {"runs": a.runs, "jobs": a.jobs, "seed": a.seed, "cpus": os.cpu_count(), "load_average_1min_before": os.getloadavg()[0]}
    t0 = time.perf_counter()
    local = campaign(a.runs, a.seed, jobs=a.jobs, progress=False)
    wall = time.perf_counter() - t0
    out["local_runs_per_s"] = round(a.runs / wall, 3)
    out["local_wall_s"] = round(wall, 1)
    out["local_wall_min"] = round(wall / 60, 2)
    out["load_average_1min_after_local"] = os.getloadavg()[0]
    out["sim_s_per_run_mean"] = round(sum(r["row"]["sim_time_s"] for r in local) / a.runs, 1)
    report = build_report(local, a.seed, [])
    out["survived"] = report["survived"]
    out["survival_rate"] = report["survival_rate"]
    out["wilson95"] = report["wilson95"]
    if a.report:
        Path(a.report).parent.mkdir(parents=True, exist_ok=True)
        Path(a.report).write_text(json.dumps(report, indent=1, sort_keys=True))
        out["report"] = a.report
    if dask_runs:
        try:
            from dask.distributed import LocalCluster
        except ImportError:
            out["dask"] = "not installed (pip install -e '.[dask]')"
        else:
            with LocalCluster(n_workers=a.jobs, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
                t0 = time.perf_counter()
                remote = campaign(dask_runs, a.seed, dask_address=cluster.scheduler_address, progress=False)
                wall = time.perf_counter() - t0
            out["dask_runs"] = dask_runs
            out["dask_runs_per_s"] = round(dask_runs / wall, 3)
            out["dask_wall_s"] = round(wall, 1)
            out["dask_report_identical"] = json.dumps(build_report(remote, a.seed, [])) == json.dumps(
                build_report(local[:dask_runs], a.seed, [])
            )
    out["load_average_1min_after"] = os.getloadavg()[0]
    out["projected_1000_runs_min_local"] = round(1000 / out["local_runs_per_s"] / 60, 1)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
