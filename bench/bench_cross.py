"""The cross-process path before and after a change, side by side in one session: the `can` backend
in real time against `vdlm-hil rig` in another process over socketcand on 127.0.0.1, run in turn
from an older revision of the source tree (`--before`, exported with `git archive`) and from this
one, each run beside a fresh measurement of the machine (the bare SCHED_FIFO loop with its job,
`vdlm_hil.run.realtime.measure_machine`, taken just before the pair).

Run: python bench/bench_cross.py [--before REV] [--reps 5] [--seconds 10] [--logs] [--corun-us 300] [--load]

Each run holds 100 % at 40 rpm for `--seconds` after a 1 s warm-up (bench_loop.py's campaign: overruns
counted, not stopped on)
and reports, for its steady step: overruns per second, lateness p99, the wake-up's overshoot p99
(how long after its planned end the loop's sleep returned with the interpreter lock in hand) and the
work's median. `--corun-us W` adds, from the loop's first period, a SCHED_FIFO loop at the loop's
priority on the loop's CPU with W µs of busy work each 1 ms: another real-time run on the same
machine, as other sessions' tests are here. `--load`: the load generator through each whole run
(its start and the rig handshake included). A run that cannot start is counted with its reason.
The machine is shared: read the ratios within a pair and the medians, not one run.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CO_RUNNER = """
import os, sys, time
os.sched_setaffinity(0, {{{cpu}}})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param({priority}))
work, t = {work_ns}, time.perf_counter_ns() + 1_000_000
while True:
    now = time.perf_counter_ns()
    if t - now > 200_000:
        time.sleep((t - now - 200_000) * 1e-9)
    while time.perf_counter_ns() < t:
        pass
    end = time.perf_counter_ns() + work
    while time.perf_counter_ns() < end:
        pass
    t += 1_000_000
    now = time.perf_counter_ns()
    if now > t:
        t = now + 1_000_000 - (now - t) % 1_000_000
