"""Wall time of the two long analysis commands, as a user runs them (goal on 2 cores: `vdlm-hil
paper` under 15 s, issue 21; `vdlm-hil mechanism --choose-geometry`, a constrained multistart search
checked by the full model, is timed without a goal).

Each command runs as a fresh process (imports, numba cache, worker start-up included), `repeats`
times; prints every wall time, the median, and the median CPU time of the command and its workers
(on a shared machine, CPU / cores is the wall time an idle 2-core machine would at best need). Usage: python bench/bench_commands.py [repeats] [which]
with which = all | geometry | paper.
"""

import resource
import statistics
import subprocess
import sys
import tempfile
import time

COMMANDS = {
    "geometry": ["vdlm-hil", "mechanism", "--choose-geometry"],
    "paper": ["vdlm-hil", "paper", "--quiet", "--out"],
}


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed(argv: list[str], repeats: int) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds of each run."""
    walls, cpus = [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            full = argv + [out] if argv[-1] == "--out" else argv
            cpu0, t0 = _children_cpu_s(), time.perf_counter()
            subprocess.run(full, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
            cpus.append(_children_cpu_s() - cpu0)
    return walls, cpus


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    which = sys.argv[2] if len(sys.argv) > 2 else "all"
    for name, argv in COMMANDS.items():
        if which in ("all", name):
            walls, cpus = timed(argv, repeats)
            print(f"{' '.join(argv[:3]):<34} wall {', '.join(f'{t:.1f}' for t in walls)} s, median {statistics.median(walls):.1f} s; "
                  f"CPU median {statistics.median(cpus):.1f} s")


if __name__ == "__main__":
    main()
