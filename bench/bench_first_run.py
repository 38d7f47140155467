"""The first `vdlm-hil run` after installing against a later one: the first compiles the numba
kernels into an empty cache, the second loads them. Pairs of runs, each pair with a fresh
NUMBA_CACHE_DIR, in a temporary folder; prints the median wall and CPU (user + sys) time of each.

    python bench/bench_first_run.py [--pairs 3]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time


def timed(cmd: list[str], cwd: str, env: dict) -> tuple[float, float]:
    """(wall, CPU of the child) seconds of one run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=3)
    args = parser.parse_args()
    cmd = [sys.executable, "-m", "vdlm_hil.cli", "run", "--quiet", "--no-logs"]
    cold, warm = [], []
    for k in range(args.pairs):
        with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as folder:
            env = {**os.environ, "NUMBA_CACHE_DIR": cache}
            cold.append(timed(cmd, folder, env))
            warm.append(timed(cmd, folder, env))
        print(f"pair {k + 1}: first run {cold[-1][0]:.1f} s wall / {cold[-1][1]:.1f} s CPU, "
              f"later run {warm[-1][0]:.1f} s wall / {warm[-1][1]:.1f} s CPU; load {os.getloadavg()[0]:.1f}")
    for name, runs in (("first run (compiles)", cold), ("later run (cached)", warm)):
        print(f"{name}: median {statistics.median(w for w, _ in runs):.1f} s wall, "
              f"{statistics.median(c for _, c in runs):.1f} s CPU over {args.pairs} runs")
    print(f"compiling: median {statistics.median(c - w for (_, c), (_, w) in zip(cold, warm)):.1f} s CPU")


if __name__ == "__main__":
    main()
