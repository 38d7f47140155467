"""summary.json, summary.md and report.html of a run: the verdict, who ran what on which rig with
which software, each step's criteria and timing; the catalog of runs learns of it.

The header fields (operator, rig, local start time, software version and commit, calibration
certificates) come from the run's start document in run.mcap where there is one (a run with logs,
or a recovered one), else from the campaign and this installation. The commit is that of the
source tree the software runs from (`git rev-parse HEAD`, dirty when `git status` lists changes
to tracked files), or null where it is not a git checkout (an installed wheel).
"""

from __future__ import annotations

import math
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from vdlm_hil import build_info
from vdlm_hil.text import printable

EXIT_PASSED, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 3
"""Exit codes of `vdlm-hil run`: every step passed, a step failed, bad input (nothing run), aborted."""


def write_summary(run_dir: Path, summary: dict, records: np.ndarray | None = None) -> Path | None:
    """summary.json, summary.md and report.html (plots from `records`, the run's samples) in the run
    folder, else in a fallback folder the console names (`vdlm_hil.run.summary_files`: disk full);
    then the run's row in the catalog of runs from the folder that holds them (a catalog that cannot
    be written is a warning: the folder is the record). That folder, None if none could take them."""
    import sqlite3
    import sys

    from vdlm_hil.run.summary_files import save_summary

    folder = save_summary(run_dir, summary, records)
    if folder is None:
        return None
    try:
        from vdlm_hil.catalog.store import Catalog

        with Catalog.open() as catalog:
            catalog.add_run(folder)
    except (OSError, ValueError, sqlite3.Error) as exc:  # CatalogError is a ValueError; a locked database
        print(f"vdlm-hil: warning: the catalog of runs was not updated: {exc}", file=sys.stderr)
    return folder


def run_info(start: dict | None, campaign=None, run_id: str = "", at_run_end: bool = True) -> dict:
    """The summary's header fields from the run's start document (see the module docstring); the
    commit of this source tree stands in for one the metadata lacks only at the run's end (not
    when a run is recovered later: the tree may have changed since)."""
    start = start or {}
    camp = start.get("campaign") or {}
    when = start.get("start_time")
    if when is None and run_id[:16].endswith("Z"):  # logs/<UTC time>-<campaign>: the folder's name
        try:
            when = datetime.strptime(run_id[:16], "%Y%m%dT%H%M%SZ").replace(tzinfo=timezone.utc).isoformat()
        except ValueError:
            when = None
    local = datetime.fromisoformat(when).astimezone() if when else None
    recorded = "software_commit" in start
    mine = build_info() if at_run_end and not recorded else {"version": None, "commit": None, "dirty": None}
    cal = start.get("calibration")
    return {
        "operator": start.get("operator") or camp.get("operator", getattr(campaign, "operator", None)),
        "operator_from": start.get("operator_from"), "tags": start.get("tags") or [],  # as the run recorded them
        "rig": camp.get("rig", getattr(campaign, "rig", None)),
        "description": camp.get("description", getattr(campaign, "description", None)),
        "start_time_utc": when,
        "start_time_local": local.strftime("%Y-%m-%d %H:%M:%S %Z (UTC%z)") if local else None,
        "host": start.get("host"),
        "software": {"version": start.get("software_version", mine["version"]),
                     "commit": start["software_commit"] if recorded else mine["commit"],
                     "dirty": start.get("software_dirty") if recorded else mine["dirty"],
                     "commit_from": ("run metadata" if recorded and start["software_commit"] else
                                     "not a git checkout" if recorded else
                                     "not in the run's metadata" if not at_run_end else
                                     "source tree at the run's end" if mine["commit"] else "not a git checkout")},
        "parameters": start.get("parameters"), "parameters_sha256": start.get("parameters_sha256"),
        "rig_config": (start.get("rig_config") or {}).get("path"),
        "calibration": ({channel: entry.get("certificate") for channel, entry in cal.items()} if cal else None),
    }


def start_document(run_dir: Path) -> dict | None:
    """The run_start metadata of the run folder's run.mcap, or None without a readable one."""
    from vdlm_hil.recording.mcap_log import RunLogError, read_start

    try:
        return read_start(run_dir / "run.mcap") if (run_dir / "run.mcap").is_file() else None
    except RunLogError:
        return None


def _stats_us(values: np.ndarray) -> dict:
    if len(values) == 0:
        return {"p50": None, "p99": None, "p99.9": None, "max": None}
    q = np.percentile(values, [50, 99, 99.9]) * 1e6
    return {"p50": float(q[0]), "p99": float(q[1]), "p99.9": float(q[2]), "max": float(np.max(values) * 1e6)}


