"""report.html: one self-contained page per run that a manager can read (plots inline as SVG, the
styles inline, no script or resource from elsewhere), written beside summary.json by
`vdlm_hil.run.summary.write_summary` for every run: passed, failed, aborted, and recovered.

What it shows: the verdict and, in words, what went wrong; who ran which campaign on which rig,
when (local time), with which software (version, commit, dirty flag) and calibration; per step
each criterion with its measured value, limit and pass/fail, and plots of the step (displacement
against setpoint, the pressures, the force against the model's band: the model's mean force ±
the criterion's limit where the step is judged on it); the alarms and events on a timeline.

Every number comes from the summary (the same document as summary.json, embedded at the end as
`<script type="application/json" id="summary-json">`, data, not code); the criteria's cells carry
their value in `data-value` so that a reader can check them against summary.json.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vdlm_hil import strict_json
from vdlm_hil.report.svg import COLORS, Band, Marker, Trace, line_plot
from vdlm_hil.operator.readings import alarm_text
from vdlm_hil.run.summary import (criterion_result, criterion_verdict, explain, fmt, operator_line, readable,
                                  verdict_words)
from vdlm_hil.text import html_text as escape

STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1000px;
color:#222;line-height:1.4}
h1{font-size:1.5em;margin-bottom:4px}h2{border-bottom:1px solid #ccc;padding-bottom:2px;margin-top:28px}
table{border-collapse:collapse;margin:6px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f3f3f3}table.kv th{width:190px}
.verdict{font-size:1.3em;font-weight:bold;padding:10px 14px;border-radius:6px;margin:10px 0}
.passed,.pass{color:#155724}.unjudged{color:#555}.verdict.passed{background:#d4edda}
.failed,.fail{color:#721c24}.verdict.failed{background:#f8d7da}
.aborted{color:#7a4b00}.verdict.aborted{background:#fff0c2}
.verdict.recovered,.recovered{background:#e2e3f3;color:#23265a}
td.pass{background:#eef8f0}td.fail{background:#fbeaea}td.unjudged{background:#f1f1f1;color:#555}
svg.plot{display:block;margin:4px 0}svg text{font-size:10px;fill:#333}
svg .t{font-size:11px;font-weight:bold}svg .g{stroke:#e5e5e5}svg .yt{text-anchor:end}svg .xt,svg .xl{text-anchor:middle}
svg .yl{text-anchor:middle}
.small{color:#666;font-size:.9em}
"""

EVENT_COLORS = {"alarm": "#d62728", "alarm_cleared": "#2ca02c", "fault": "#ff7f0e", "overrun": "#9467bd",
                "stop": "#000000"}


def _kv(rows: list[tuple[str, str]]) -> str:
    return '<table class="kv">' + "".join(f"<tr><th>{escape(k)}</th><td>{v}</td></tr>" for k, v in rows) + "</table>"


def _text(value) -> str:
    return "—" if value in (None, "") else escape(str(value))


def _software(summary: dict) -> str:
    soft = summary.get("software") or {}
    commit = soft.get("commit")
    if not commit:
        return f"vdlm-hil {_text(soft.get('version'))}; commit — ({_text(soft.get('commit_from'))})"
    dirty = ' <b class="fail">dirty: uncommitted changes</b>' if soft.get("dirty") else " (clean)"
    return (f"vdlm-hil {_text(soft.get('version'))}; commit <code>{escape(commit)}</code>{dirty} "
            f'<span class="small">({_text(soft.get("commit_from"))})</span>')


def _criteria_table(k: int, step: dict) -> str:
    rows = ["<table><tr><th>criterion</th><th>measured</th><th>limit</th><th>result</th></tr>"]
    for j, r in enumerate(step.get("criteria", [])):
        css = {"pass": "pass", "fail": "fail"}.get(criterion_result(r, step), "unjudged")
        rows.append(f"<tr><td>{escape(r['criterion'])}</td>"
                    f'<td data-key="steps.{k}.criteria.{j}.measured" data-value="{escape(strict_json.dumps(r["measured"], indent=None))}">'
                    f"{escape(fmt(r['measured'], r['unit']))}</td>"
                    f'<td data-key="steps.{k}.criteria.{j}.limit" data-value="{escape(strict_json.dumps(r["limit"], indent=None))}">'
                    f"{escape(fmt(r['limit'], r['unit']))}</td>"
                    f'<td class="{css}" data-key="steps.{k}.criteria.{j}.passed">{escape(criterion_verdict(r, step))}</td></tr>')
    rows.append("</table>")
    return "".join(rows) if step.get("criteria") else "<p>No criteria: the step is judged on running to its end without an alarm.</p>"


