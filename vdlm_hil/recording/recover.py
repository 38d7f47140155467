"""`vdlm-hil recover logs/<run-id>/`: finish the log files of a run that did not close (SIGKILL,
power loss), keeping what they hold.

run.mcap without its stop document: every complete chunk is read (`mcap_log.read_run`), the file is
kept as `run.partial.mcap`, and `run.mcap` is written anew with the same start document (uid,
time origin, the run's metadata), every sample and event read, a `recovered` entry saying from what,
and the stop reason "fail: the run did not close; recovered …". What the run recorded after the
last complete chunk is lost (at the default cadence at most ~0.3 s; the rest of the ring, never
drained, is gone with the process). How much: on a real-time run, the time from the last sample kept
to the run folder's last write (the newest modification time of its files, within the recorder's
50 ms drain of the process's end), said in the output and kept as `recovered.lost_s`; on a run in
simulated time loop time and wall time differ, so only the last time kept is said.
run.rrd that `rerun rrd verify` refuses (no footer): kept as `run.partial.rrd`, and rerun's own
`rrd merge --continue-on-error` writes `run.rrd` again from what it can decode.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vdlm_hil.recording.mcap_log import RESERVED_START_KEYS, McapSink, RunLogError, read_run

BATCH = 1000


@dataclass(frozen=True)
class Recovery:
    """What recover_run found and did, one line per file."""

    lines: tuple[str, ...]
    changed: bool


def rerun_cli() -> str:
    """The `rerun` executable that ships with rerun-sdk (beside this interpreter, or on PATH)."""
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.exists() else (shutil.which("rerun") or "rerun")


def recover_mcap(path: Path) -> tuple[str, bool]:
    samples, events, meta = read_run(path)
    if meta["complete"]:
        return f"{path}: complete ({len(samples)} periods, stop: {meta['stop']['reason']}); left as it is", False
    partial = path.with_name("run.partial.mcap")
    if partial.exists():
        raise RunLogError(f"{partial}: exists already; move it away to recover {path} again")
    last_t = float(samples["t_s"][-1]) if len(samples) else 0.0
    last_write_s = max(p.stat().st_mtime for p in path.parent.iterdir() if p.is_file())
    lost_s = None
    if meta.get("pacing") == "realtime":
        lost_s = max(0.0, last_write_s - (int(meta["time_origin_ns"]) / 1e9 + last_t))
    path.rename(partial)
    gaps = int(np.sum(np.diff(samples["period"]) != 1)) if len(samples) > 1 else 0
    run_meta = {k: v for k, v in meta.items() if k not in RESERVED_START_KEYS and k not in ("stop", "complete")}
    run_meta["recovered"] = {"from": partial.name, "periods": len(samples), "last_t_s": last_t, "events": len(events),
                             "lost_s": lost_s}
    sink = McapSink(path, time_origin_ns=int(meta["time_origin_ns"]))
    sink.open(run_meta)
    e = 0
    for start in range(0, len(samples), BATCH):
        part = samples[start:start + BATCH]
        end_t = float(part["t_s"][-1])
        mine = []
        while e < len(events) and (events[e].t_s <= end_t or start + BATCH >= len(samples)):
            mine.append(events[e])
            e += 1
        sink.write(part, mine)
    if e < len(events):
        sink.write(samples[:0], events[e:])
    sink.close(f"fail: the run did not close; recovered by vdlm-hil recover from {partial.name}: "
               f"{len(samples)} periods up to t = {last_t:.3f} s, what followed is lost")
    lost = (f"lost: the last {lost_s:.2f} s of the run (after t = {last_t:.3f} s, to the folder's last write)"
            if lost_s is not None else f"lost: what the run did after t = {last_t:.3f} s (simulated time: not measurable)")
    return (f"{path}: recovered {len(samples)} periods up to t = {last_t:.3f} s and {len(events)} events"
            f"{f' ({gaps} gaps in the periods)' if gaps else ''}; {lost}; the cut file is {partial.name}"), True


def recover_rrd(path: Path) -> tuple[str, bool]:
    rerun = rerun_cli()
    check = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True)
    if check.returncode == 0:
        return f"{path}: verifies; left as it is", False
    partial = path.with_name("run.partial.rrd")
    if partial.exists():
        raise RunLogError(f"{partial}: exists already; move it away to recover {path} again")
    path.rename(partial)
    merged = subprocess.run([rerun, "rrd", "merge", "--continue-on-error", "-o", str(path), str(partial)],
                            capture_output=True, text=True)
    verify = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True)
    if merged.returncode != 0 or verify.returncode != 0:
        raise RunLogError(f"{partial}: rerun could not rewrite it: {(merged.stderr or verify.stderr).strip().splitlines()[-1:]}")
    return f"{path}: rewritten by rerun from {partial.name}; verifies", True


def recover_run(run_dir: str | Path) -> Recovery:
    """Finish run.mcap and run.rrd of a run folder where they did not close; see the module docstring."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunLogError(f"{run_dir}: not a run folder")
    lines, changed = [], False
    for name, recover in (("run.mcap", recover_mcap), ("run.rrd", recover_rrd)):
        if (run_dir / name).exists():
            line, did = recover(run_dir / name)
            lines.append(line)
            changed |= did
    if not lines:
        raise RunLogError(f"{run_dir}: no run.mcap or run.rrd")
    return Recovery(tuple(lines), changed)


def add_parser(sub) -> None:
    """Register `vdlm-hil recover`."""
    p = sub.add_parser("recover", help="finish the log files of a run that did not close (killed, power lost)")
    p.add_argument("run_dir", help="the run's folder, logs/<run-id>/")
    p.set_defaults(func=_command)


def _command(args) -> int:
    try:
        result = recover_run(args.run_dir)
    except RunLogError as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return 2
    for line in result.lines:
        print(line)
    return 0
