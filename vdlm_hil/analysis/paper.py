"""`vdlm-hil paper`: the paper's results beside the model's, and the analogues of its Figs 9–12.

Every number of the table is computed here from the model; the paper's values are quoted with
where they come from. Writes `paper.md`, `paper.json` and `fig9.png` … `fig12.png`.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.signal import find_peaks

from plant.analysis import Analysis, MotorModel
from plant.parameters import DEFAULT_PARAMETER_FILE
from vdlm_hil import __version__, strict_json
from vdlm_hil.analysis.sweep import Case, Summary, analyse_case, run_sweep

SPEEDS_RPM = (40.0, 96.0, 148.0)
PRESSURES_PA = (22e6, 33e6)
SETTLING_TIMES_S = (0.019, 0.025, 0.050, 0.075, 0.100, 0.150)
SIZING_PRESSURE_PA = 13.79e6  # paper §3.2: 2000 psi
CONSTANT_CASE_DP_PA = 22e6
"""Δp of the constant-displacement row (40 rpm, 100 %): the paper does not state the test's Δp; the
lower of its two analysis pressures is taken (not fitted)."""
HOLDING_NOTE = "0.27–0.37 at 100 % with the chosen ones; 1.86 kN would need about 0.04"
PEAK_NOTE = ("peaks include trapped-oil spikes: the DAM moves the pistons while a valve window is closed; "
             "the baseline is the large holding force")
INERTIA_THRESHOLD = 0.10
"""Inertia "matters" once the inertial force reaches this fraction of the constant-displacement peak."""


@dataclass(frozen=True)
class Row:
    """One result of the paper beside the model's value."""

    result: str
    paper: float | None
    model: float
    unit: str
    source: str
    note: str = ""

    @property
    def difference(self) -> float | None:
        if self.paper is None or self.paper == 0 or not math.isfinite(self.model):
            return None
        return (self.model - self.paper) / abs(self.paper)

    @property
    def verdict(self) -> str:
        d = self.difference
        if d is None:
            return "no paper value"
        if not math.isfinite(self.model):
            return "not reached"
        return "within 10 %" if abs(d) <= 0.10 else "misses 10 %"


def grid_cases(model: MotorModel) -> list[Case]:
    """Fig 11's grid (both directions, every speed, pressure and settling time) and the constants."""
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    cases = []
    for speed in SPEEDS_RPM:
        for dp in PRESSURES_PA:
            cases += [Case(speed, dp, full), Case(speed, dp, half)]
            for ts in SETTLING_TIMES_S:
                cases += [Case(speed, dp, full, half, ts), Case(speed, dp, half, full, ts)]
    cases.append(Case(40.0, CONSTANT_CASE_DP_PA, full))
    return list(dict.fromkeys(cases))


def _find(summaries: dict, speed, dp, start, end=None, ts=None) -> Summary:
    return summaries[Case(speed, dp, start, end, ts)]


def _growth(a: Summary, b: Summary) -> float:
    """Percent by which a's peak force magnitude exceeds b's."""
    return 100.0 * (a.max_abs_force_n / b.max_abs_force_n - 1.0)


def force_peaks_per_revolution(a: Analysis) -> int:
    """Local maxima of the actuator force over one revolution, counting peaks whose prominence is
    at least 5 % of the force's range (ignores integration ripple)."""
    w = a.window(a.t_step_s)
    f = a.actuator_force_n[w]
    t = a.t_s[w]
    rev = t < t[0] + 2 * math.pi / (a.speed_rpm * 2 * math.pi / 60)
    f = f[rev]
    peaks, _ = find_peaks(np.concatenate([f, f[:1]]), prominence=0.05 * (f.max() - f.min()))
    return int(peaks.size)