def timing(records: np.ndarray, overruns: int) -> dict:
    """Lateness and work time statistics [µs] of a set of periods, and their overrun count."""
    return {"periods": int(len(records)), "lateness_us": _stats_us(records["lateness_s"]),
            "work_us": _stats_us(records["work_s"]), "overruns": overruns}


SUMMARY_EVENTS = 200
"""Events the summary lists per kind at most: overruns on a loaded machine must not push the
operator's actions, recoveries and the stop out of the list (run.mcap holds every event)."""


def summary_events(events: list) -> list[dict]:
    """The events summary.json lists, in time order, at most `SUMMARY_EVENTS` of each kind."""
    kinds = ("alarm", "alarm_cleared", "overrun", "fault", "recovery", "operator", "stop")
    count = dict.fromkeys(kinds, 0)
    out = []
    for e in events:
        if e.kind in count and count[e.kind] < SUMMARY_EVENTS:
            count[e.kind] += 1
            out.append(e.to_dict())
    return out


def build_summary(campaign, run_dir, backend, bus, pacing, results, ring, loop, events, wall_s, stop_reason,
                  recorder_report) -> dict:
    """The run's summary document: verdict, exit code, steps, timing, events, recorder report."""
    records = ring.buffer[:ring.count]
    aborted = stop_reason != "completed"  # an abort alarm, a signal, or the rig's data lost
    failed = any(r["status"] != "pass" for r in results)
    status = "aborted" if aborted else "failed" if failed else "passed"
    ran = {r["index"] for r in results}
    not_run = [{"index": s.index + 1, "name": s.name, "status": "not run"} for s in campaign.steps
               if s.index + 1 not in ran]
    loop_s = loop.k * campaign.period_s
    return {
        "run_id": run_dir.name, "campaign": campaign.name, "campaign_file": str(campaign.path),
        **run_info(start_document(run_dir), campaign, run_dir.name),
        "status": status, "stop_reason": stop_reason,
        "exit_code": EXIT_ABORTED if aborted else EXIT_FAILED if failed else EXIT_PASSED,
        "backend": backend, "bus": bus, "pacing": pacing, "period_s": campaign.period_s,
        "loop_time_s": loop_s, "wall_time_s": wall_s, "realtime_factor": loop_s / wall_s if wall_s > 0 else None,
        "timing": timing(records, loop.overruns) | {"skipped_periods": loop.skipped},
        "steps": sorted(results + not_run, key=lambda r: r["index"]),
        "events": summary_events(events.all()),
        "recorder": asdict(recorder_report) if recorder_report else None,
    }


def fmt(value, unit: str = "") -> str:
    """A measured value for people: ms for s, % for fractions, kN for N, "—" for none."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if unit == "s":
        return f"{1e3 * value:.1f} ms"
    if unit == "fraction":
        return f"{100 * value:.3f} %"
    if unit == "fraction of model":  # the mean force criterion of runs before it had an absolute part
        return f"{100 * value:.1f} %"
    if unit == "N":
        return f"{1e-3 * value:.4g} kN"
    return f"{value:.4g}"


def realtime_line(grant: dict | None, pacing: str | None = None) -> str:
    """What real-time scheduling the run was granted, in words (`RealtimeGrant.describe`); without
    a grant, what its pacing says (a real-time run whose grant was not recorded is not "simulated")."""
    from vdlm_hil.run.realtime import RealtimeGrant

    if grant:
        return RealtimeGrant(**grant).describe()
    return {"simulated": "real time: simulated pacing (none asked for)",
            "replay": "real time: none (replayed from a recorded trace)",
            "realtime": "real time: paced in real time; what scheduling was granted is not recorded"}.get(
        pacing, f"real time: not recorded ({pacing or 'pacing unknown'})")


def readable(text: str, summary: dict) -> str:
    """`text` (a stop reason, a recovery's words) with each of the run's alarm causes in it written
    in the operator's units (`vdlm_hil.operator.readings.alarm_text`): the same cause reads the same
    in every line of summary.md, report.html and the console."""
    from vdlm_hil.operator.readings import alarm_text

    for e in summary.get("events") or ():
        if e["kind"] == "alarm" and e["cause"] in text:
            text = text.replace(e["cause"], alarm_text(e["cause"], e.get("channel") or "", summary.get("period_s")))
    return text


def criterion_result(row: dict, step: dict) -> str:
    """A criterion's verdict: "pass", "fail" or "not judged" (its step did not run to its end, and a
    criterion holds over the whole step). Summaries written before "result" existed: from the step's
    outcome and the row's "passed"."""
    if "result" in row:
        return row["result"]
    if step.get("outcome") not in (None, "completed"):
        return "not judged"
    return "pass" if row.get("passed") else "fail"


