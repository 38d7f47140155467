"""The control loop at 1 kHz in real time on the sim backend and on the cross-process CAN bus, each
next to a bare sleep-and-spin loop measured just before it in the same run; and the default
campaign's real-time factor in simulated time.

Run: python bench/bench_loop.py [--seconds 60] [--no-can] [--no-logs]
Each real-time line is a whole `vdlm-hil run` (recorder with run.mcap and run.rrd unless --no-logs)
of a campaign holding 100 % at 40 rpm: one warm-up second, then the measured steady state.
Goal (issue 6): lateness p99 within 2x of the bare loop's; no overruns of a whole period in steady state.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.loop import bare_lateness_ns
from vdlm_hil.run.runner import execute

HOLD = """
[campaign]
name = "bench-hold"
[controller]
kp_per_m = 49.29
ki_per_m_s = 1446.0
[safety]
overrun_budget = 100000000   # the bench counts overruns, it does not stop on them
stale_periods = 1000000
[[step]]
name = "warm-up"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = 1.0
[[step]]
name = "steady"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = {seconds}
"""


def bare_loop(seconds: float, period_ns: int = 1_000_000, spin_ns: int = 200_000) -> dict:
    """Lateness statistics [µs] and overruns of `bare_lateness_ns` over `seconds`."""
    late, overruns = bare_lateness_ns(int(seconds * 1e9 / period_ns), period_ns, spin_ns)
    q = np.percentile(late, [50, 99, 99.9]) / 1e3
    return {"periods": len(late), "p50": q[0], "p99": q[1], "p99.9": q[2], "max": late.max() / 1e3,
            "overruns": overruns}


def row(name: str, s: dict, bare: dict | None = None) -> str:
    ratio = f"{s['p99'] / bare['p99']:8.2f}x" if bare and bare["p99"] > 0 else ""
    return (f"{name:<34} {s['periods']:>8} {s['p50']:>9.1f} {s['p99']:>9.1f} {s['p99.9']:>9.1f} {s['max']:>9.1f} "
            f"{s['overruns']:>9} {ratio}")


def loop_stats(step: dict) -> dict:
    t = step["timing"]
    return {"periods": t["periods"], **{k: t["lateness_us"][k] for k in ("p50", "p99", "p99.9", "max")},
            "overruns": t["overruns"], "work_p50": t["work_us"]["p50"], "work_p99": t["work_us"]["p99"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="steady-state seconds per real-time line")
    parser.add_argument("--no-can", action="store_true", help="skip the cross-process CAN line")
    parser.add_argument("--no-logs", action="store_true", help="run without the recorder (no run.mcap / run.rrd)")
    args = parser.parse_args()
    out = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    campaign_file = out / "hold.toml"
    campaign_file.write_text(HOLD.format(seconds=args.seconds))
    hold = load_campaign(campaign_file)
    logs = not args.no_logs
    print(f"1 kHz, {args.seconds:g} s steady state per line (after 1 s warm-up); lateness in µs; "
          f"recorder {'on' if logs else 'off'}; runs in {out}")
    print(f"{'loop':<34} {'periods':>8} {'p50':>9} {'p99':>9} {'p99.9':>9} {'max':>9} {'overruns':>9} p99/bare")
    works = []
    bare = bare_loop(args.seconds)
    print(row("bare sleep+spin", bare))
    sim = loop_stats(execute(hold, out=out, pacing="realtime", logs=logs).summary["steps"][1])
    print(row("sim backend, real time", sim, bare))
    works.append(("sim", sim))
    if not args.no_can:
        from vdlm_hil.run.rig_command import start_rig_process

        with start_rig_process() as node:
            bare = bare_loop(args.seconds)
            print(row("bare sleep+spin (rig node running)", bare))
            result = execute(hold, backend="can", out=out, bus_options=node.daq_options, logs=logs)
            can = loop_stats(result.summary["steps"][1])
        print(row("can, rig node in another process", can, bare))
        works.append(("can", can))
    for name, s in works:
        print(f"work (read -> write) {name}: p50 {s['work_p50']:.0f} µs, p99 {s['work_p99']:.0f} µs")
    t0 = time.perf_counter()
    s = execute(load_campaign(DEFAULT_CAMPAIGN), out=out, logs=logs).summary
    total = time.perf_counter() - t0
    print(f"default campaign, simulated time: {s['loop_time_s']:.1f} s of loop time in {s['wall_time_s']:.2f} s "
          f"(real-time factor {s['realtime_factor']:.1f}); the whole run with its preparation {total:.1f} s; {s['status']}")


if __name__ == "__main__":
    main()
