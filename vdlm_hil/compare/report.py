"""What `vdlm-hil compare` leaves: compare.md, compare.json, compare.png (the paper's Fig 8 rows,
measured against model) and model.rrd (the model's prediction under /model/..., joining the run's
recording in the viewer)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from vdlm_hil.compare.scoring import Comparison, SignalResult

DISPLAY = {"piston_travel_m": ("piston travel", "mm", 1e3), "cylinder_pa": ("cylinder pressure", "MPa", 1e-6),
           "displacement": ("displacement", "%", 100.0), "force_n": ("actuator force", "N", 1.0)}


def write_outputs(result: Comparison, out: Path, run_dir: Path | None = None) -> list[Path]:
    """Write the four outputs into `out`; the .rrd joins the recording of the run in `run_dir` (default `out`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "compare.md", out / "compare.json", out / "compare.png", out / "model.rrd"]
    paths[0].write_text(markdown(result))
    paths[1].write_text(json.dumps(_finite(result.to_dict()), indent=1, ensure_ascii=False) + "\n")
    figure(result, paths[2])
    model_rrd(result, paths[3], Path(run_dir or out))
    return paths


def _finite(x):
    """NaN/inf → null, so the JSON is standard."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fmt(value: float, name: str, digits: int = 4) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value * DISPLAY[name][2]:.{digits}g}"


def _pct(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{value:+.2f} %"


def markdown(result: Comparison) -> str:
    a = result.alignment
    lines = [
        f"# Measured against the model: {'PASS' if result.passed else 'FAIL'}", "",
        f"- source: `{result.source}`, {result.duration_s:.3f} s at {1 / result.dt_s:.4g} Hz",
        f"- alignment: by {a.method}; reference {a.reference or '—'}; lag {a.lag_s * 1e3:.2f} ms"
        + (f" (modulo the lobe period, {a.modulo_s * 1e3:.1f} ms)" if a.modulo_s else "")
        + f"; confidence {a.confidence:.3f} — {'aligned' if a.aligned else '**not aligned**'}: {a.note}",
        f"- largest mean difference: **{result.largest}** {result.signals[result.largest].mean_diff_pct:+.1f} % of the model",
        "",
        "Differences are measured − model; % of the model's RMS value (peak: of its peak by magnitude). NRMSE is RMSE over",
        "the model's range. Band: Simulink Data Inspector tolerance max(abs, rel·|model|), widened by ±time;",
        "pass when every compared sample lies inside.", "",
        "| signal | unit | mean meas. | mean model | mean diff | mean diff % | peak diff % | RMSE | NRMSE | max error | r | band abs / rel / time | outside | result |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in result.signals.items():
        unit = DISPLAY[name][1]
        t = r.tolerance
        lines.append(
            f"| {name} | {unit} | {_fmt(r.mean_measured, name)} | {_fmt(r.mean_model, name)} | {_fmt(r.mean_diff, name, 3)} "
            f"| {_pct(r.mean_diff_pct)} | {_pct(r.peak_diff_pct)} | {_fmt(r.rmse, name, 3)} | "
            f"{'—' if not math.isfinite(r.nrmse) else f'{r.nrmse:.3f}'} | {_fmt(r.max_error, name, 3)} at {r.max_error_t_s:.3f} s | "
            f"{'—' if not math.isfinite(r.correlation) else f'{r.correlation:.4f}'} | {_fmt(t.abs, name, 3)} / {t.rel:g} / "
            f"{t.time_s * 1e3:.2f} ms | {100 * r.outside_fraction:.2f} % | {'pass' if r.passed else '**FAIL**'} |")
    for name, why in result.skipped.items():
        lines.append(f"| {name} | | not compared: {why} | | | | | | | | | | | |")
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


def _one_revolution(result: Comparison) -> tuple[np.ndarray, np.ndarray, str]:
    """Mask and x values of the last complete revolution among the compared samples (the paper's
    Fig 8 spans one), or of all compared samples against time if there is none."""
    k = np.flatnonzero(result.compared)
    angle = result.shaft_angle_rad[k]
    turn = np.abs(angle - angle[-1])
    start = np.flatnonzero(turn >= 2 * math.pi)
    mask = np.zeros(result.t_s.size, dtype=bool)
    if start.size:
        first = k[start[-1]]
        mask[first:k[-1] + 1] = True
        x = np.degrees(np.abs(result.shaft_angle_rad - result.shaft_angle_rad[first]))
        return mask, x, "shaft angle over one revolution [deg]"
    mask[k] = True
    return mask, result.t_s, "time [s]"


def figure(result: Comparison, path: Path) -> Path:
    """Rows like the paper's Fig 8: piston position, cylinder pressure, cap/rod pressures,
    displacement, actuator force; measured solid, model dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mask, x, xlabel = _one_revolution(result)
    fig, axes = plt.subplots(5, 1, figsize=(9, 12), sharex=True)
    rows = [("piston_travel_m", axes[0]), ("cylinder_pa", axes[1]), ("displacement", axes[3]), ("force_n", axes[4])]
    for name, ax in rows:
        label, unit, scale = DISPLAY[name]
        if name in result.measured:
            ax.plot(x[mask], result.measured[name][mask] * scale, lw=1.0, label="measured")
        if name in result.model:
            ax.plot(x[mask], result.model[name][mask] * scale, "--", lw=1.0,
                    label="setpoint" if name == "displacement" else "model")
        r = result.signals.get(name)
        title = f"{label}: mean diff {r.mean_diff_pct:+.1f} %, NRMSE {r.nrmse:.3f}, {'pass' if r.passed else 'FAIL'}" if r else label
        ax.set_title(title, fontsize=9, loc="left")
        ax.set_ylabel(f"{label} [{unit}]", fontsize=8)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.legend(fontsize=7, loc="upper right")
    ax = axes[2]
    for name in ("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa"):
        if name in result.measured:
            ax.plot(x[mask], result.measured[name][mask] * 1e-6, lw=0.8, label=name.replace("_pa", ""))
    if result.model.get("actuator_cap_pa") is not None:
        ax.plot(x[mask], result.model["actuator_cap_pa"][mask] * 1e-6, "--", lw=1.0, label="cap, model (measured rod)")
    ax.set_title("actuator cap/rod pressures (model: the cap pressure its force needs)", fontsize=9, loc="left")
    ax.set_ylabel("pressure [MPa]", fontsize=8)
    if ax.lines:
        ax.legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1].set_xlabel(xlabel)
    a = result.alignment
    fig.suptitle(f"{Path(result.source).name}: measured vs model — {'PASS' if result.passed else 'FAIL'}; "
                 f"aligned by {a.method}, lag {a.lag_s * 1e3:.1f} ms, confidence {a.confidence:.2f}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
