"""The twin's cost (vdlm_hil/twin.py): its own real-time factor on one core (the residuals and alarms
of a default-campaign run's records in the recorder's 50-record batches, median of several passes),
and the real-time loop's p99 lateness and work with the twin in the logger process and without it,
side by side: rounds of two real-time runs of the default campaign on the sim backend, one with and
one without, in alternating order (so that a drift of the host's mood falls on both alike). Each
round gives a ratio with / without and a difference; the figures are the rounds' medians with a
90 % bootstrap interval of each, because single runs on this host spread by ×2 (a ratio whose
interval straddles ×1.10 is not resolved, whatever its median). The difference says what a ratio of
two small numbers hides: a quiet host's p99 lateness is tens of µs, and some runs' is 0.

Run: python bench/bench_twin.py [--passes 5] [--rounds 3]
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import stats

from plant.parameters import load_prototype
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.runner import execute
from vdlm_hil.twin import Twin, operating_points


def _pass(twin: Twin, records, batch: int = 50) -> float:
    """Wall time [s] of one pass of a fresh twin over the records in the recorder's batches."""
    start = time.perf_counter()
    for k in range(0, len(records), batch):
        twin.process(records[k:k + batch])
    return time.perf_counter() - start


def _median_interval(values: np.ndarray, level: float = 0.9) -> tuple[float, float]:
    """A percentile bootstrap interval of the median of `values` (the rounds resampled, seeded)."""
    ci = stats.bootstrap((values,), np.median, confidence_level=level, n_resamples=4000, method="percentile",
                         random_state=0).confidence_interval
    return ci.low, ci.high


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--passes", type=int, default=5, help="passes of the twin over the records (default 5)")
    p.add_argument("--rounds", type=int, default=3, help="real-time runs with and without the twin each (default 3)")
    args = p.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    campaign = load_campaign(DEFAULT_CAMPAIGN)
    proto = load_prototype()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("VDLM_HIL_CATALOG", str(Path(tmp) / "runs.sqlite"))
        records = execute(campaign, out=tmp, logs=False).records
        # built once before a run (the logger opens it with its sinks)
        built = Twin(proto, campaign.period_s, operating_points=operating_points(campaign.steps))
        copy.deepcopy(built).process(records[:200])  # compiled code loaded; `built` stays fresh
        seconds = statistics.median(_pass(copy.deepcopy(built), records) for _ in range(args.passes))
        loop_s = len(records) * campaign.period_s
        print(f"twin: {loop_s:g} s of records in {seconds:.3f} s (median of {args.passes}): real-time factor "
              f"{loop_s / seconds:.1f} on one core")
        os.sched_setaffinity(0, set(range(os.cpu_count())))
        figures = {True: [], False: []}
        for k in range(args.rounds):
            for twin in ((False, True) if k % 2 == 0 else (True, False)):
                r = execute(campaign, out=tmp, pacing="realtime", twin=twin).records
                figures[twin].append((np.percentile(r["lateness_s"], 99), np.percentile(r["work_s"], 99)))
        for twin in (False, True):
            late = statistics.median(f[0] for f in figures[twin]) * 1e6
            work = statistics.median(f[1] for f in figures[twin]) * 1e6
            print(f"loop {'with' if twin else 'without'} the twin: p99 lateness {late:.0f} µs, p99 work {work:.0f} µs "
                  f"(median of {args.rounds} real-time runs)")
        for k, what in enumerate(("lateness", "work")):
            with_, without = (np.array([f[k] for f in figures[t]]) for t in (True, False))
            # a p99 under 1 µs is on time (a quiet host's lateness): counted as 1 µs, so on time both ways is ×1
            ratios = np.maximum(with_, 1e-6) / np.maximum(without, 1e-6)
            diffs = (with_ - without) * 1e6
            (r_low, r_high), (d_low, d_high) = _median_interval(ratios), _median_interval(diffs)
            print(f"with / without, {what} p99: ×{np.median(ratios):.2f} (90 % interval ×{r_low:.2f}–×{r_high:.2f}), "
                  f"with − without {np.median(diffs):+.0f} µs ({d_low:+.0f} to {d_high:+.0f} µs); goal within ×1.10")
    return 0


if __name__ == "__main__":
    sys.exit(main())
