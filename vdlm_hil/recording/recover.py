"""`vdlm-hil recover logs/<run-id>/`: finish the log files of a run that did not close (SIGKILL,
power loss), keeping what they hold, and write the summary and report of what was completed.

run.mcap cut short (no footer, no stop document): every complete chunk is read
(`mcap_log.read_run`), the file is kept as `run.partial.mcap`, and `run.mcap` is written anew
with the same start document (uid, time origin, the run's metadata), every sample and event
read, a `recovered` entry saying from what, and the stop reason "fail: the run did not close;
recovered …". What the run recorded after the last complete chunk is lost (at the default
cadence at most ~0.3 s; the rest of the ring, never drained, is gone with the process).

How much each file holds is counted against the campaign's planned length (the steps' durations
in the start document, in periods), never against file times (a copied folder has new ones):
"holds 2721 of 6000 planned periods (45.4 %)". A file is said to be complete, or to verify, only
when it holds every planned period; an rrd that rerun verifies but that holds fewer is "readable,
incomplete". A file that cannot be read is one line: an MCAP whose start cannot be read, or one
damaged in the middle (its end is there, so it was not cut: rewriting it would drop what follows
the damage), is left as it is.

A control socket the run left (`<run-id>.sock`, nobody answering on it) is removed, so that the
unnamed `vdlm-hil ctl` finds the run that is live.

The summary (summary.json, summary.md, report.html, the catalog's row) is written when run.mcap
was recovered, or when the folder has none: the steps the file holds whole are judged by their
criteria as the run would have (the campaign re-planned from the start document's campaign text
and parameter file); the step the cut fell in is judged as stopped; the rest are "not run". Where
the campaign cannot be re-planned (no campaign in the metadata, the parameter file gone), each
step says how much of it the file holds, not judged.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vdlm_hil.recording.channels import GROUPS
from vdlm_hil.recording.mcap_log import RESERVED_START_KEYS, McapSink, RunLogError, read_run

BATCH = 1000
MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The bytes an MCAP file starts and, when it was closed, ends with."""


@dataclass(frozen=True)
class Recovery:
    """What recover_run found and did, one line per file."""

    lines: tuple[str, ...]
    changed: bool


def rerun_cli() -> str:
    """The `rerun` executable that ships with rerun-sdk (beside this interpreter, or on PATH)."""
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.exists() else (shutil.which("rerun") or "rerun")


def planned_periods(meta: dict) -> int | None:
    """Periods the campaign planned (its steps' durations over the period), None if unknown."""
    steps = (meta.get("campaign") or {}).get("steps") or []
    period = meta.get("period_s")
    if not steps or not period:
        return None
    return int(sum(round(float(s["duration_s"]) / float(period)) for s in steps))


def holds(count: int, planned: int | None) -> str:
    if planned is None:
        return f"holds {count} periods (the planned length is not in the metadata)"
    return f"holds {count} of {planned} planned periods ({100 * count / planned:.1f} %)" if planned else f"holds {count} periods"


