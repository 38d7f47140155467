"""The console's live status line (vdlm_hil.operator.console.StatusLine) against the loop: the cost
of one redraw, and the loop's lateness and work with and without the line, side by side.

Run: python bench/bench_status_line.py [--seconds 5] [--repeats 3]
First figure: the median time of one `StatusLine.update()` (read the ring's last record, format
the line, hand it to tqdm, which writes to /dev/null here) over 2000 calls, and what share of one
CPU that is at the progress thread's 0.2 s interval. Then a hold campaign paced in real time
(SCHED_FIFO where the machine grants it, else normal priority, said on the line), `--repeats`
runs with and `--repeats` without the line, interleaved, each through `execute` with the progress
bar on: the medians of the runs' lateness p99 and work p99 [µs] and their overruns.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from vdlm_hil.operator.console import StatusLine
from vdlm_hil.run.campaign import load_campaign
from vdlm_hil.run.runner import execute
from vdlm_hil.run.summary import realtime_line
from vdlm_hil.run.watch import WATCH_INTERVAL_S

HOLD = """
[campaign]
name = "bench-status"
[controller]
kp_per_m = 49.29
ki_per_m_s = 1446.0
[[step]]
name = "hold"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = {seconds}
"""


class Ring:
    """The fields of a `SampleRing` that `StatusLine` reads, over a run's records."""

    def __init__(self, records):
        self.buffer, self.count, self.capacity = records, len(records), len(records)


def redraw_cost_s(result, campaign) -> float:
    """Median seconds of one redraw over 2000, on a run's records (a nominal run: no alarm bit set,
    so the line names no alarm and needs no specs)."""
    with open(os.devnull, "w") as null:
        line = StatusLine(Ring(result.records), [], [s.name for s in campaign.steps], file=null)
        times = []
        for _ in range(2000):
            start = time.perf_counter()
            line.update()
            times.append(time.perf_counter() - start)
        line.close()
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hold.toml"
        path.write_text(HOLD.format(seconds=args.seconds))
        campaign = load_campaign(path)
        warm = execute(campaign, out=tmp, logs=False)  # the kernels compiled, a run's records to draw
        cost = redraw_cost_s(warm, campaign)
        print(f"one redraw: {cost * 1e6:.1f} µs (median of 2000); at one per {WATCH_INTERVAL_S:g} s: "
              f"{cost / WATCH_INTERVAL_S * 100:.4f} % of one CPU")
        figures = {True: [], False: []}
        grant = ""
        for _ in range(args.repeats):
            for status in (True, False):
                with open(os.devnull, "w") as null, contextlib.redirect_stderr(null):
                    r = execute(campaign, out=tmp, logs=False, pacing="realtime", progress=True, status=status)
                t = r.summary["timing"]
                figures[status].append((t["lateness_us"]["p99"], t["work_us"]["p99"], t["overruns"]))
                grant = realtime_line(r.summary.get("realtime"), r.summary.get("pacing"))
        print(f"{args.repeats} × {args.seconds:g} s real-time hold per case, interleaved ({grant}):")
        for status, rows in figures.items():
            late, work, over = zip(*rows)
            print(f"  status line {'on ' if status else 'off'}: lateness p99 {statistics.median(late):8.1f} µs, "
                  f"work p99 {statistics.median(work):8.1f} µs, overruns {list(over)}")


if __name__ == "__main__":
    sys.exit(main())