"""


def worker(args) -> None:
    """One run of the tree on PYTHONPATH (both revisions share this API); its figures as one JSON line."""
    from vdlm_hil.run import loop
    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.realtime import cpu_plan
    from vdlm_hil.run.rig_command import start_rig_process
    from vdlm_hil.run.runner import execute

    from drivers.daq import DaqError

    wake_ns, co_runner = [], []
    plain_wait = loop.wait_until

    def wait_until(deadline_ns, spin_ns):  # the sleep's overshoot: wake-up and the interpreter lock taken back
        now = time.perf_counter_ns()
        if deadline_ns - now > spin_ns:
            planned = deadline_ns - spin_ns
            time.sleep((planned - now) * 1e-9)
            wake_ns.append(time.perf_counter_ns() - planned)
        return plain_wait(deadline_ns, spin_ns)

    loop.wait_until = wait_until
    plain_start = loop.ControlLoop.start

    def start(self):
        if args.corun_us:
            code = CO_RUNNER.format(cpu=cpu_plan().loop[0], priority=80, work_ns=args.corun_us * 1000)
            co_runner.append(subprocess.Popen([sys.executable, "-c", code]))
        plain_start(self)

    loop.ControlLoop.start = start
    out = Path(tempfile.mkdtemp(prefix="bench-cross-"))
    try:
        # a tree with the rig's [limits] runs the hold on bench_loop's rig, whose limits let it count
        rig = {"rig_config_path": args.rig} if "rig_config_path" in inspect.signature(execute).parameters else {}
        with start_rig_process(timeout_s=300.0) as node:
            result = execute(load_campaign(args.campaign), backend="can", out=out, bus_options=node.daq_options,
                             logs=args.logs, **rig)
    except (DaqError, RuntimeError) as exc:
        print(json.dumps({"failed": str(exc).splitlines()[0][:120]}))
        return
    finally:
        for p in co_runner:
            p.kill()
            p.wait()
        shutil.rmtree(out, ignore_errors=True)
    step = result.summary["steps"][1]
    if "timing" not in step:
        print(json.dumps({"failed": result.summary["stop_reason"]}))
        return
    t, steady = step["timing"], np.array(wake_ns[-step["timing"]["periods"]:]) / 1e3
    print(json.dumps({"overruns_per_s": t["overruns"] / args.seconds, "lateness_p99": t["lateness_us"]["p99"],
                      "wake_p99": float(np.percentile(steady, 99)), "work_p50": t["work_us"]["p50"]}))


def run_tree(tree: Path, args) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--campaign", str(args.campaign), "--rig", str(args.rig),
           "--seconds", str(args.seconds), "--corun-us", str(args.corun_us)] + (["--logs"] if args.logs else [])
    env = {**os.environ, "PYTHONPATH": str(tree), "VDLM_HIL_CATALOG": str(Path(tempfile.gettempdir()) / "bench-cross.sqlite")}
    load = None
    if args.load:
        from vdlm_hil.run.loadgen import Load

        load = Load().start()
    try:
        done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    finally:
        if load:
            load.stop()
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    return json.loads(lines[-1]) if lines else {"failed": (done.stderr.strip().splitlines() or ["no output"])[-1][:120]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", default="main", help="the revision to compare with (default: main)")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=10.0, help="steady-state seconds per run")
    parser.add_argument("--logs", action="store_true", help="with the recorder (logger process) as `vdlm-hil run` has")
    parser.add_argument("--corun-us", type=int, default=0, help="a co-running SCHED_FIFO loop's work per 1 ms on the loop's CPU")
    parser.add_argument("--load", action="store_true", help="the load generator through each run")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--campaign", help=argparse.SUPPRESS)
    parser.add_argument("--rig", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    from bench_loop import HOLD, bench_rig  # bench_loop's hold and rig, from this tree: the worker gets the files

    args.campaign = Path(tempfile.mkdtemp(prefix="bench-cross-")) / "hold.toml"
    args.campaign.write_text(HOLD.format(seconds=args.seconds).replace("bench-hold", "bench-cross"))
    args.rig = bench_rig(args.campaign.parent)

    here = Path(__file__).resolve().parents[1]
    before = Path(tempfile.mkdtemp(prefix="bench-cross-before-"))
    archive = subprocess.run(["git", "-C", str(here), "archive", args.before], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(before)], input=archive, check=True)
    rev = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", args.before], capture_output=True, text=True).stdout.strip()
    print(f"before: {args.before} ({rev}) exported to {before}; after: {here} (this tree); {args.seconds:g} s steady per run, "
          f"logs {'on' if args.logs else 'off'}, co-runner {args.corun_us} µs, load generator {'on' if args.load else 'off'}; "
          f"load average {os.getloadavg()[0]:.1f}")
    try:
        pairs(args, before, here)
    finally:
        shutil.rmtree(before, ignore_errors=True)
        shutil.rmtree(args.campaign.parent, ignore_errors=True)


def pairs(args, before: Path, here: Path) -> None:
    """`args.reps` pairs of runs, each beside a fresh measurement of the machine, then the medians."""
    from vdlm_hil.run.realtime import measure_machine

    keys = ("overruns_per_s", "lateness_p99", "wake_p99", "work_p50")
    rows = {"machine": [], "before": [], "after": []}
    for rep in range(args.reps):
        m = measure_machine(3.0)
        rows["machine"].append(m)
        print(f"pair {rep}: machine: {m.describe()}", flush=True)
        for name in (("before", "after") if rep % 2 == 0 else ("after", "before")):
            r = run_tree(before if name == "before" else here, args)
            rows[name].append(r)
            text = r.get("failed") and f"did not run: {r['failed']}" or \
                "overruns {overruns_per_s:6.1f}/s, lateness p99 {lateness_p99:7.1f} µs, wake p99 {wake_p99:7.1f} µs, " \
                "work p50 {work_p50:5.0f} µs".format(**r)
            print(f"pair {rep}: {name:<6} {text}", flush=True)
    print(f"medians over {args.reps} pairs (load average now {os.getloadavg()[0]:.1f}):")
    print(f"  machine: bare loop {np.median([m.overruns_per_s for m in rows['machine']]):.1f} overruns/s, "
          f"job p50 {np.median([m.job_p50_us for m in rows['machine']]):.0f} µs")
    for name in ("before", "after"):
        ok = [r for r in rows[name] if "failed" not in r]
        figures = ", ".join(f"{k} {np.median([r[k] for r in ok]):.1f}" for k in keys) if ok else "no run"
        print(f"  {name:<6} {figures}; {len(rows[name]) - len(ok)} of {len(rows[name])} did not run")


if __name__ == "__main__":
    main()
