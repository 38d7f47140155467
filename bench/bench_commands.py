"""Wall time of the two long analysis commands, as a user runs them (goals on 2 cores:
`vdlm-hil mechanism --choose-geometry` under 60 s, `vdlm-hil paper` under 30 s).

Each command runs as a fresh process (imports, numba cache, worker start-up included), `repeats`
times; prints every time and the median. Usage: python bench/bench_commands.py [repeats] [which]
with which = all | geometry | paper.
"""

import statistics
import subprocess
import sys
import tempfile
import time

COMMANDS = {
    "geometry": ["vdlm-hil", "mechanism", "--choose-geometry"],
    "paper": ["vdlm-hil", "paper", "--quiet", "--out"],
}


def timed(argv: list[str], repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            full = argv + [out] if argv[-1] == "--out" else argv
            t0 = time.perf_counter()
            subprocess.run(full, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    which = sys.argv[2] if len(sys.argv) > 2 else "all"
    for name, argv in COMMANDS.items():
        if which in ("all", name):
            times = timed(argv, repeats)
            print(f"{' '.join(argv[:3]):<34} runs {', '.join(f'{t:.1f}' for t in times)} s; median {statistics.median(times):.1f} s")


if __name__ == "__main__":
    main()
