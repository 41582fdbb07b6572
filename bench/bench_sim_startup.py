"""Start-up time of ``nhgen simulate usv-setpoint --case 1`` (the issue's target: under 2 s on 2 cores).

Start-up is the wall time of the command with ``--duration 0.1`` (ten control samples, about 20 ms of
loop): interpreter, imports, project, manifests, generated modules and the controller set-up.  The
peer measured in the same run is a bare interpreter (``python -c pass``); the full case 1 run (15 s
simulated) is reported too.  Prints one JSON object: medians over ``--repeat`` runs and ratios.

    .venv/bin/python bench/bench_sim_startup.py [--repeat 5]
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

MAIN = "import sys; from nhgen.cli import main; sys.exit(main())"


def wall(cmd) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode not in (0, 1):
        raise SystemExit(f"{cmd}: exit {r.returncode}: {r.stderr.strip()}")
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    n = ap.parse_args().repeat
    py = [sys.executable]
    cases = {
        "python_bare": py + ["-c", "pass"],
        "startup_usv_setpoint_case1": py + ["-c", MAIN, "simulate", "usv-setpoint", "--case", "1", "--duration",
                                            "0.1", "--quiet"],
        "startup_robot_avoid": py + ["-c", MAIN, "simulate", "robot-avoid", "--duration", "0.1", "--quiet"],
        "full_usv_setpoint_case1": py + ["-c", MAIN, "simulate", "usv-setpoint", "--case", "1", "--quiet"],
    }
    times = {k: [] for k in cases}
    for _ in range(n):                     # interleaved, so that machine load hits every case alike
        for k, cmd in cases.items():
            times[k].append(wall(cmd))
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {"repeat": n, "median_s": med, "min_s": {k: min(v) for k, v in times.items()},
           "startup_minus_bare_interpreter_s": med["startup_usv_setpoint_case1"] - med["python_bare"],
           "ratio_startup_to_bare": med["startup_usv_setpoint_case1"] / med["python_bare"],
           "target_s": 2.0, "meets_target": med["startup_usv_setpoint_case1"] < 2.0}
    print(json.dumps(out, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
