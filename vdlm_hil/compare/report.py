"""What `vdlm-hil compare` leaves: compare.md, compare.json, compare.png (the paper's Fig 8 rows,
measured against model over one named revolution), compare_run.png (every compared signal over the
whole run with its band, the failing samples marked) and model.rrd (the model's prediction under
/model/..., joining the run's recording in the viewer)."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

from vdlm_hil.compare.inputs import headline
from vdlm_hil.compare.scoring import Comparison, SignalResult, failure_text, summary_line
from vdlm_hil.strict_json import dumps

DISPLAY = {"piston_travel_m": ("piston travel", "mm", 1e3), "cylinder_pa": ("cylinder pressure", "MPa", 1e-6),
           "displacement": ("displacement", "%", 100.0), "force_n": ("actuator force", "N", 1.0)}


def write_outputs(result: Comparison, out: Path, run_dir: Path | None = None, incomplete: str = "") -> list[Path]:
    """Write the five outputs into `out`; the .rrd joins the recording of the run in `run_dir` (default `out`).
    `incomplete`: why the record is not the whole run (`Record.incomplete`), leading the headlines."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "compare.md", out / "compare.json", out / "compare.png", out / "compare_run.png", out / "model.rrd"]
    paths[0].write_text(markdown(result, incomplete), encoding="utf-8")
    doc = result.to_dict()
    doc.update(headline=headline(doc["headline"], incomplete), incomplete=incomplete or None)
    paths[1].write_text(dumps(doc, indent=1) + "\n", encoding="utf-8")
    figure(result, paths[2])
    run_figure(result, paths[3])
    model_rrd(result, paths[4], Path(run_dir or out))
    return paths


def _fmt(value: float, name: str, digits: int = 4) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value * DISPLAY[name][2]:.{digits}g}"