def _closed(path: Path) -> bool:
    """The file ends with the MCAP magic: it was closed, so an unread tail is damage, not a cut."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        if f.tell() < 2 * len(MCAP_MAGIC):
            return False
        f.seek(-len(MCAP_MAGIC), 2)
        return f.read() == MCAP_MAGIC


def recover_mcap(path: Path):
    """(line, changed, (samples, events, metadata) or None when the file cannot be read)."""
    try:
        samples, events, meta = read_run(path)
    except RunLogError as exc:
        return f"{path}: cannot read: {str(exc).removeprefix(f'{path}: ')}; left as it is", False, None
    planned = planned_periods(meta)
    if meta["complete"]:
        if meta.get("recovered"):  # written by an earlier recover: what the cut file held
            state = "recovered earlier, closed but incomplete"
        elif planned is None or len(samples) >= planned or meta["stop"]["reason"] != "completed":
            state = "complete"  # every planned period, or all the run did before it stopped
        else:
            state = "closed but incomplete"
        return (f"{path}: {state}: {holds(len(samples), planned)}, stop: {meta['stop']['reason']}; left as it is",
                False, (samples, events, meta))
    if _closed(path):
        return (f"{path}: damaged, not cut (its end is there): readable up to period {len(samples)}, "
                f"{holds(len(samples), planned)}; left as it is", False, None)
    partial = path.with_name("run.partial.mcap")
    if partial.exists():
        raise RunLogError(f"{partial}: exists already; move it away to recover {path} again")
    last_t = float(samples["t_s"][-1]) if len(samples) else 0.0
    path.rename(partial)
    gaps = int(np.sum(np.diff(samples["period"]) != 1)) if len(samples) > 1 else 0
    run_meta = {k: v for k, v in meta.items() if k not in RESERVED_START_KEYS and k not in ("stop", "complete")}
    missing = None if planned is None else max(0, planned - len(samples))  # not run, or lost: the file cannot tell
    run_meta["recovered"] = {"from": partial.name, "periods": len(samples), "planned_periods": planned,
                             "missing_periods": missing, "last_t_s": last_t, "events": len(events)}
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
    reason = (f"fail: the run did not close; recovered by vdlm-hil recover from {partial.name}: "
              f"{len(samples)} periods up to t = {last_t:.3f} s, what followed is lost")
    sink.close(reason)
    meta = dict(meta, recovered=run_meta["recovered"], stop={"reason": reason}, complete=True)
    line = (f"{path}: recovered: {holds(len(samples), planned)}, up to t = {last_t:.3f} s, and {len(events)} events"
            f"{f' ({gaps} gaps in the periods)' if gaps else ''}; lost: what the run recorded after t = {last_t:.3f} s "
            f"(at most the last open chunk, ~0.3 s, if it was killed while running); the cut file is {partial.name}")
    return line, True, (samples, events, meta)


def rrd_periods(path: Path) -> int | None:
    """Periods an .rrd holds: the rows of its first measured series (`rerun rrd print`), None if unreadable."""
    group = GROUPS[0]
    entity = f"/measured{group.topic}/{group.names[0]}"
    done = subprocess.run([rerun_cli(), "rrd", "print", "--continue-on-error", "true", str(path)],
                          capture_output=True, text=True)
    rows = re.findall(rf"with (\d+) rows .* - {re.escape(entity)} - data columns: \[Scalars:scalars\]", done.stdout)
    return sum(int(n) for n in rows) if rows or done.returncode == 0 else None


def recover_rrd(path: Path, planned: int | None = None) -> tuple[str, bool]:
    rerun = rerun_cli()
    check = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True)
    changed = False
    if check.returncode != 0:
        partial = path.with_name("run.partial.rrd")
        if partial.exists():
            raise RunLogError(f"{partial}: exists already; move it away to recover {path} again")
        path.rename(partial)
        merged = subprocess.run([rerun, "rrd", "merge", "--continue-on-error", "-o", str(path), str(partial)],
                                capture_output=True, text=True)
        verify = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True)
        if merged.returncode != 0 or verify.returncode != 0:
            path.unlink(missing_ok=True)
            partial.rename(path)
            why = ((merged.stderr or verify.stderr).strip().splitlines() or ["no reason given"])[-1]
            return f"{path}: cannot read, and rerun could not rewrite it ({why}); left as it is", False
        changed = True
    count = rrd_periods(path)
    if count is None:
        return f"{path}: rerun verifies it but cannot list its contents; left as it is", changed
    whole = planned is not None and count >= planned
    state = ("verifies, complete" if whole else "verifies as a file, but incomplete" if planned is not None
             else "verifies as a file")
    if changed:
        return f"{path}: rewritten by rerun from run.partial.rrd; {state}: {holds(count, planned)}", changed
    return f"{path}: {state}: {holds(count, planned)}; left as it is", changed


def recovered_summary(run_dir: Path, samples: np.ndarray, events: list, meta: dict) -> dict:
    """The summary of what a recovered run completed (see the module docstring)."""
    from vdlm_hil.run.summary import EXIT_ABORTED, EXIT_FAILED, EXIT_PASSED, run_info, timing

    camp = meta.get("campaign") or {}
    steps = camp.get("steps") or []
    planned = planned_periods(meta)
    period = float(meta.get("period_s") or 0.0)
    rec = meta.get("recovered") or {}
    last_t = float(samples["t_s"][-1]) if len(samples) else 0.0
    note = (f"{holds(len(samples), planned)}; the run ended at t = {last_t:.3f} s without closing its files" if rec else
            f"{holds(len(samples), planned)}; run.mcap was closed, the summary was not written")
    judged = _judge_steps(meta, samples, events)
    rows = judged if judged is not None else _count_steps(steps, samples, period)
    stop = (meta.get("stop") or {}).get("reason") or "fail: the run did not close"
    overruns = sum(1 for e in events if e.kind == "overrun")
    if rec or stop != "completed":  # a run cut short, or stopped by an alarm or a signal
        status, code = "aborted", EXIT_ABORTED
    else:
        passed = judged is not None and all(r["status"] == "pass" for r in rows)
        status, code = ("passed", EXIT_PASSED) if passed else ("failed", EXIT_FAILED)
    return {
        "run_id": meta.get("run_id") or run_dir.name, "campaign": camp.get("name") or "unknown",
        "campaign_file": camp.get("path"), **run_info(meta, None, run_dir.name, at_run_end=False),
        "status": status, "stop_reason": stop, "exit_code": code,
        "backend": meta.get("backend"), "bus": meta.get("bus"), "pacing": meta.get("pacing"), "period_s": period or None,
        "realtime": meta.get("realtime"),  # the grant the run recorded at its start: its pacing in words
        "loop_time_s": float(samples["t_s"][-1] + period) if len(samples) else 0.0, "wall_time_s": None,
        "realtime_factor": None, "timing": timing(samples, overruns) | {"skipped_periods": None},
        "steps": rows,
        "events": [e.to_dict() for e in events if e.kind in ("alarm", "alarm_cleared", "overrun", "fault", "stop")][:200],
        "recorder": None,
        "recovered": {**rec, "note": note, "judged": judged is not None},
    }


def _count_steps(steps: list[dict], samples: np.ndarray, period: float) -> list[dict]:
    out = []
    for k, s in enumerate(steps):
        n = int(np.count_nonzero(samples["step"] == k))
        want = round(float(s["duration_s"]) / period) if period else None
        status = "not run" if n == 0 else "incomplete" if want and n < want else "not judged"
        out.append({"index": k + 1, "name": s.get("name", f"step {k + 1}"), "status": status,
                    "note": f"the file holds {n}{f' of {want}' if want else ''} periods of it; not judged "
                            f"(the campaign could not be re-planned)"})
    return out


class _Events:
    """The recovered events where the judging expects the run's event log."""

    def __init__(self, events: list):
        self._events = events

    def all(self) -> list:
        return list(self._events)


