"""The control loop at 1 kHz in real time on the sim backend and on the cross-process CAN bus, each
next to a bare sleep-and-spin loop measured just before it in the same run, with and without
real-time scheduling side by side; and the default campaign's real-time factor in simulated time.

Run: python bench/bench_loop.py [--load] [--seconds 60] [--no-can] [--no-logs] [--only rt|normal]
Each real-time line is a whole `vdlm-hil run` (the logger process writing run.mcap and run.rrd unless
--no-logs) of a campaign holding 100 % at 40 rpm: one warm-up second, then the measured steady state.
The bare lines are `vdlm_hil.run.loop.bare_loop_ns`: the loop's wait and overrun policy with no work,
and beside the rig node once more with the fixed job of `vdlm_hil.run.realtime.machine_job` (the
machine's measurement the real-time tests are judged against, `measure_machine`).
`rt` lines: the loop (and the bare loop, and the rig node) under SCHED_FIFO, pinned, memory locked
(vdlm_hil.run.realtime); `normal`: --no-rt. `--load`: the load generator (vdlm_hil.run.loadgen,
2 × cores busy processes at normal priority) runs through every line.
Goal (issue 14): with --load, p99 lateness within 2× of the bare real-time loop's and no overruns
in steady state. The bench campaign opens the overrun budget and the staleness limit as far as the
bench's rig config allows (the simulated rig's with its limits widened: it counts, it does not
stop); "max/1 s" is the most overruns within any 1 s window, what the shipped
`[safety] overrun_budget` (200 per `overrun_window_s` = 1 s) is measured against.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path

import numpy as np

from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.loadgen import Load
from vdlm_hil.run.loop import bare_loop_ns
from vdlm_hil.run.realtime import RealtimeRequest, RealtimeSession, machine_job, max_per_window
from vdlm_hil.run.runner import execute

HOLD = """
[campaign]
name = "bench-hold"
[controller]
kp_per_m = 49.29
ki_per_m_s = 1446.0
[safety]
overrun_window_s = 60.0      # the bench counts overruns: it stops only on a loop that cannot keep up for a minute,
overrun_budget = 29999       # one below the 30000 overruns (every other period) such a loop reaches in 60 s
stale_periods = 1000         # 1 s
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
PERIOD_NS = 1_000_000
BENCH_LIMITS = {"max_sensor_silence_s = 0.02": "max_sensor_silence_s = 1.0",
                "max_overrun_fraction = 0.25": "max_overrun_fraction = 0.5",
                "max_overrun_window_s = 2.0": "max_overrun_window_s = 60.0"}
"""The bench's rig: the simulated one (rigs/sim.toml) with the limits that let HOLD count rather than stop."""


def bench_rig(out: Path) -> Path:
    """rigs/sim.toml with `BENCH_LIMITS`, written into the bench's folder."""
    from drivers.calibration import SIM_RIG

    text = SIM_RIG.read_text()
    for old, new in BENCH_LIMITS.items():
        text = text.replace(old, new, 1)
    path = out / "bench-rig.toml"
    path.write_text(text)
    return path


def bare_loop(seconds: float, realtime: bool, job=None, spin_ns: int = 200_000) -> dict:
    """Lateness statistics [µs] and overruns of `bare_loop_ns` (with `job` each period) over `seconds`,
    under SCHED_FIFO (the loop's session) if `realtime`."""
    session = RealtimeSession(RealtimeRequest(enabled=realtime), say=lambda line: print(f"  ({line})"))
    with session:
        rows = bare_loop_ns(int(seconds * 1e9 / PERIOD_NS), PERIOD_NS, spin_ns, job)
    k, late, work = rows.T
    overran = late + work > PERIOD_NS
    q = np.percentile(late, [50, 99, 99.9]) / 1e3
    return {"periods": len(rows), "p50": q[0], "p99": q[1], "p99.9": q[2], "max": late.max() / 1e3,
            "overruns": int(overran.sum()), "max_per_s": max_per_window(k[overran] * PERIOD_NS * 1e-9, 1.0),
            "work_p50": np.median(work) / 1e3}


def row(name: str, s: dict, bare: dict | None = None) -> str:
    ratio = f"{s['p99'] / bare['p99']:8.2f}x" if bare and bare["p99"] > 0 else ""
    return (f"{name:<40} {s['periods']:>8} {s['p50']:>9.1f} {s['p99']:>9.1f} {s['p99.9']:>9.1f} {s['max']:>9.1f} "
            f"{s['overruns']:>9} {s['max_per_s']:>8} {ratio}")