def criterion_verdict(row: dict, step: dict) -> str:
    """A criterion's verdict for a table: "pass", "fail", "not judged (the step ended by …)"."""
    result = criterion_result(row, step)
    if result != "not judged":
        return result
    return row.get("note") or f"not judged (the step ended by {step.get('ended_by') or step.get('outcome')})"


def _step_cause(s: dict) -> str:
    """Why a step did not pass, as the end of a sentence that names it."""
    if s.get("ended_by") or s.get("outcome") not in (None, "completed"):
        return f"ended by {s.get('ended_by') or s['outcome']}"
    missed = [r["criterion"] for r in s.get("criteria", []) if criterion_result(r, s) == "fail"]
    if missed:
        return "missed " + ", ".join(missed)
    return s.get("failed_by") or s.get("note") or s["status"]


def verdict_words(summary: dict) -> str:
    """The verdict in one line with its real cause: "FAILED: step 2 (move) ended by a safe state:
    …", "FAILED: step 1 (hold) missed hold within ±", "ABORTED in step 3 (hold): SIGINT"."""
    status, steps = summary["status"], summary["steps"]
    if status == "passed":
        return "PASSED: every step ran to its end and met its criteria"
    if status == "aborted":
        ended = [s for s in steps if s.get("ended_by") or s.get("outcome") not in (None, "completed")]
        if ended and "timing" in ended[-1]:
            s = ended[-1]
            return f"ABORTED in step {s['index']} ({s['name']}): {s.get('ended_by') or s['outcome']}"
        return f"ABORTED: {readable(summary['stop_reason'], summary)}"
    failing = [s for s in steps if s["status"] not in ("pass", "not run")]
    if not failing:
        return status.upper()
    first = failing[0]
    more = f" (and {len(failing) - 1} more step{'s' if len(failing) > 2 else ''})" if len(failing) > 1 else ""
    return f"{status.upper()}: step {first['index']} ({first['name']}) {_step_cause(first)}{more}"


def explain(summary: dict) -> list[str]:
    """What happened, in sentences: how each step that did not pass ended or what it missed (its
    value and limit), the criteria not judged, the stop, the steps not run, the recorder's errors,
    a recovery."""
    lines = []
    recovered = summary.get("recovered")
    if recovered:
        lines.append(f"The run did not close (the process ended without finishing its files); "
                     f"`vdlm-hil recover` kept what the files held: {recovered.get('note', '')}".rstrip(": "))
    if summary["status"] == "passed":
        lines.append("Every step ran to its end and met each of its criteria; no alarm stopped the loop.")
    for s in summary["steps"]:
        if s["status"] in ("pass", "not run"):
            continue
        name = f"Step {s['index']} ({s['name']})"
        if "timing" not in s:
            lines.append(f"{name}: {s.get('note') or s['status']}.")
            continue
        if s.get("ended_by") or s.get("outcome") not in (None, "completed"):
            lines.append(f"{name} {_step_cause(s)}.")
        unjudged = [r for r in s.get("criteria", []) if criterion_result(r, s) == "not judged"]
        if unjudged:
            what = "; ".join(f"{r['criterion']} {fmt(r['limit'], r['unit'])}"
                             + (f" ({fmt(r['measured'], r['unit'])} over what it ran)" if r["measured"] is not None else "")
                             for r in unjudged)
            lines.append(f"{name}: not judged, as the step did not run to its end: {what}.")
        for r in s.get("criteria", []):
            if criterion_result(r, s) == "fail":
                lines.append(f"{name}: {r['criterion']} {fmt(r['limit'], r['unit'])} was missed: measured "
                             f"{fmt(r['measured'], r['unit'])}.")
        if s.get("safe_state"):
            lines.append(f"{name}: the loop held the valve at its safe value during the step (an alarm).")
        for cause in s.get("alarms", [])[:5]:
            lines.append(f"{name}: alarm — {cause}.")
    if summary["status"] == "aborted":
        lines.append(f"The run stopped early: {readable(summary['stop_reason'], summary)}.")
    not_run = [s for s in summary["steps"] if s["status"] == "not run"]
    if not_run:
        names = ", ".join(f"{s['index']} ({s['name']})" for s in not_run)
        lines.append(f"Not run: step{'s' if len(not_run) > 1 else ''} {names}.")
    rec = summary.get("recorder") or {}
    for sink, error in (rec.get("errors") or {}).items():
        lines.append(f"The {sink} log failed: {error}.")
    return lines


