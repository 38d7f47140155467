"""summary.json and summary.md of a run: the run's verdict, its steps' criteria and timing."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from vdlm_hil import strict_json

EXIT_PASSED, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 3
"""Exit codes of `vdlm-hil run`: every step passed, a step failed, bad input (nothing run), aborted."""


def write_summary(run_dir: Path, summary: dict) -> None:
    """summary.json and summary.md in the run folder."""
    (run_dir / "summary.json").write_text(strict_json.dumps(summary) + "\n", encoding="utf-8")
    (run_dir / "summary.md").write_text(summary_markdown(summary), encoding="utf-8")


def _stats_us(values: np.ndarray) -> dict:
    if len(values) == 0:
        return {"p50": None, "p99": None, "p99.9": None, "max": None}
    q = np.percentile(values, [50, 99, 99.9]) * 1e6
    return {"p50": float(q[0]), "p99": float(q[1]), "p99.9": float(q[2]), "max": float(np.max(values) * 1e6)}


def timing(records: np.ndarray, overruns: int) -> dict:
    """Lateness and work time statistics [µs] of a set of periods, and their overrun count."""
    return {"periods": int(len(records)), "lateness_us": _stats_us(records["lateness_s"]),
            "work_us": _stats_us(records["work_s"]), "overruns": overruns}


def build_summary(campaign, run_dir, backend, bus, pacing, results, ring, loop, events, wall_s, stop_reason,
                  recorder_report) -> dict:
    """The run's summary document: verdict, exit code, steps, timing, events, recorder report."""
    records = ring.buffer[:ring.count]
    aborted = stop_reason != "completed"  # an abort alarm, a signal, or the rig's data lost
    failed = any(r["status"] != "pass" for r in results)
    status = "aborted" if aborted else "failed" if failed else "passed"
    not_run = [{"index": s.index + 1, "name": s.name, "status": "not run"} for s in campaign.steps[len(results):]]
    loop_s = loop.k * campaign.period_s
    return {
        "run_id": run_dir.name, "campaign": campaign.name, "campaign_file": str(campaign.path),
        "status": status, "stop_reason": stop_reason,
        "exit_code": EXIT_ABORTED if aborted else EXIT_FAILED if failed else EXIT_PASSED,
        "backend": backend, "bus": bus, "pacing": pacing, "period_s": campaign.period_s,
        "loop_time_s": loop_s, "wall_time_s": wall_s, "realtime_factor": loop_s / wall_s if wall_s > 0 else None,
        "timing": timing(records, loop.overruns) | {"skipped_periods": loop.skipped},
        "steps": results + not_run,
        "events": [e.to_dict() for e in events.all() if e.kind in ("alarm", "alarm_cleared", "overrun", "fault", "stop")][:200],
        "recorder": asdict(recorder_report) if recorder_report else None,
    }


def fmt(value, unit: str = "") -> str:
    """A measured value for people: ms for s, % for fractions, "—" for none."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if unit == "s":
        return f"{1e3 * value:.1f} ms"
    if unit == "fraction":
        return f"{100 * value:.3f} %"
    if unit == "fraction of model":
        return f"{100 * value:.1f} %"
    return f"{value:.4g}"


def summary_markdown(summary: dict) -> str:
    """summary.md: the run in a few lines and a table of steps."""
    t = summary["timing"]
    lines = [f"# Run {summary['run_id']}: {summary['campaign']} — {summary['status'].upper()}", "",
             f"- campaign file: `{summary['campaign_file']}`; backend {summary['backend']}, {summary['pacing']} pacing, "
             f"period {1e3 * summary['period_s']:g} ms",
             f"- stop reason: {summary['stop_reason']}; exit code {summary['exit_code']}",
             f"- loop time {summary['loop_time_s']:.3f} s in {summary['wall_time_s']:.2f} s wall "
             f"(real-time factor {summary['realtime_factor']:.2f})" if summary["realtime_factor"] else "",
             "- lateness p50/p99/p99.9/max: " + " / ".join(fmt(v) for v in t["lateness_us"].values()) + " µs; "
             "work: " + " / ".join(fmt(v) for v in t["work_us"].values()) + f" µs; overruns {t['overruns']}, "
             f"skipped periods {t['skipped_periods']}", "",
             "| # | step | result | criterion | measured | limit | settling measured / predicted | work p99 | overruns |",
             "|---|------|--------|-----------|----------|-------|-------------------------------|----------|----------|"]
    for s in summary["steps"]:
        if s["status"] == "not run":
            lines.append(f"| {s['index']} | {s['name']} | not run | | | | | | |")
            continue
        settle = s.get("settling")
        settle_text = f"{fmt(settle['measured_s'], 's')} / {fmt(settle['predicted_s'], 's')}" if settle else ""
        rows = s["criteria"] or [None]
        for j, r in enumerate(rows):
            head = (f"| {s['index']} | {s['name']} | {s['status']} |" if j == 0 else "| | | |")
            crit = (f" {r['criterion']} | {fmt(r['measured'], r['unit'])} | {fmt(r['limit'], r['unit'])} |"
                    if r else " | | |")
            tail = (f" {settle_text} | {fmt(s['timing']['work_us']['p99'])} µs | {s['timing']['overruns']} |"
                    if j == 0 else " | | |")
            lines.append(head + crit + tail)
        for cause in s["alarms"][:5]:
            lines.append(f"| | | | alarm: {cause} | | | | | |")
    return "\n".join(line for line in lines) + "\n"