def _judge_steps(meta: dict, samples: np.ndarray, events: list) -> list[dict] | None:
    """Each step judged as the run would have (None where the campaign cannot be re-planned)."""
    from plant.kinematics import MotorKinematics
    from plant.parameters import ParameterError, load_prototype
    from vdlm_hil.run.campaign import CampaignError, load_campaign
    from vdlm_hil.run.estimator import DisplacementMap
    from vdlm_hil.run.plan import plan_campaign
    from vdlm_hil.run.loop import Outcome, StepResult
    from vdlm_hil.run.runner import _judge

    camp = meta.get("campaign") or {}
    if not camp.get("text") or not meta.get("parameters"):
        return None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / Path(camp.get("path") or "campaign.toml").name
            path.write_text(camp["text"], encoding="utf-8")
            campaign = load_campaign(path)
        proto = load_prototype(meta["parameters"])
    except (CampaignError, ParameterError, OSError, ValueError):
        return None
    kin = MotorKinematics(proto)
    plan = plan_campaign(campaign, proto, kin, DisplacementMap(kin))
    log = _Events(events)
    rows = []
    for step, ref in zip(campaign.steps, plan.references_m):
        mine = samples[samples["step"] == step.index]
        if not len(mine):
            rows.append({"index": step.index + 1, "name": step.name, "status": "not run"})
            continue
        outcome = (StepResult(Outcome.COMPLETED) if len(mine) >= len(ref)
                   else recorded_end(step.index, events, float(mine["t_s"][0]), float(mine["t_s"][-1])))
        rows.append(_judge(campaign, step, mine, log, plan, proto, outcome))
    return rows