def loop_stats(result) -> dict:
    """The steady step's timing and its overruns per 1 s window."""
    step = result.summary["steps"][1]
    if "timing" not in step:  # the run stopped before its steady state
        raise SystemExit(f"the bench run stopped before its steady state: {result.summary['stop_reason']}")
    t = step["timing"]
    times = np.array(sorted(e.t_s for e in result.events if e.kind == "overrun" and e.step == 1))
    return {"periods": t["periods"], **{k: t["lateness_us"][k] for k in ("p50", "p99", "p99.9", "max")},
            "overruns": t["overruns"], "max_per_s": max_per_window(times, 1.0), "work_p50": t["work_us"]["p50"],
            "work_p99": t["work_us"]["p99"], "status": result.summary["stop_reason"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="steady-state seconds per real-time line")
    parser.add_argument("--load", action="store_true", help="run the load generator (2 × cores busy processes) throughout")
    parser.add_argument("--no-can", action="store_true", help="skip the cross-process CAN lines")
    parser.add_argument("--no-logs", action="store_true", help="run without the recorder (no run.mcap / run.rrd)")
    parser.add_argument("--only", choices=("rt", "normal"), help="only the real-time or only the normal-priority lines")
    args = parser.parse_args()
    out = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    campaign_file = out / "hold.toml"
    campaign_file.write_text(HOLD.format(seconds=args.seconds))
    hold = load_campaign(campaign_file)
    rig = bench_rig(out)
    logs = not args.no_logs
    load = Load() if args.load else None
    print(f"1 kHz, {args.seconds:g} s steady state per line (after 1 s warm-up); lateness in µs; "
          f"recorder {'on (logger process)' if logs else 'off'}; "
          f"{f'load generator: {load.processes} busy processes' if load else 'no load generator'}; runs in {out}")
    print(f"{'loop':<40} {'periods':>8} {'p50':>9} {'p99':>9} {'p99.9':>9} {'max':>9} {'overruns':>9} {'max/1 s':>8} "
          "p99/bare")
    modes = [m for m in ("rt", "normal") if args.only in (None, m)]
    works = []
    with load if load else contextlib.nullcontext():
        for mode in modes:
            realtime = mode == "rt"
            request = RealtimeRequest(enabled=realtime)
            label = "SCHED_FIFO" if realtime else "normal priority"
            bare = bare_loop(args.seconds, realtime)
            print(row(f"bare sleep+spin, {label}", bare))
            sim = loop_stats(execute(hold, out=out, pacing="realtime", logs=logs, realtime=request, rig_config_path=rig))
            print(row(f"sim backend, {label}", sim, bare))
            works.append((f"sim, {label}", sim))
            if not args.no_can:
                from vdlm_hil.run.rig_command import start_rig_process

                from drivers.daq import DaqError

                with start_rig_process(*(() if realtime else ("--no-rt",))) as node:
                    bare = bare_loop(args.seconds, realtime)
                    print(row(f"bare sleep+spin (rig node), {label}", bare))
                    job = bare_loop(args.seconds, realtime, machine_job)  # what the real-time tests measure
                    print(row(f"bare + {job['work_p50']:.0f} µs job (rig node), {label}", job))
                    try:
                        can = loop_stats(execute(hold, backend="can", out=out, bus_options=node.daq_options,
                                                 logs=logs, realtime=request, rig_config_path=rig))
                    except DaqError as exc:  # the handshake itself cannot keep time at normal priority under load
                        print(f"{f'can, rig node in a process, {label}':<40} did not start: {exc}")
                        continue
                print(row(f"can, rig node in a process, {label}", can, bare))
                works.append((f"can, {label}", can))
    for name, s in works:
        print(f"work (read -> write) {name}: p50 {s['work_p50']:.0f} µs, p99 {s['work_p99']:.0f} µs; {s['status']}")
    t0 = time.perf_counter()
    s = execute(load_campaign(DEFAULT_CAMPAIGN), out=out, logs=logs).summary
    total = time.perf_counter() - t0
    print(f"default campaign, simulated time: {s['loop_time_s']:.1f} s of loop time in {s['wall_time_s']:.2f} s "
          f"(real-time factor {s['realtime_factor']:.1f}); the whole run with its preparation {total:.1f} s; {s['status']}")


if __name__ == "__main__":
    main()
