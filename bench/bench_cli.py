"""`vdlm-hil --help` and `vdlm-hil --version` wall time, median of --repeat runs of the installed
console script (or `python -m vdlm_hil.cli` where none is on PATH); the goal is under 0.5 s.

    python bench/bench_cli.py [--repeat 15]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys

from timing import timed


def median_s(cmd: list[str], repeat: int) -> float:
    return timed(lambda: subprocess.run(cmd, stdout=subprocess.DEVNULL, check=True), repeat)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    args = parser.parse_args()
    script = shutil.which("vdlm-hil")
    base = [script] if script else [sys.executable, "-m", "vdlm_hil.cli"]
    for option in ("--help", "--version"):
        print(f"{' '.join(base[-1:])} {option}: median {median_s(base + [option], args.repeat) * 1e3:.0f} ms "
              f"over {args.repeat} runs")
    print(f"python -c pass (interpreter start): median {median_s([sys.executable, '-c', 'pass'], args.repeat) * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