def inertia_threshold_s(summaries: dict, speed, dp, full, half) -> float:
    """Longest settling time at which the inertial force (with minus without inertia) reaches
    `INERTIA_THRESHOLD` of the peak force at constant start displacement (interpolated in T_s)."""
    ts = np.array(SETTLING_TIMES_S)
    base = _find(summaries, speed, dp, full).max_abs_force_n
    share = np.array([_find(summaries, speed, dp, full, half, t).max_inertial_force_n / base for t in ts])
    above = share >= INERTIA_THRESHOLD
    if above.all():
        return float(ts[-1])
    if not above.any():
        return float("nan")
    i = int(np.argmin(above)) - 1  # last settling time above the threshold, then interpolate to the next
    return float(np.interp(INERTIA_THRESHOLD, [share[i + 1], share[i]], [ts[i + 1], ts[i]]))


def paper_rows(model: MotorModel, summaries: dict, constant: Analysis, adjust_25: Analysis, adjust_50: Analysis) -> list[Row]:
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    n_act = model.proto.dynamics.n_actuators
    rows = []
    c40 = _find(summaries, 40.0, CONSTANT_CASE_DP_PA, full)
    rows.append(Row("actuator force, constant 100 %, 40 rpm (mean magnitude)", 1859.6, abs(c40.mean_force_n), "N",
                    "§3.1 (model; experiment 1664.9 N)",
                    f"Δp = {CONSTANT_CASE_DP_PA / 1e6:.0f} MPa assumed; the holding force is the pistons' virtual work "
                    f"-Σ p·A·∂s/∂l14, and ∂s/∂l14 depends on the angles the paper does not give ({HOLDING_NOTE})"))
    rows.append(Row("force peaks per revolution, constant 100 %", 35, force_peaks_per_revolution(constant), "1", "§3.1",
                    f"{constant.speed_rpm:.0f} rpm, Δp = {constant.delta_p_pa / 1e6:.0f} MPa"))
    s = lambda *k: _find(summaries, *k)  # noqa: E731
    rows.append(Row("100→50 % at T_s 19 ms vs constant 100 %", 55.8, _growth(s(96.0, 33e6, full, half, 0.019), s(96.0, 33e6, full)),
                    "%", "§3.2, Fig 10(a), 96 rpm, 33 MPa", PEAK_NOTE))
    rows.append(Row("50→100 % at T_s 19 ms vs constant 50 %", 12.6, _growth(s(96.0, 33e6, half, full, 0.019), s(96.0, 33e6, half)),
                    "%", "§3.2, Fig 10(b), 96 rpm, 33 MPa",
                    "the holding force at 50 % exceeds every force of the way to 100 %, so the peak is the constant one"))
    rows.append(Row("T_s 50 → 19 ms (100→50 %)", 75.6, _growth(s(96.0, 33e6, full, half, 0.019), s(96.0, 33e6, full, half, 0.050)),
                    "%", "§5, 96 rpm, 33 MPa", PEAK_NOTE))
    for dp, paper in ((33e6, 33.33), (22e6, 47.1)):
        rows.append(Row(f"T_s 150 → 25 ms at 148 rpm, {dp / 1e6:.0f} MPa (100→50 %)", paper,
                        _growth(s(148.0, dp, full, half, 0.025), s(148.0, dp, full, half, 0.150)), "%", "§4", PEAK_NOTE))
    rows.append(Row("settling time below which inertia matters", 75.0,
                    1e3 * inertia_threshold_s(summaries, 96.0, 33e6, full, half), "ms", "§4, §5",
                    f"inertial force ≥ {INERTIA_THRESHOLD:.0%} of the constant 100 % peak (96 rpm, 33 MPa, 100→50 %)"))
    at25 = [v for k, v in summaries.items() if k.settling_time_s == 0.025]
    f_ext = max(v.max_extension_force_n for v in at25)
    f_ret = max(v.max_retraction_force_n for v in at25)
    a_cap = f_ext / (n_act * SIZING_PRESSURE_PA)
    a_rod = f_ret / (n_act * SIZING_PRESSURE_PA)
    per = f"per actuator ({n_act} share the force), every speed and Δp at T_s 25 ms"
    rows.append(Row("minimum cap area at T_s 25 ms, 13.79 MPa", 328, a_cap * 1e6, "mm²", "§3.2", per))
    rows.append(Row("minimum rod-side area at T_s 25 ms, 13.79 MPa", 299, a_rod * 1e6, "mm²", "§3.2", per))
    cap_15 = 1.5 * a_rod
    rows.append(Row("cap area with A_cap/A_rod = 1.5", 448, cap_15 * 1e6, "mm²", "§3.2",
                    "sized from the peak forces, so it inherits their differences"))
    for a, paper in ((adjust_25, 137.0), (adjust_50, None)):
        flow = n_act * cap_15 * np.max(a.l14_dot_m_s) * 60e3
        rows.append(Row(f"servo flow, 100→50 % at T_s {a.settling_time_s * 1e3:.0f} ms", paper, flow, "l/min",
                        "§3.2, Fig 12", f"{n_act} actuators of {cap_15 * 1e6:.0f} mm² cap area"))
    w = constant.window(constant.t_step_s)
    ratio = constant.shaft_torque_n_m[w].mean() / constant.ideal_torque_n_m[:, w].sum(axis=0).mean()
    rows.append(Row("computed / ideal torque (Eq 38), constant 100 %", None, ratio, "1", "§3.2: 'slightly smaller'",
                    "below 1 means the computed torque is smaller in magnitude"))
    return rows