def _pct(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{value:+.2f} %"


def markdown(result: Comparison, incomplete: str = "") -> str:
    """compare.md: the headline, a row per signal, the bands' reasons, per lobe and per revolution."""
    a = result.alignment
    lines = [
        f"# Measured against the model: {'INCOMPLETE, ' if incomplete else ''}{'PASS' if result.passed else 'FAIL'}", "",
        headline(summary_line(result), incomplete), "",
        f"- source: `{result.source}`, {result.duration_s:.3f} s at {1 / result.dt_s:.4g} Hz",
        _parameters_line(result.parameters),
        f"- alignment: by {a.method}; reference {a.reference or '—'}; lag {a.lag_s * 1e3:.2f} ms"
        + (f" (modulo the lobe period, {a.modulo_s * 1e3:.1f} ms)" if a.modulo_s else "")
        + f"; confidence {a.confidence:.3f} — {'aligned' if a.aligned else '**not aligned**'}: {a.note}",
        f"- largest mean difference: **{result.largest}** {result.signals[result.largest].mean_diff_pct:+.1f} % of the model",
        "",
        "Differences are measured − model; % of the model's RMS value. Peak difference: the largest |measured − model|",
        "at one time (no time widening). NRMSE is RMSE over the model's range. Band: Simulink Data Inspector tolerance",
        "max(abs + the model's own uncertainty at each sample, rel·|model|), widened by ±time. Spikes: samples stepping",
        "away and back, each step larger than the model's largest step within ±time plus twice the tolerance. Pass:",
        "every compared sample inside the band, no spike.",
        "The displacement against its setpoint is the controller's tracking, judged by `vdlm-hil run`, not compared here.", "",
        "| signal | unit | mean meas. | mean model | mean diff | mean diff % | peak difference | RMSE | NRMSE | r | band abs / rel / time | outside the band | spikes | result |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in result.signals.items():
        unit = DISPLAY[name][1]
        t = r.tolerance
        spikes = "0" if r.spike_passed else f"{r.n_spikes}, worst {_fmt(r.worst_spike, name, 3)} at {r.worst_spike_t_s:.3f} s"
        lines.append(
            f"| {name} | {unit} | {_fmt(r.mean_measured, name)} | {_fmt(r.mean_model, name)} | {_fmt(r.mean_diff, name, 3)} "
            f"| {_pct(r.mean_diff_pct)} | {_fmt(r.max_error, name, 3)} at {r.max_error_t_s:.3f} s | {_fmt(r.rmse, name, 3)} | "
            f"{'—' if not math.isfinite(r.nrmse) else f'{r.nrmse:.3f}'} | "
            f"{'—' if not math.isfinite(r.correlation) else f'{r.correlation:.4f}'} | {_fmt(t.abs, name, 3)}"
            f"{'' if t.model is None else ' + up to ' + _fmt(float(np.max(t.model)), name, 3)} / {t.rel:g} / "
            f"{t.time_s * 1e3:.2f} ms | {r.n_outside} of {r.n} | {spikes} | {'pass' if r.passed else '**FAIL**'} |")
    for name, why in result.skipped.items():
        lines.append(f"| {name} | | not compared: {why} | | | | | | | | | | | |")
    for name in result.failed_signals:
        lines.append(f"\n**{name} fails**: {failure_text(result.signals[name])}.")
    lines += ["", "## Tolerance bands", ""]
    lines += [f"- {name}: {r.tolerance.why}" for name, r in result.signals.items()]
    lines += ["", "## Per cam lobe", "",
              "Lobe of the cam facing the instrumented cylinder (module 0), over all revolutions; scatter is the",
              "standard deviation of the lobe's mean difference between revolutions; range diff is the difference",
              "of the peak-to-peak ranges (a lobe's lift error shows there).", ""]
    for name, r in result.signals.items():
        lines += _lobe_table(name, r)
    lines += ["## Per revolution", ""]
    for name, r in result.signals.items():
        unit = DISPLAY[name][1]
        lines += [f"### {name} [{unit}]", "", "| revolution | samples | mean diff | RMSE | max error | range diff |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {d['revolution']} | {d['n']} | {_fmt(d['mean_diff'], name, 3)} | {_fmt(d['rmse'], name, 3)} | "
                  f"{_fmt(d['max_error'], name, 3)} | {_fmt(d['range_diff'], name, 3)} |" for d in r.per_revolution]
        lines.append("")
    return "\n".join(lines)


def _parameters_line(p: dict) -> str:
    """Which parameter file the model ran with, its SHA-256, and whether the run used the same bytes."""
    ran = p.get("run") or {}
    same = {True: "the file the run used", False: f"**not** the run's (`{ran.get('path')}`, SHA-256 {ran.get('sha256')})",
            None: "the run recorded no SHA-256"}[p.get("same_as_run")]
    return f"- parameters: `{p.get('path')}`, SHA-256 {p.get('sha256') or '—'}: {same}"


def _lobe_table(name: str, r: SignalResult) -> list[str]:
    unit = DISPLAY[name][1]
    verdict = (f"**lobe-periodic**: the lobes' mean differences spread {_fmt(r.lobe_spread, name, 3)} {unit}"
               if r.lobe_periodic else f"not lobe-periodic (spread {_fmt(r.lobe_spread, name, 3)} {unit})")
    rows = [f"### {name} [{unit}] — {verdict}", "",
            "| lobe | samples | mean diff | scatter | RMSE | max error | range diff |", "|---|---|---|---|---|---|---|"]
    for d in r.per_lobe:
        rows.append(f"| {d['lobe']} | {d['n']} | {_fmt(d['mean_diff'], name, 3)} | {_fmt(d.get('mean_diff_scatter', math.nan), name, 2)} "
                    f"| {_fmt(d['rmse'], name, 3)} | {_fmt(d['max_error'], name, 3)} | {_fmt(d['range_diff'], name, 3)} |")
    return rows + [""]


def _one_revolution(result: Comparison) -> tuple[np.ndarray, np.ndarray, str, str]:
    """Mask, x values, x label and name of the last complete revolution among the compared samples
    (the paper's Fig 8 spans one), or of all compared samples against time if there is none."""
    k = np.flatnonzero(result.compared)
    angle = result.shaft_angle_rad[k]
    turn = np.abs(angle - angle[-1])
    start = np.flatnonzero(turn >= 2 * math.pi)
    mask = np.zeros(result.t_s.size, dtype=bool)
    if start.size:
        first = k[start[-1]]
        mask[first:k[-1] + 1] = True
        x = np.degrees(np.abs(result.shaft_angle_rad - result.shaft_angle_rad[first]))
        total = int(np.abs(angle[-1] - angle[0]) // (2 * math.pi))
        step = "" if result.step is None else f", campaign step {int(result.step[first]) + 1}"
        name = (f"revolution {total} of {total} compared (the last whole one), t = {result.t_s[first]:.3f} … "
                f"{result.t_s[k[-1]]:.3f} s{step}")
        return mask, x, "shaft angle from the revolution's start [deg]", name
    mask[k] = True
    return mask, result.t_s, "time [s]", "every compared sample (no whole revolution)"


def figure(result: Comparison, path: Path) -> Path:
    """Rows like the paper's Fig 8: piston position, cylinder pressure, cap/rod pressures,
    displacement, actuator force; measured solid, model dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mask, x, xlabel, revolution = _one_revolution(result)
    fig, axes = plt.subplots(5, 1, figsize=(11, 12), sharex=True)
    rows = [("piston_travel_m", axes[0]), ("cylinder_pa", axes[1]), ("displacement", axes[3]), ("force_n", axes[4])]
    for name, ax in rows:
        label, unit, scale = DISPLAY[name]
        if name in result.measured:
            ax.plot(x[mask], result.measured[name][mask] * scale, lw=1.0, label="measured")
        if name == "displacement" and "setpoint" in result.measured:
            ax.plot(x[mask], result.measured["setpoint"][mask] * scale, "--", lw=1.0, label="setpoint")
        elif name in result.model:
            ax.plot(x[mask], result.model[name][mask] * scale, "--", lw=1.0, label="model")
        if name in result.band_low:
            ax.fill_between(x[mask], result.band_low[name][mask] * scale, result.band_high[name][mask] * scale,
                            color="0.5", alpha=0.2, lw=0, label="band")
        r = result.signals.get(name)
        title = (f"{label}: mean diff {r.mean_diff_pct:+.1f} %, peak difference {_fmt(r.max_error, name, 3)} {unit}, "
                 f"{r.n_outside} of {r.n} outside, {r.n_spikes} spikes: {'pass' if r.passed else 'FAIL'}" if r else
                 "displacement: the controller's tracking (judged by `vdlm-hil run`, not compared)" if name == "displacement"
                 else label)
        ax.set_title(title, fontsize=9, loc="left")
        ax.set_ylabel(f"{label} [{unit}]", fontsize=8)
        ax.ticklabel_format(axis="y", useOffset=False)
        if ax.lines:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)  # beside, not on the traces
    ax = axes[2]
    for name in ("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa"):
        if name in result.measured:
            ax.plot(x[mask], result.measured[name][mask] * 1e-6, lw=0.8, label=name.replace("_pa", ""))
    if result.model.get("actuator_cap_pa") is not None:
        ax.plot(x[mask], result.model["actuator_cap_pa"][mask] * 1e-6, "--", lw=1.0, label="cap, model (measured rod)")
    ax.set_title("actuator cap/rod pressures (model: the cap pressure its force needs)", fontsize=9, loc="left")
    ax.set_ylabel("pressure [MPa]", fontsize=8)
    if ax.lines:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    axes[-1].set_xlabel(xlabel)
    a = result.alignment
    fig.suptitle(f"{Path(result.source).name}: measured vs model — {'PASS' if result.passed else 'FAIL'}; "
                 f"aligned by {a.method}, lag {a.lag_s * 1e3:.1f} ms, confidence {a.confidence:.2f}\n{revolution}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_figure(result: Comparison, path: Path) -> Path:
    """Every compared signal over the whole record: measured, the model's band, and in red the
    samples that fail (outside the band, or either end of a spike); grey where not compared."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result.signals)
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 2.6 * len(names) + 0.8), sharex=True, squeeze=False)
    t = result.t_s
    for ax, name in zip(axes[:, 0], names):
        label, unit, scale = DISPLAY[name]
        r = result.signals[name]
        ax.fill_between(t, result.band_low[name] * scale, result.band_high[name] * scale, color="tab:orange",
                        alpha=0.3, lw=0, label="model's band")
        ax.plot(t, result.measured[name] * scale, lw=0.6, color="tab:blue", label="measured")
        bad = result.failing[name]
        ax.plot(t[bad], result.measured[name][bad] * scale, "o", ms=3, color="red",
                label=f"failing ({np.count_nonzero(bad)} samples)")
        for a, b in _spans(~result.compared):
            ax.axvspan(t[a], t[b], color="0.85", lw=0)
        for j, (a, b) in enumerate(_spans(~np.isfinite(result.band_high[name]) & result.compared)):
            ax.axvspan(t[a], t[b], color="tab:purple", alpha=0.12, lw=0,
                       label="not judged: the actuator may rest on an end stop" if j == 0 else None)
        ax.set_title(textwrap.fill(f"{label}: {'pass' if r.passed else 'FAIL — ' + failure_text(r)}", 120), fontsize=9,
                     loc="left")
        ax.set_ylabel(f"[{unit}]", fontsize=8)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    if result.step is not None:
        for k in np.flatnonzero(np.diff(result.step)) + 1:
            for ax in axes[:, 0]:
                ax.axvline(t[k], color="0.4", lw=0.6, ls=":")
    axes[-1, 0].set_xlabel("time [s] (dotted: a campaign step starts; grey: not compared)")
    fig.suptitle(f"{Path(result.source).name}: the whole record against the model — "
                 f"{'PASS' if result.passed else 'FAIL'}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in a mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1))


def model_rrd(result: Comparison, path: Path, run_dir: Path) -> Path:
    """The model's prediction as a recording that joins the run's (`vdlm_hil.recording.rerun_log`, same
    recording id: the run folder's name): /model/... twins of the measured series, at the measured
    samples' times (the lag removed), so `rerun run.rrd model.rrd` overlays them."""
    from vdlm_hil.recording.rerun_log import write_model_recording

    t = result.t_s + (result.alignment.lag_s if result.alignment.aligned else 0.0)
    series = {name: (t, values) for name, values in result.model.items() if name in DISPLAY}
    cap = result.model.get("actuator_cap_pa")
    if cap is not None:  # both actuators hang on the same valve ports: one required cap pressure
        series.update(actuator1_cap_pa=(t, cap), actuator2_cap_pa=(t, cap))
    return write_model_recording(run_dir, series, path=path)