def _residual_table(residuals: dict | None) -> str:
    """The twin's residuals in a step (`vdlm_hil.twin.residual_summary`): largest |residual|, its limit, alarm time."""
    if not residuals:
        return ""
    rows = "".join(
        f"<tr><td>{escape(name)}</td>" + ("<td colspan=4>not formed</td></tr>" if v is None else
                                           f"<td>{v['max_abs']:.4g}</td><td>{v['limit']:.4g}</td><td>{v['max_ratio']:.2f}</td>"
                                           f"<td>{escape(v['alarm']) + ' ' + fmt(v['alarm_s'], 's') if v['alarm_s'] else 'no alarm'}</td></tr>")
        for name, v in residuals.items())
    return ("<p>Residuals of the twin (measured − predicted; largest |residual| in the step, its limit there):</p>"
            "<table><tr><th>residual</th><th>largest |r|</th><th>limit</th><th>ratio</th><th>alarm</th></tr>"
            + rows + "</table>")


def step_records(records: np.ndarray, index: int) -> tuple[np.ndarray, list[tuple[float, float]]]:
    """A step's records for its plots (`index` from 0) with a row of NaN wherever records outside
    the step's clock (a pause, a recovery before a retry) lie between two of its own, so that the
    lines break there instead of joining across; and those gaps' (start, end) times."""
    own = np.flatnonzero(records["step"] == index)
    mine = records[own]
    breaks = np.flatnonzero(np.diff(own) > 1)
    if not breaks.size:
        return mine, []
    gaps = [(float(mine["t_s"][b]), float(mine["t_s"][b + 1])) for b in breaks]
    hole = np.zeros(1, records.dtype)
    for name in records.dtype.names:
        if np.issubdtype(records.dtype[name], np.floating):
            hole[name] = np.nan
    out = np.insert(mine, breaks + 1, hole)
    out["t_s"][breaks + 1 + np.arange(breaks.size)] = [0.5 * (a + b) for a, b in gaps]
    return out, gaps


def _step_plots(step: dict, records: np.ndarray, gaps: list[tuple[float, float]] = ()) -> str:
    """Displacement against setpoint, the pressures, and the force against the model's band; each
    gap (a pause, a recovery) shaded and left blank."""
    t = records["t_s"]
    held = [(a, b, "#eeeeee", "held", f"{a:.3f} … {b:.3f} s: outside the step's clock (a pause or a recovery)")
            for a, b in gaps]
    disp = line_plot(t, [Trace("displacement", 100 * records["displacement"], COLORS[0]),
                         Trace("setpoint", 100 * records["setpoint"], COLORS[1], "5,3")],
                     title="displacement against setpoint", xlabel="run time [s]", ylabel="%", spans=held)
    pressures = [Trace(name.replace("_pa", "").replace("_", " "), records[name] * 1e-6, COLORS[i])
                 for i, name in enumerate(("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa",
                                           "cylinder_pa"))]
    press = line_plot(t, pressures, title="pressures (absolute)", xlabel="run time [s]", ylabel="MPa", spans=held)
    bands = []
    for r in step.get("criteria", []):
        model = r.get("model_force_n")
        if model is not None:
            newer = r.get("unit") == "N"  # the limit in N (relative + absolute), else a fraction of the model (older runs)
            half = r["limit"] if newer else abs(model) * r["limit"]
            what = f"{half / 1e3:.3g} kN" if newer else f"{100 * r['limit']:.3g} %"
            bands.append(Band(f"model {model / 1e3:.3g} kN ± {what}", (model - half) / 1e3, (model + half) / 1e3))
    force = line_plot(t, [Trace("measured force", records["force_n"] / 1e3, COLORS[0])], bands=bands,
                      title="actuator force" + (" against the model's band (mean force criterion)" if bands else ""),
                      xlabel="run time [s]", ylabel="kN", spans=held)
    return disp + press + force


def _status_class(step: dict) -> str:
    """A step's colour: green passed, grey not run, red anything else (failed, skipped)."""
    return {"pass": "pass", "not run": "unjudged"}.get(step["status"], "fail")