def write_report(rows: list[Row], out: Path, meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    data = {"meta": meta, "rows": [dict(asdict(r), model=r.model if math.isfinite(r.model) else None,
                                        difference=r.difference, verdict=r.verdict) for r in rows]}
    (out / "paper.json").write_text(strict_json.dumps(data), encoding="utf-8")
    lines = [
        "# The paper's results beside the model's",
        "",
        f"Model: {meta['parameters']}, vdlm-hil {meta['version']}, {meta['cases']} cases in {meta['wall_time_s']:.1f} s.",
        "",
        "| result | paper | model | unit | difference | verdict | source | note |",
        "|---|---:|---:|---|---:|---|---|---|",
    ]
    for r in rows:
        paper = "—" if r.paper is None else f"{r.paper:g}"
        diff = "—" if r.difference is None else f"{100 * r.difference:+.1f} %"
        model = f"{r.model:.4g}" if math.isfinite(r.model) else "—"
        lines.append(f"| {r.result} | {paper} | {model} | {r.unit} | {diff} | {r.verdict} | {r.source} | {r.note} |")
    (out / "paper.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


def run_paper(out: Path, executor: cf.Executor | None = None, parameter_file=DEFAULT_PARAMETER_FILE,
              progress: bool = True) -> list[Row]:
    """The whole `vdlm-hil paper`: sweep, rows, report and figures."""
    from vdlm_hil.analysis.paper_figures import draw_figures

    start = time.perf_counter()
    model = MotorModel.load(parameter_file)
    cases = grid_cases(model)
    summaries = dict(zip(cases, run_sweep(cases, executor, parameter_file, progress, "paper grid")))
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    series = {
        "constant": analyse_case(model, Case(96.0, 33e6, full)),
        "fig9": analyse_case(model, Case(96.0, 33e6, full, half, 0.3)),
        **{f"dec{ts}": analyse_case(model, Case(96.0, 33e6, full, half, ts)) for ts in (0.019, 0.050, 0.150)},
        **{f"inc{ts}": analyse_case(model, Case(96.0, 33e6, half, full, ts)) for ts in (0.019, 0.050, 0.150)},
        "flow25": analyse_case(model, Case(96.0, 33e6, full, half, 0.025)),
        "flow50": analyse_case(model, Case(96.0, 33e6, full, half, 0.050)),
    }
    rows = paper_rows(model, summaries, series["constant"], series["flow25"], series["flow50"])
    draw_figures(out, series, summaries, model)
    meta = {"parameters": str(model.proto.source), "version": __version__, "cases": len(cases),
            "wall_time_s": time.perf_counter() - start}
    write_report(rows, out, meta)
    return rows
