"""SITL vehicle process (`sitl run`) benchmarks; prints figures, asserts nothing.

  * lockstep real-time factor: `sitl run --lockstep` with full telemetry on both links
    and no companion (free running), the healthy quad holding a hover; sim seconds per
    wall second of the serving loop (target >= 20x);
  * CPU use in real-time mode: `sitl run` at speed 1 with full telemetry, hovering;
    CPU seconds per wall second of the serving loop, startup (imports, numba cache
    load) excluded (target <= 25 % of one core).

Telemetry goes to two local UDP sockets that are bound but never read (the kernel drops
what does not fit), so the SITL pays the full encode-and-send cost.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
READY = re.compile(r"ready: ")
LOCKSTEP_SIM_S = 120.0
REALTIME_SIM_S = 20.0


def sink() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def run_sitl(extra: list[str], sim_s: float) -> dict:
    a, b = sink(), sink()
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [
            sys.executable,
            "-m",
            "sitl",
            "run",
            "--start",
            "sitl/data/starts/hover.toml",
            "--duration",
            str(sim_s),
            "--report",
            str(report),
            "--onboard-bind",
            "127.0.0.1:0",
            "--gcs-bind",
            "127.0.0.1:0",
            "--onboard-remote",
            f"127.0.0.1:{a.getsockname()[1]}",
            "--gcs-remote",
            f"127.0.0.1:{b.getsockname()[1]}",
            *extra,
        ]
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            assert p.stderr is not None
            for line in p.stderr:
                if READY.search(line):
                    break
            ticks0, wall0 = cpu_ticks(p.pid), time.monotonic()
            _, status, usage = os.wait4(p.pid, 0)
            wall = time.monotonic() - wall0
            p.returncode = os.waitstatus_to_exitcode(status)
        finally:
            if p.returncode is None:
                p.kill()
                p.wait()
            a.close()
            b.close()
        if p.returncode != 0:
            raise SystemExit(f"sitl run failed ({p.returncode}): {' '.join(cmd)}")
        rep = json.loads(report.read_text())
    hz = os.sysconf("SC_CLK_TCK")
    cpu = usage.ru_utime + usage.ru_stime - ticks0 / hz
    return {"report": rep, "wall_s": wall, "cpu_s": cpu}


def main() -> int:
    print(f"sitl run benchmarks (python {sys.version.split()[0]}, {os.cpu_count()} cpus)")
    r = run_sitl(["--lockstep"], LOCKSTEP_SIM_S)
    rt = r["report"]["runtime"]
    sent = sum(link["sent"] for link in rt["links"].values())
    print(
        f"  lockstep, full telemetry, no companion: {rt['real_time_factor']:.1f}x real time "
        f"({LOCKSTEP_SIM_S:.0f} s sim in {rt['wall_time_s']:.2f} s; {sent / rt['wall_time_s']:.0f} datagrams/s sent; target >= 20x)"
    )
    r = run_sitl([], REALTIME_SIM_S)
    rt = r["report"]["runtime"]
    pct = 100.0 * r["cpu_s"] / r["wall_s"]
    print(
        f"  real time x1, full telemetry: CPU {pct:.1f} % of one core "
        f"({r['cpu_s']:.2f} CPU s over {r['wall_s']:.2f} s wall, real-time factor {rt['real_time_factor']:.3f}; target <= 25 %)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