def _overview_verdict(row: dict, step: dict) -> str:
    """A criterion's verdict in the steps' overview: PASS is lower case, FAIL shouts, "not judged" says so."""
    verdict = criterion_verdict(row, step)
    return "FAIL" if verdict == "fail" else "not judged" if verdict.startswith("not judged") else verdict


def _timeline(summary: dict, records: np.ndarray | None) -> str:
    spans, markers = [], []
    colors = {"pass": "#d4edda", "fail": "#f8d7da"}
    if records is not None and len(records):
        for s in summary["steps"]:
            mine = records["t_s"][records["step"] == s["index"] - 1]
            if mine.size:
                spans.append((float(mine[0]), float(mine[-1]), colors.get(s["status"], "#e2e3f3"),
                              f"{s['index']}: {s['status']}", f"step {s['index']}: {s['name']} — {s['status']}"))
    period = summary.get("period_s")
    causes = [alarm_text(e["cause"], e.get("channel") or "", period) if e["kind"] == "alarm" else e["cause"]
              for e in summary.get("events", [])]
    for e, cause in zip(summary.get("events", []), causes):
        markers.append(Marker(float(e["t_s"]), f"{e['t_s']:.3f} s {e['kind']}: {cause}", EVENT_COLORS.get(e["kind"], "#555")))
    x = records["t_s"] if records is not None and len(records) else np.array([m.x for m in markers] or [0.0, 1.0])
    plot = line_plot(x, [], markers=markers, spans=spans, y_axis=False,
                     title="steps (green passed, red failed) and events (hover for the cause)", xlabel="run time [s]",
                     ylabel="", height=110) if x.size else ""
    rows = "".join(f"<tr><td>{e['t_s']:.3f}</td><td>{escape(e['kind'])}</td><td>{escape(cause)}</td>"
                   f"<td>{_text(e.get('channel'))}</td><td>{_text(e.get('action'))}</td><td>{e.get('step', -1) + 1 or '—'}</td></tr>"
                   for e, cause in zip(summary.get("events", []), causes))
    table = ("<table><tr><th>t [s]</th><th>kind</th><th>cause</th><th>channel</th><th>action</th><th>step</th></tr>"
             + rows + "</table>") if rows else "<p>No alarm, fault or overrun.</p>"
    legend = " ".join(f'<span style="color:{c}">■ {k}</span>' for k, c in EVENT_COLORS.items())
    return plot + f'<p class="small">{legend}</p>' + table


