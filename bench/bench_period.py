"""The loop's work per period (read → estimate → safety → control → write, the record) on the sim
and virtual backends in simulated time: the default campaign, medians per run.

Run: python bench/bench_period.py [--runs 3] [--backend sim|virtual]
What it shows: the cost of the period function and of the backend interface (`read(t, period)` /
`write(t, period, command)`) per 1 ms period; compare runs made side by side (the machine is shared).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile

import numpy as np

from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.runner import execute


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--backend", choices=("sim", "virtual"), default="sim")
    args = parser.parse_args()
    campaign = load_campaign(DEFAULT_CAMPAIGN)
    medians, walls = [], []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory() as out:
            result = execute(campaign, backend=args.backend, out=out, logs=False)
        medians.append(float(np.median(result.records["work_s"])) * 1e6)
        walls.append(result.summary["wall_time_s"])
    print(f"{args.backend}, default campaign ({len(result.records)} periods), simulated time: work per period median "
          f"{', '.join(f'{m:.1f}' for m in medians)} µs per run (median of runs {statistics.median(medians):.1f} µs); "
          f"loop wall time {statistics.median(walls):.2f} s")


if __name__ == "__main__":
    main()