def recorded_end(index: int, events: list, first_t_s: float, last_t_s: float):
    """How a step the file holds only part of ended, by the events of that step it holds between
    its first and its last record (not those of the recovery before it, which carry its index): a
    safe state or an abort alarm, the operator's skip or abort (the run's own outcome, in its words);
    with none of them, the cut: "stopped: the run did not close (recovered)"."""
    from vdlm_hil.run.loop import Outcome, StepResult

    for e in events:
        if e.step != index or not first_t_s <= e.t_s <= last_t_s:
            continue
        if e.kind == "alarm" and e.action in ("safe_state", "abort"):
            return StepResult(Outcome.SAFE_STATE if e.action == "safe_state" else Outcome.ABORTED, e.cause)
        if e.kind == "operator" and e.action == "skip":
            return StepResult(Outcome.SKIPPED, e.cause.removeprefix("skip: ") if e.cause != "skip"
                              else f"skipped by {e.channel or 'the operator'}")
        if e.kind == "operator" and e.action == "abort":
            return StepResult(Outcome.STOPPED, f"operator abort: {e.cause.removeprefix('abort: ')}")
    return StepResult(Outcome.STOPPED, "the run did not close (recovered)")


def stale_socket_lines(run_id: str) -> list[str]:
    """Remove the run's control sockets that nobody answers on (a killed run leaves `<run-id>.sock`,
    which would keep the unnamed `vdlm-hil ctl` from finding the run that is live); a line each."""
    from vdlm_hil.operator.channel import remove_stale

    return [f"{path}: control socket of a run that is not running (nobody answers): removed"
            for path in remove_stale(run_id=run_id, prune=True)]


def recover_run(run_dir: str | Path) -> Recovery:
    """Finish run.mcap and run.rrd of a run folder where they did not close, and write the summary
    of what was completed; see the module docstring."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunLogError(f"{run_dir}: not a run folder")
    lines, changed, read = [], False, None
    if (run_dir / "run.mcap").exists():
        line, changed, read = recover_mcap(run_dir / "run.mcap")
        lines.append(line)
    planned = planned_periods(read[2]) if read else None
    if (run_dir / "run.rrd").exists():
        line, did = recover_rrd(run_dir / "run.rrd", planned)
        lines.append(line)
        changed |= did
    if not lines:
        raise RunLogError(f"{run_dir}: no run.mcap or run.rrd")
    lines += stale_socket_lines(run_dir.name)
    if read is not None and (read[2].get("recovered") or not (run_dir / "summary.json").exists()):
        from vdlm_hil.run.summary import write_summary

        summary = recovered_summary(run_dir, *read)
        write_summary(run_dir, summary, read[0])
        lines.append(f"{run_dir / 'summary.json'}: written ({', '.join(s['status'] for s in summary['steps']) or 'no steps'}); "
                     f"report: {run_dir / 'report.html'}")
        changed = True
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
    from vdlm_hil.text import printable

    for line in result.lines:
        print(printable(line))
    return 0