def render(summary: dict, records: np.ndarray | None = None) -> str:
    """The page's HTML text (see the module docstring)."""
    status = summary["status"]
    recovered = summary.get("recovered")
    verdict_class = "recovered" if recovered else status
    verdict = verdict_words(summary)
    if recovered:
        verdict = f"RECOVERED, {verdict}: what the files held of a run that did not close"
    t = summary["timing"]
    header = [
        ("campaign", f"{_text(summary['campaign'])} — {_text(summary.get('description'))}"),
        ("campaign file", f"<code>{_text(summary.get('campaign_file'))}</code>"),
        ("operator", _text(operator_line(summary))),
        ("tags", _text(", ".join(summary.get("tags") or []))),
        ("rig", _text(summary.get("rig"))),
        ("started (local time)", f"{_text(summary.get('start_time_local'))} "
                                 f'<span class="small">UTC {_text(summary.get("start_time_utc"))}</span>'),
        ("host", _text(summary.get("host"))),
        ("software", _software(summary)),
        ("backend, pacing", f"{_text(summary.get('backend'))}, {_text(summary.get('pacing'))}; period "
                            f"{1e3 * summary['period_s']:g} ms" if summary.get("period_s") else _text(summary.get("backend"))),
        ("motor parameters", f"<code>{_text(summary.get('parameters'))}</code> (SHA-256 "
                             f"<code>{_text(summary.get('parameters_sha256'))}</code>)"),
        ("rig config", f"<code>{_text(summary.get('rig_config'))}</code>"),
        ("stop reason, exit code", f"{_text(readable(summary['stop_reason'], summary))}; exit code {_text(summary.get('exit_code'))}"),
        ("loop time", f"{summary['loop_time_s']:.3f} s"
                      + (f" in {summary['wall_time_s']:.2f} s of wall time" if summary.get("wall_time_s") is not None else "")
                      + f"; lateness p99 {fmt(t['lateness_us']['p99'])} µs; overruns {t['overruns']}"
                      if summary.get("loop_time_s") is not None else "—"),
    ]
    cal = summary.get("calibration")
    cal_html = ("<table><tr><th>channel</th><th>certificate</th></tr>" + "".join(
        f"<tr><td>{escape(c)}</td><td>{_text(cert)}</td></tr>" for c, cert in cal.items()) + "</table>"
                if cal else "<p>Not recorded (a run without run.mcap carries no rig calibration).</p>")
    overview = ["<table><tr><th>#</th><th>step</th><th>result</th><th>criteria</th><th>settling measured / predicted</th></tr>"]
    for s in summary["steps"]:
        crit = "; ".join(f"{escape(r['criterion'])} {escape(fmt(r['measured'], r['unit']))} "
                         f"(limit {escape(fmt(r['limit'], r['unit']))}): {escape(_overview_verdict(r, s))}"
                         for r in s.get("criteria", []))
        settle = s.get("settling")
        settle_text = f"{fmt(settle['measured_s'], 's')} / {fmt(settle['predicted_s'], 's')}" if settle else ""
        overview.append(f'<tr><td><a href="#step-{s["index"]}">{s["index"]}</a></td><td>{escape(s["name"])}</td>'
                        f'<td class="{_status_class(s)}">{escape(s["status"])}</td>'
                        f"<td>{crit}</td><td>{settle_text}</td></tr>")
    overview.append("</table>")
    steps = []
    for k, s in enumerate(summary["steps"]):
        head = f'<h3 id="step-{s["index"]}">Step {s["index"]}: {escape(s["name"])} — <span class="{_status_class(s)}">{escape(s["status"])}</span></h3>'
        if "timing" not in s:
            steps.append(head + f"<p>{_text(s.get('note') or 'not run')}</p>")
            continue
        conditions = (f"<p>{s['speed_rpm']:g} rpm, Δp {s['delta_p_pa'] / 1e6:g} MPa, displacement "
                      f"{100 * s['displacement']:g} %, {s['duration_s']:g} s; outcome: {escape(s['outcome'])}"
                      + (f"; settling {fmt(s['settling']['measured_s'], 's')} measured, "
                         f"{fmt(s['settling']['predicted_s'], 's')} predicted" if s.get("settling") else "")
                      + f"; work p99 {fmt(s['timing']['work_us']['p99'])} µs, overruns {s['timing']['overruns']}</p>")
        alarms = "".join(f"<li>{escape(a)}</li>" for a in s.get("alarms", [])[:10])
        body = head + conditions + _criteria_table(k, s) + (f"<p>Alarms:</p><ul>{alarms}</ul>" if alarms else "")
        body += _residual_table(s.get("residuals"))
        if records is not None and len(records):
            mine, gaps = step_records(records, s["index"] - 1)
            if len(mine):
                body += _step_plots(s, mine, gaps)
        steps.append(body)
    words = "".join(f"<li>{escape(line)}</li>" for line in explain(summary))
    # data, not markup: no "</" to end the script element, no control or non-ASCII character raw in the page
    data = strict_json.dumps(summary, indent=None, ensure_ascii=True).replace("</", "<\\/").replace("\x7f", "\\u007f")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>Run {escape(summary['run_id'])}: {escape(summary['campaign'])} — {escape(status)}</title>"
            f"<style>{STYLE}</style></head><body>"
            f"<h1>Run {escape(summary['run_id'])}</h1>"
            f'<div class="verdict {verdict_class}">{escape(verdict)}</div>'
            f"<h2>What happened</h2><ul>{words}</ul>"
            f"<h2>Run</h2>{_kv(header)}"
            f"<h2>Calibration certificates</h2>{cal_html}"
            f"<h2>Steps</h2>{''.join(overview)}{''.join(steps)}"
            f"<h2>Alarms and events</h2>{_timeline(summary, records)}"
            f'<script type="application/json" id="summary-json">{data}</script>'
            f"</body></html>\n")


def write_report(path: Path, summary: dict, records: np.ndarray | None = None) -> Path:
    """Write report.html (see the module docstring)."""
    path = Path(path)
    path.write_text(render(summary, records), encoding="utf-8")
    return path