def _cell(text) -> str:
    """Text in a cell of summary.md's table: a `|` in a step's name or a reason must not open a column."""
    return str(text).replace("|", "\\|")


def operator_line(summary: dict) -> str:
    """Who ran the run and where the name came from (`--operator`, the campaign, CI, the login)."""
    source = summary.get("operator_from")
    return f"{summary.get('operator') or '—'}" + (f" ({source})" if source else "")


def summary_markdown(summary: dict) -> str:
    """summary.md: the run in a few lines and a table of steps."""
    t = summary["timing"]
    soft = summary.get("software") or {}
    commit = soft.get("commit")
    tags = summary.get("tags") or []
    lines = [f"# Run {summary['run_id']}: {summary['campaign']} — {summary['status'].upper()}", "",
             f"**{verdict_words(summary)}**", "",
             f"- operator: {operator_line(summary)}; rig: {summary.get('rig') or '—'}"
             + (f"; tags: {', '.join(tags)}" if tags else ""),
             f"- started: {summary.get('start_time_local') or '—'}",
             f"- software: vdlm-hil {soft.get('version', '—')}, commit "
             + (f"{commit[:12]}{' (dirty: uncommitted changes)' if soft.get('dirty') else ''}" if commit
                else f"— ({soft.get('commit_from') or 'not a git checkout'})"),
             f"- campaign file: `{summary['campaign_file']}`; backend {summary['backend']}, {summary['pacing']} pacing"
             + (f", period {1e3 * summary['period_s']:g} ms" if summary.get("period_s") else ""),
             f"- stop reason: {readable(summary['stop_reason'], summary)}; exit code {summary['exit_code']}",
             f"- recovered by `vdlm-hil recover`: {summary['recovered'].get('note', '')}" if summary.get("recovered") else "",
             f"- loop time {summary['loop_time_s']:.3f} s in {summary['wall_time_s']:.2f} s wall "
             f"(real-time factor {summary['realtime_factor']:.2f})" if summary["realtime_factor"] else "",
             "- lateness p50/p99/p99.9/max: " + " / ".join(fmt(v) for v in t["lateness_us"].values()) + " µs; "
             "work: " + " / ".join(fmt(v) for v in t["work_us"].values()) + f" µs; overruns {t['overruns']}, "
             f"skipped periods {t['skipped_periods']}",
             f"- {realtime_line(summary.get('realtime'), summary.get('pacing'))}", "",
             "| # | step | result | criterion | measured | limit | criterion result | settling measured / predicted | work p99 | overruns |",
             "|---|------|--------|-----------|----------|-------|------------------|-------------------------------|----------|----------|"]
    for s in summary["steps"]:
        if "timing" not in s:  # not run, or recovered without its records
            lines.append(f"| {s['index']} | {_cell(s['name'])} | {s['status']} | | | | | | | |")
            continue
        settle = s.get("settling")
        settle_text = f"{fmt(settle['measured_s'], 's')} / {fmt(settle['predicted_s'], 's')}" if settle else ""
        rows = s["criteria"] or [None]
        for j, r in enumerate(rows):
            head = (f"| {s['index']} | {_cell(s['name'])} | {s['status']} |" if j == 0 else "| | | |")
            verdict = criterion_verdict(r, s) if r else ""
            crit = (f" {r['criterion']} | {fmt(r['measured'], r['unit'])} | {fmt(r['limit'], r['unit'])} | "
                    f"{'**fail**' if verdict == 'fail' else _cell(verdict)} |" if r else " | | | |")
            tail = (f" {settle_text} | {fmt(s['timing']['work_us']['p99'])} µs | {s['timing']['overruns']} |"
                    if j == 0 else " | | |")
            lines.append(head + crit + tail)
        if s.get("ended_by"):
            lines.append(f"| | | | ended by: {_cell(s['ended_by'])} | | | | | | |")
        elif s.get("failed_by"):
            lines.append(f"| | | | failed by: {_cell(s['failed_by'])} | | | | | | |")
        for cause in s["alarms"][:5]:
            lines.append(f"| | | | alarm: {_cell(cause)} | | | | | | |")
    actions = [e for e in summary["events"] if e["kind"] in ("operator", "recovery")]
    if actions:
        lines += ["", "Operator actions and recoveries:", ""]
        lines += [f"- t = {e['t_s']:.3f} s: {readable(e['cause'], summary)}" + (f" (from {e['channel']})" if e["channel"] else "")
                  for e in actions]
    return "\n".join(printable(line) for line in lines) + "\n"  # text from files and operators: no raw controls
