"""The identification's report: Markdown, strict JSON and a figure (matplotlib) beside the parameter file.

What it says: each parameter at BASE and fitted with its 1σ (from the Jacobian at the result) and
where that lies in its range, the sensor terms, the parameters left at BASE because the data cannot
tell them apart (each with a line saying so), the singular values of the Jacobian at BASE and the
parameters along the smallest, the strong correlations, and the residuals per target before and
after: normalised (in their 1σ) and in their units.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vdlm_hil import strict_json
from vdlm_hil.identify.fit import BLOCKS, IDENTIFIABLE_FRACTION, Fit
from vdlm_hil.identify.free import SPECS

STRONG_CORRELATION = 0.9
"""Pairs of fitted parameters correlated beyond this are listed."""


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else float("nan")


def _unit_scale(unit: str) -> tuple[float, str]:
    """How the report shows a unit: lengths in mm, pressures in MPa, volumes in cm³, fractions bare."""
    return {"m": (1e3, "mm"), "Pa": (1e-6, "MPa"), "m³": (1e6, "cm³"), "1": (1.0, "")}.get(unit, (1.0, unit))


def _fmt(value: float, unit: str) -> str:
    factor, shown = _unit_scale(unit)
    if not np.isfinite(value):
        return "—"
    return f"{value * factor:.6g} {shown}".strip()


def physical_residuals(fit: Fit) -> dict[str, dict[str, float]]:
    """Per target kind, the rms miss in its unit before and after (the normalised residuals times their σ,
    the fit's scale of the kind included)."""
    p = fit.problem
    sigmas = {
        "hold force": p.hold_force_sigma_n,
        "hold band": p.hold_force_sigma_n,
        "cylinder pressure": np.concatenate([h.pressure_sigma_pa for h in p.holds]),
        "piston travel": np.concatenate([h.travel_sigma_m for h in p.holds]),
        "move force": np.concatenate([m.force_sigma_n for m in p.moves]) if p.moves else np.zeros(0),
    }
    sigmas = {b: sigmas[b] * scale for b, scale in zip(BLOCKS, p.block_scale)}
    units = {"hold force": "N", "hold band": "N", "cylinder pressure": "Pa", "piston travel": "m", "move force": "N"}
    out = {}
    for block in BLOCKS:
        before, after = fit.before.residuals[block], fit.after.residuals[block]
        out[block] = {"targets": int(before.size), "unit": units[block],
                      "normalised_before": _rms(before), "normalised_after": _rms(after),
                      "rms_before": _rms(before * sigmas[block]), "rms_after": _rms(after * sigmas[block])}
    return out


def report_dict(fit: Fit, runs: list[str], base_path: str, out_path: str, elapsed_s: float) -> dict:
    p = fit.problem
    width = fit.upper - fit.lower
    params = []
    for k, name in enumerate(p.names):
        spec = SPECS[name]
        params.append({"name": name, "section": spec.section, "unit": spec.unit, "what": spec.what,
                       "base": fit.base_values[k], "value": fit.values[k], "sigma": fit.sigma[k],
                       "sigma_at_base": fit.sigma_at_base[k], "lower": fit.lower[k], "upper": fit.upper[k],
                       "sigma_share_of_range": fit.sigma_at_base[k] / width[k] if width[k] > 0 else None,
                       "identified": bool(fit.identified[k]), "in_file": spec.in_file})
    fitted = [n for n, i in zip(p.names, fit.identified) if i]
    smallest = []
    for k in np.argsort(fit.singular_values)[:3]:
        v = fit.singular_vectors[:, k]
        order = np.argsort(-np.abs(v))[:3]
        smallest.append({"singular_value": fit.singular_values[k],
                         "along": [{"name": p.names[j], "component": v[j]} for j in order]})
    pairs = []
    for a in range(len(fitted)):
        for b in range(a + 1, len(fitted)):
            if abs(fit.correlation[a, b]) >= STRONG_CORRELATION:
                pairs.append({"a": fitted[a], "b": fitted[b], "correlation": fit.correlation[a, b]})
    holds = [{"run": h.run, "step": h.step, "name": h.name, "measured_force_n": h.force_n,
              "model_force_before_n": fb, "model_force_after_n": fa, "band_shown_n": h.band_n,
              "model_band_before_n": bb, "model_band_after_n": ba}
             for h, fb, fa, bb, ba in zip(p.holds, fit.before.hold_force_n, fit.after.hold_force_n,
                                         fit.before.hold_band_n, fit.after.hold_band_n)]
    return {"runs": runs, "base": base_path, "parameter_file": out_path, "elapsed_s": elapsed_s,
            "evaluations": fit.evaluations, "solver": fit.message, "chi2_scale": fit.chi2_scale,
            "identifiable_fraction": IDENTIFIABLE_FRACTION, "parameters": params, "fitted": fitted,
            "left_at_base": [n for n, i in zip(p.names, fit.identified) if not i],
            "singular_values": fit.singular_values, "smallest_directions": smallest,
            "correlation": {"names": fitted, "matrix": fit.correlation}, "strong_correlations": pairs,
            "residuals": physical_residuals(fit), "holds": holds, "notes": fit.notes}


def markdown(data: dict) -> str:
    lines = [f"# Identification: {', '.join(data['runs'])}", "",
             f"BASE `{data['base']}` → `{data['parameter_file']}`; {data['evaluations']} model evaluations in "
             f"{data['elapsed_s']:.1f} s; solver: {data['solver']}; reduced χ² at the result {data['chi2_scale']:.3g} "
             "(the σ below are scaled by it where it exceeds 1).", "",
             "## Parameters", "",
             "| parameter | BASE | fitted | ±1σ | 1σ at BASE / range | |", "|---|---|---|---|---|---|"]
    for q in data["parameters"]:
        if not q["in_file"]:
            continue
        status = "fitted" if q["identified"] else "**not identifiable: left at BASE**"
        share = q["sigma_share_of_range"]
        lines.append(f"| `{q['name']}` | {_fmt(q['base'], q['unit'])} | {_fmt(q['value'], q['unit'])} | "
                     f"{_fmt(q['sigma'], q['unit'])} | {'—' if share is None else f'{share:.1%}'} | {status} |")
    lines += ["", "The rig's sensor terms (fitted beside the model, not written to the file):", "",
              "| term | fitted | ±1σ | what |", "|---|---|---|---|"]
    for q in data["parameters"]:
        if q["in_file"]:
            continue
        lines.append(f"| `{q['name']}` | {_fmt(q['value'], q['unit'])} | {_fmt(q['sigma'], q['unit'])} | {q['what']} |")
    lines += [""]
    for q in data["parameters"]:
        if not q["identified"]:
            lines.append(f"- `{q['name']}`: the data cannot tell it apart from the other parameters (1σ "
                         f"{_fmt(q['sigma_at_base'], q['unit'])} with every parameter free, "
                         f"{q['sigma_share_of_range']:.0%} of its range, more than {data['identifiable_fraction']:.0%}): "
                         f"left at BASE, {_fmt(q['base'], q['unit'])}.")
    lines += [f"- {note}" for note in data["notes"]]
    lines += ["", "## What the data can tell apart", "",
              "Singular values of the Jacobian at BASE (residuals in their 1σ per parameter in its scale): "
              + ", ".join(f"{s:.3g}" for s in data["singular_values"]) + ".", ""]
    for d in data["smallest_directions"]:
        along = ", ".join(f"{a['component']:+.2f}·`{a['name']}`" for a in d["along"])
        lines.append(f"- {d['singular_value']:.3g} along {along}")
    if data["strong_correlations"]:
        lines += ["", f"Fitted pairs correlated beyond {STRONG_CORRELATION:g}:", ""]
        lines += [f"- `{c['a']}` and `{c['b']}`: {c['correlation']:+.3f}" for c in data["strong_correlations"]]
    lines += ["", "## Residuals per target", "", "| target | count | rms before | rms after | in σ before | in σ after |",
              "|---|---|---|---|---|---|"]
    for block, r in data["residuals"].items():
        lines.append(f"| {block} | {r['targets']} | {_fmt(r['rms_before'], r['unit'])} | {_fmt(r['rms_after'], r['unit'])} | "
                     f"{r['normalised_before']:.3g} | {r['normalised_after']:.3g} |")
    lines += ["", "| run | step | hold | measured force | model before | model after | band shown | model band after |",
              "|---|---|---|---|---|---|---|---|"]
    for h in data["holds"]:
        lines.append(f"| {h['run']} | {h['step']} | {h['name']} | {h['measured_force_n']:.0f} N | "
                     f"{h['model_force_before_n']:.0f} N | {h['model_force_after_n']:.0f} N | {h['band_shown_n']:.0f} N | "
                     f"{h['model_band_after_n']:.0f} N |")
    lines += ["", "The band shown is the part of the friction band the dither made visible (the DAM sticks and slips "
              "with the load's ripple): at most the model's band, which is all the fit asks of it."]
    return "\n".join(lines) + "\n"


def figure(fit: Fit, data: dict, path: Path) -> Path:
    """Hold forces measured against the model before and after, residuals per target, the parameters'
    moves in σ, the singular values."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(13, 9))
    holds = data["holds"]
    x = np.arange(len(holds))
    measured = np.array([h["measured_force_n"] for h in holds])
    ax[0, 0].plot(x, measured / 1e3, "ko", label="measured")
    ax[0, 0].plot(x, np.array([h["model_force_before_n"] for h in holds]) / 1e3, "x", label="model, BASE")
    ax[0, 0].plot(x, np.array([h["model_force_after_n"] for h in holds]) / 1e3, "+", label="model, fitted")
    ax[0, 0].set(xlabel="hold", ylabel="holding force [kN]", title="Holding force per hold")
    ax[0, 0].legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize="small")
    blocks = list(data["residuals"])
    before = [data["residuals"][b]["normalised_before"] for b in blocks]
    after = [data["residuals"][b]["normalised_after"] for b in blocks]
    pos = np.arange(len(blocks))
    ax[0, 1].bar(pos - 0.2, np.nan_to_num(before), 0.4, label="BASE")
    ax[0, 1].bar(pos + 0.2, np.nan_to_num(after), 0.4, label="fitted")
    ax[0, 1].set_xticks(pos, blocks, rotation=20, fontsize="small")
    ax[0, 1].set(ylabel="rms residual [σ]", title="Residuals per target")
    ax[0, 1].legend(fontsize="small")
    params = data["parameters"]
    shift = [(q["value"] - q["base"]) / q["sigma"] if q["identified"] and q["sigma"] else 0.0 for q in params]
    colors = ["tab:blue" if q["identified"] else "tab:gray" for q in params]
    ax[1, 0].barh(np.arange(len(params)), shift, color=colors)
    ax[1, 0].set_yticks(np.arange(len(params)), [q["name"] for q in params], fontsize="small")
    ax[1, 0].set(xlabel="fitted − BASE [σ] (grey: left at BASE)", title="Parameters")
    ax[1, 1].semilogy(np.arange(1, len(fit.singular_values) + 1), fit.singular_values, "o-")
    ax[1, 1].set(xlabel="index", ylabel="singular value", title="Jacobian at BASE")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(fit: Fit, runs: list[str], base_path: str, out_path: Path, elapsed_s: float) -> list[Path]:
    """`<out>.md`, `<out>.json` and `<out>.png` beside the written parameter file."""
    data = report_dict(fit, runs, str(base_path), str(out_path), elapsed_s)
    md, js, png = (out_path.with_suffix(s) for s in (".md", ".json", ".png"))
    md.write_text(markdown(data), encoding="utf-8")
    js.write_text(strict_json.dumps(data), encoding="utf-8")
    figure(fit, data, png)
    return [md, js, png]
