"""`vdlm-hil paper`: the paper's results beside the model's, and the analogues of its Figs 9–12.

Every number of the table and of its notes is computed here from the model; the paper's values are
quoted with where they come from. Forces are signed: positive = extension (the paper's Fig 9
convention), the total of both actuators. Rows are "fitted" (a paper number the geometry was
identified against, `plant.geometry_design`; at most three) or "predicted" (the real test).
Writes `paper.md`, `paper.json` and `fig9.png` … `fig12.png`.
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
from plant.geometry_design import (GRID_PRESSURES_PA, GRID_SETTLING_TIMES_S, GRID_SPEEDS_RPM, HOLDING_TARGET,
                                   SIZED_EXTENSION_N, SIZED_RETRACTION_N, SIZING_PRESSURE_PA, SIZING_SETTLING_TIME_S)
from plant.parameters import DEFAULT_PARAMETER_FILE
from plant.reference_motion import natural_frequency
from vdlm_hil import __version__, strict_json
from vdlm_hil.analysis.sweep import Case, Summary, run_sweep

SPEEDS_RPM = GRID_SPEEDS_RPM
PRESSURES_PA = GRID_PRESSURES_PA
SETTLING_TIMES_S = GRID_SETTLING_TIMES_S
CONSTANT_CASE_DP_PA = HOLDING_TARGET.delta_p_pa
"""Δp of the constant-displacement row (40 rpm, 100 %): the paper does not state Fig 8's; 22 MPa is
assumed, for the reasons `plant.geometry_design.HoldingTarget` gives."""
INERTIA_THRESHOLD = 0.10
"""Inertia "matters" once the inertial force reaches this fraction of the constant-displacement peak."""
TOLERANCE = {"fitted": 0.02, "predicted": 0.10}
"""Relative difference a row must stay within: fitted rows 2 %, predicted rows 10 % (the paper's own
model-to-experiment difference, 10.47 %, rounded)."""
EXPERIMENT_FORCE_N = 1664.9
"""§3.1: the measured holding force at 100 %, 40 rpm (unsigned in the paper)."""


@dataclass(frozen=True)
class Row:
    """One result of the paper beside the model's value."""

    key: str
    result: str
    paper: float | None
    model: float
    unit: str
    source: str
    status: str = "predicted"
    note: str = ""

    @property
    def difference(self) -> float | None:
        if self.paper is None or self.paper == 0 or not math.isfinite(self.model):
            return None
        return (self.model - self.paper) / abs(self.paper)

    @property
    def tolerance(self) -> float | None:
        return None if self.paper is None else TOLERANCE[self.status]

    @property
    def verdict(self) -> str:
        d = self.difference
        if self.paper is None:
            return "no paper value"
        if d is None:
            return "not reached"
        return f"within {self.tolerance:.0%}" if abs(d) <= self.tolerance else f"misses {self.tolerance:.0%}"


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


def series_cases(model: MotorModel) -> dict[str, Case]:
    """The cases whose whole time series the rows and figures need, by name."""
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    return {
        "constant": Case(96.0, 33e6, full),
        "fig9": Case(96.0, 33e6, full, half, 0.3),
        **{f"dec{ts}": Case(96.0, 33e6, full, half, ts) for ts in (0.019, 0.050, 0.150)},
        **{f"inc{ts}": Case(96.0, 33e6, half, full, ts) for ts in (0.019, 0.050, 0.150)},
        "flow25": Case(96.0, 33e6, full, half, 0.025),
        "flow50": Case(96.0, 33e6, full, half, 0.050),
    }


def _growth(a: Summary, b: Summary) -> float:
    """Percent by which a's peak force magnitude exceeds b's."""
    return 100.0 * (a.max_abs_force_n / b.max_abs_force_n - 1.0)


def _kn(force_n: float) -> str:
    return f"{force_n / 1e3:+.2f} kN"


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
    base = summaries[Case(speed, dp, full)].max_abs_force_n
    share = np.array([summaries[Case(speed, dp, full, half, t)].max_inertial_force_n / base for t in ts])
    above = share >= INERTIA_THRESHOLD
    if above.all():
        return float(ts[-1])
    if not above.any():
        return float("nan")
    i = int(np.argmin(above)) - 1  # last settling time above the threshold, then interpolate to the next
    return float(np.interp(INERTIA_THRESHOLD, [share[i + 1], share[i]], [ts[i + 1], ts[i]]))


def _peak_note(run: Summary, base: Summary, base_name: str) -> str:
    return (f"peak |F| {run.max_abs_force_n / 1e3:.2f} kN (extension {run.max_extension_force_n / 1e3:.2f}, retraction "
            f"{run.max_retraction_force_n / 1e3:.2f}; inertial part up to {run.max_inertial_force_n / 1e3:.2f} kN) against "
            f"{base.max_abs_force_n / 1e3:.2f} kN {base_name}")


def paper_rows(model: MotorModel, summaries: dict, constant: Analysis, adjust_25: Analysis, adjust_50: Analysis) -> list[Row]:
    """The table: every paper result the model can compute, signed, with computed notes."""
    m = model.proto.motor
    full, half = m.l14_full_m, m.l14_half_m
    n_act = model.proto.dynamics.n_actuators
    s = lambda *k: summaries[Case(*k)]  # noqa: E731
    rows = []
    rows.append(Row("displacement_50", f"displacement at l14 = {half * 1e3:.0f} mm", 50.0,
                    100.0 * float(model.kin.fractional_displacement(half)[0]), "%", "Table 1", "fitted",
                    f"stroke {float(model.kin.stroke(half)[0]) * 1e3:.4f} mm of {m.stroke_max_m * 1e3:.0f} mm"))
    c40 = s(40.0, CONSTANT_CASE_DP_PA, full)
    rows.append(Row("holding_force_100", "actuator force, constant 100 %, 40 rpm (mean, signed)", HOLDING_TARGET.force_n,
                    c40.mean_force_n, "N", "§3.1 (model; experiment 1664.9 N)", "fitted",
                    f"Δp = {CONSTANT_CASE_DP_PA / 1e6:.0f} MPa assumed; a retraction (sign from the paper's percentages); "
                    f"peak |F| {c40.max_abs_force_n:.0f} N; the experiment's {EXPERIMENT_FORCE_N:g} N is "
                    f"{100 * (EXPERIMENT_FORCE_N / abs(c40.mean_force_n) - 1):+.1f} % of the model's magnitude (paper: −10.47 %)"))
    rows.append(Row("peaks_per_revolution", "force peaks per revolution, constant 100 %", 35, force_peaks_per_revolution(constant),
                    "1", "§3.1", note=f"{constant.speed_rpm:.0f} rpm, Δp = {constant.delta_p_pa / 1e6:.0f} MPa; "
                    f"{m.n_pistons} pistons × {m.n_lobes} lobes = {m.n_pistons * m.n_lobes}"))
    dec19, c100, c50 = s(96.0, 33e6, full, half, 0.019), s(96.0, 33e6, full), s(96.0, 33e6, half)
    rows.append(Row("dec19_vs_constant", "100→50 % at T_s 19 ms vs constant 100 %", 55.8, _growth(dec19, c100), "%",
                    "§3.2, Fig 10(a), 96 rpm, 33 MPa", note=_peak_note(dec19, c100, "at constant 100 %") +
                    f"; constant 50 %: {_kn(c50.mean_force_n)} mean"))
    inc19 = s(96.0, 33e6, half, full, 0.019)
    rows.append(Row("inc19_vs_constant", "50→100 % at T_s 19 ms vs constant 50 %", 12.6, _growth(inc19, c50), "%",
                    "§3.2, Fig 10(b), 96 rpm, 33 MPa", note=_peak_note(inc19, c50, "at constant 50 %")))
    dec50 = s(96.0, 33e6, full, half, 0.050)
    rows.append(Row("dec50_to_19", "T_s 50 → 19 ms (100→50 %)", 75.6, _growth(dec19, dec50), "%", "§5, 96 rpm, 33 MPa",
                    note=_peak_note(dec19, dec50, "at T_s 50 ms")))
    for dp, paper in ((33e6, 33.33), (22e6, 47.1)):
        fast, slow = s(148.0, dp, full, half, 0.025), s(148.0, dp, full, half, 0.150)
        rows.append(Row(f"dec150_to_25_{dp / 1e6:.0f}", f"T_s 150 → 25 ms at 148 rpm, {dp / 1e6:.0f} MPa (100→50 %)", paper,
                        _growth(fast, slow), "%", "§4", note=_peak_note(fast, slow, "at T_s 150 ms")))
    threshold = inertia_threshold_s(summaries, 96.0, 33e6, full, half)
    share75 = s(96.0, 33e6, full, half, 0.075).max_inertial_force_n / c100.max_abs_force_n
    rows.append(Row("inertia_threshold", "settling time below which inertia matters", 75.0, 1e3 * threshold, "ms", "§4, §5",
                    note=f"inertial force ≥ {INERTIA_THRESHOLD:.0%} of the constant 100 % peak (96 rpm, 33 MPa, 100→50 %); "
                    f"at 75 ms it is {share75:.1%}"))
    at25 = {k: v for k, v in summaries.items() if k.settling_time_s == 0.025}
    ext_case = max(at25, key=lambda k: at25[k].max_extension_force_n)
    ret_case = max(at25, key=lambda k: at25[k].max_retraction_force_n)
    f_ext, f_ret = at25[ext_case].max_extension_force_n, at25[ret_case].max_retraction_force_n
    a_cap = f_ext / (n_act * SIZING_PRESSURE_PA)
    a_rod = f_ret / (n_act * SIZING_PRESSURE_PA)
    rows.append(Row("cap_area", "minimum cap area at T_s 25 ms, 13.79 MPa", 328, a_cap * 1e6, "mm²", "§3.2",
                    note=f"largest extension {f_ext / 1e3:.2f} kN ({_case_name(ext_case, full)}) / ({n_act} × 13.79 MPa)"))
    rows.append(Row("rod_area", "minimum rod-side area at T_s 25 ms, 13.79 MPa", 299, a_rod * 1e6, "mm²", "§3.2",
                    note=f"largest retraction {f_ret / 1e3:.2f} kN ({_case_name(ret_case, full)}) / ({n_act} × 13.79 MPa)"))
    cap_15 = 1.5 * a_rod
    rows.append(Row("cap_area_15", "cap area with A_cap/A_rod = 1.5", 448, cap_15 * 1e6, "mm²", "§3.2",
                    note=f"1.5 × the rod-side area {a_rod * 1e6:.1f} mm²"))
    for key, a, paper in (("flow_25", adjust_25, 137.0), ("flow_50", adjust_50, None)):
        flow = n_act * cap_15 * np.max(a.l14_dot_m_s) * 60e3
        rows.append(Row(key, f"servo flow, 100→50 % at T_s {a.settling_time_s * 1e3:.0f} ms", paper, flow, "l/min",
                        "§3.2, Fig 12", note=f"{n_act} actuators of {cap_15 * 1e6:.0f} mm² at the peak speed "
                        f"{np.max(a.l14_dot_m_s):.3f} m/s of Eq 7"))
    w = constant.window(constant.t_step_s)
    ratio = constant.shaft_torque_n_m[w].mean() / constant.ideal_torque_n_m[:, w].sum(axis=0).mean()
    rows.append(Row("torque_ratio", "computed / ideal torque (Eq 38), constant 100 %", None, ratio, "1",
                    "§3.2: 'slightly smaller'", note="below 1 means the computed torque is smaller in magnitude"))
    return rows


def _case_name(case: Case, full: float) -> str:
    direction = "100→50 %" if case.l14_start_m == full else "50→100 %"
    return f"{case.speed_rpm:.0f} rpm, {case.delta_p_pa / 1e6:.0f} MPa, {direction}"


def inconsistencies(model: MotorModel, summaries: dict) -> list[str]:
    """Where the paper's own numbers disagree with each other (or agree), with the arithmetic; the
    model supplies only the inertial force it takes for a 19 ms move."""
    m = model.proto.motor
    full, half = m.l14_full_m, m.l14_half_m
    inertial = summaries[Case(96.0, 33e6, half, full, 0.019)].max_inertial_force_n
    f50 = inertial / 0.126
    d = model.proto.dynamics
    rods_kg = d.n_actuators * (1.0 - d.barrel_mass_fraction) * model.proto.inertia.m14_kg
    a0 = (half - full) * natural_frequency(0.019, model.proto.cam.tolerance_fraction) ** 2
    ratio = 1.558 / 1.756
    wn = natural_frequency(0.025, model.proto.cam.tolerance_fraction)
    v_peak = (half - full) * wn * math.exp(-1.0)
    flow = 2 * 448e-6 * v_peak * 60e3
    return [
        f"**+12.6 % (50→100 % at 19 ms) against the cap sizing.** A 19 ms move from 50 % starts with Eq 7's "
        f"acceleration A·ω_n² = {a0:.0f} m/s²; the actuators' rods alone ({rods_kg:.2f} kg) need {rods_kg * a0 / 1e3:.2f} kN "
        f"for it (this model's whole inertial force: {inertial / 1e3:.2f} kN at 96 rpm, 33 MPa). If that adds to the "
        f"holding force at the peak, as the paper's Fig 10 shows, +12.6 % needs a constant 50 % peak of "
        f"{rods_kg * a0 / 1e3:.2f} / 0.126 = {rods_kg * a0 / 0.126 / 1e3:.1f} kN at least ({f50 / 1e3:.0f} kN with the "
        f"model's inertia); the paper's own sizing at T_s 25 ms allows at most 2 × 328 mm² × 13.79 MPa = "
        f"{SIZED_EXTENSION_N / 1e3:.2f} kN of extension and 2 × 299 mm² × 13.79 MPa = {SIZED_RETRACTION_N / 1e3:.2f} kN of retraction.",
        f"**+55.8 % against +75.6 %.** With P₀ the constant 100 % peak, the 19 ms peak is 1.558·P₀ (§3.2) and 1.756 × "
        f"the 50 ms peak (§5), so the 50 ms peak would be 1.558 / 1.756 = {ratio:.3f}·P₀, below P₀; but a 50 ms move "
        f"starts at constant 100 % and its peak is at least P₀.",
        f"**448 mm² and 137 l/min (consistent).** 1.5 × 299 mm² = {1.5 * 299:.1f} mm². Eq 7's peak speed for "
        f"{(half - full) * 1e3:.0f} mm at T_s 25 ms is A·ω_n/e = {(half - full) * 1e3:.0f} mm × {wn:.1f} rad/s / e = "
        f"{v_peak:.3f} m/s; 2 × 448 mm² at that speed is {flow:.1f} l/min ({100 * (flow / 137 - 1):+.1f} % of 137).",
        f"**10.5 % and 10.47 % (consistent).** (1859.6 − 1664.9) / 1859.6 = {(1859.6 - 1664.9) / 1859.6:.2%}.",
        _sign_note(summaries, full, half, wn),
    ]


def miss_reasons(model: MotorModel, summaries: dict) -> list[str]:
    """What sets the predicted rows' misses, in the model's own numbers: the holding forces at 100 %
    and 50 %, the force between them that every move sweeps through, and the inertia of a fast move."""
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    lines = []
    for dp in PRESSURES_PA:
        c100, c50 = summaries[Case(96.0, dp, full)], summaries[Case(96.0, dp, half)]
        lines.append(f"At 96 rpm, {dp / 1e6:.0f} MPa the model holds 100 % with {_kn(c100.mean_force_n)} (peak |F| "
                     f"{c100.max_abs_force_n / 1e3:.2f} kN) and 50 % with {_kn(c50.mean_force_n)} (peak |F| "
                     f"{c50.max_abs_force_n / 1e3:.2f} kN): {c50.max_abs_force_n / c100.max_abs_force_n:.1f} × the 100 % peak.")
    c100, c50 = summaries[Case(96.0, 33e6, full)], summaries[Case(96.0, 33e6, half)]
    slow, fast = summaries[Case(96.0, 33e6, full, half, 0.150)], summaries[Case(96.0, 33e6, full, half, 0.019)]
    bound = 1.558 * c100.max_abs_force_n
    lines.append(f"A 100 → 50 % move passes through every displacement between, so its peak is at least the largest "
                 f"holding force on the way: at T_s 150 ms (96 rpm, 33 MPa) it peaks at {slow.max_abs_force_n / 1e3:.2f} kN, "
                 f"{_growth(slow, c100):+.0f} % against constant 100 %; a 19 ms move adds the inertia of its start (at the "
                 f"100 % force) and peaks at {fast.max_abs_force_n / 1e3:.2f} kN. So the percentages between two settling times "
                 f"stay near {_growth(summaries[Case(96.0, 33e6, full, half, 0.050)], slow):+.0f} % (50 against 150 ms) where the "
                 f"paper's grow by tens of per cent. The paper's +55.8 % bounds its own peaks by 1.558 × the 100 % peak, "
                 f"{bound / 1e3:.2f} kN at this model's 100 % peak: this geometry's constant 50 % peak "
                 f"({c50.max_abs_force_n / 1e3:.2f} kN) is " + ("within" if c50.max_abs_force_n <= bound else "beyond")
                 + " it, its slow move's " + ("within" if slow.max_abs_force_n <= bound else "beyond") + " it.")
    at25 = {k: v for k, v in summaries.items() if k.settling_time_s == SIZING_SETTLING_TIME_S}
    ext = max(at25, key=lambda k: at25[k].max_extension_force_n)
    ret = max(at25, key=lambda k: at25[k].max_retraction_force_n)
    lines.append(f"The sizing rows take the largest forces of all T_s 25 ms cases (extension: {_case_name(ext, full)}; "
                 f"retraction: {_case_name(ret, full)}); the flow rows follow the rod-side area (1.5 × A_rod) and Eq 7's speed.")
    dec, inc = summaries[Case(96.0, 33e6, full, half, 0.019)], summaries[Case(96.0, 33e6, half, full, 0.019)]
    lines.append(f"The paper finds the dynamic forces larger when the displacement is decreased; the model's inertial force "
                 f"at T_s 19 ms (96 rpm, 33 MPa) is {dec.max_inertial_force_n / 1e3:.2f} kN decreasing and "
                 f"{inc.max_inertial_force_n / 1e3:.2f} kN increasing; the constant 50 % force at 148 rpm, 33 MPa peaks at "
                 f"{summaries[Case(148.0, 33e6, half)].max_abs_force_n / 1e3:.2f} kN.")
    return lines


def _sign_note(summaries: dict, full: float, half: float, wn: float) -> str:
    """What constant 100 % peak the §4 percentages imply under each sign of the holding force: the
    25 ms peak adds the model's inertial lobe of the same sign to it, P·(1 + x) = P + lobe."""
    parts = []
    for dp, growth in ((33e6, 0.3333), (22e6, 0.471)):
        run = summaries[Case(148.0, dp, full, half, 0.025)]
        parts.append(f"+{growth:.2%} at {dp / 1e6:.0f} MPa: {run.max_inertial_extension_n / growth / 1e3:.1f} kN if extension, "
                     f"{run.max_inertial_retraction_n / growth / 1e3:.2f} kN if retraction")
    return ("**The sign of the holding force.** The paper prints 1859.6 N unsigned; its Fig 9 convention is extension "
            "positive. At 148 rpm and T_s 25 ms the model's inertial force has an extension lobe and a retraction lobe; "
            "a 150 → 25 ms increase x puts the constant peak at P = lobe / x: " + "; ".join(parts) +
            f". Only the retraction reading is near 1.86 kN and inside the 2 × 328 mm² × 13.79 MPa = "
            f"{SIZED_EXTENSION_N / 1e3:.2f} kN of the cap sizing: the table takes it as a retraction. "
            f"(Eq 7's acceleration at the start of a 25 ms step: {(half - full) * wn ** 2:.0f} m/s².)")


@dataclass(frozen=True)
class SizingBounds:
    """Every force of the grid at T_s >= 25 ms (moves and the constant cases) against the paper's
    sizing (§3.2): 2 × 328 mm² and 2 × 299 mm² at 13.79 MPa."""

    extension_n: float
    extension_case: str
    retraction_n: float
    retraction_case: str
    exceeding: tuple[str, ...]
    """One line per case beyond a bound, with by how much."""

    @property
    def met(self) -> bool:
        return not self.exceeding


def sizing_bounds(summaries: dict, full: float) -> SizingBounds:
    """The largest extension and retraction of every case at T_s >= 25 ms (and at constant
    displacement), and the cases beyond the sizing's bounds."""
    cases = [c for c in summaries if c.settling_time_s is None or c.settling_time_s >= SIZING_SETTLING_TIME_S - 1e-12]
    ext = max(cases, key=lambda c: summaries[c].max_extension_force_n)
    ret = max(cases, key=lambda c: summaries[c].max_retraction_force_n)
    beyond = []
    for c in cases:
        e, r = summaries[c].max_extension_force_n, summaries[c].max_retraction_force_n
        if e > SIZED_EXTENSION_N:
            beyond.append(f"{_grid_case_name(c, full)}: extension {e / 1e3:.2f} kN, {(e - SIZED_EXTENSION_N) / 1e3:.2f} kN beyond")
        if r > SIZED_RETRACTION_N:
            beyond.append(f"{_grid_case_name(c, full)}: retraction {r / 1e3:.2f} kN, {(r - SIZED_RETRACTION_N) / 1e3:.2f} kN beyond")
    return SizingBounds(summaries[ext].max_extension_force_n, _grid_case_name(ext, full),
                        summaries[ret].max_retraction_force_n, _grid_case_name(ret, full), tuple(beyond))


def _grid_case_name(case: Case, full: float) -> str:
    if case.settling_time_s is None:
        return f"{case.speed_rpm:.0f} rpm, {case.delta_p_pa / 1e6:.0f} MPa, constant {'100' if case.l14_start_m == full else '50'} %"
    return f"{_case_name(case, full)}, T_s {case.settling_time_s * 1e3:.0f} ms"


def sizing_lines(bounds: SizingBounds, cases: int) -> list[str]:
    head = (f"Over the {cases} cases at T_s ≥ {SIZING_SETTLING_TIME_S * 1e3:.0f} ms (both directions, every speed and Δp, "
            f"and the constant displacements) the largest extension is {bounds.extension_n / 1e3:.2f} kN "
            f"({bounds.extension_case}) against the sizing's {SIZED_EXTENSION_N / 1e3:.2f} kN (2 × 328 mm² × 13.79 MPa), "
            f"the largest retraction {bounds.retraction_n / 1e3:.2f} kN ({bounds.retraction_case}) against "
            f"{SIZED_RETRACTION_N / 1e3:.2f} kN (2 × 299 mm² × 13.79 MPa): ")
    if bounds.met:
        return [head + "every force lies within the paper's sizing."]
    return [head + f"{len(bounds.exceeding)} beyond it:"] + list(bounds.exceeding)


def write_report(rows: list[Row], out: Path, meta: dict, notes: list[str], reasons: list[str],
                 sizing: list[str] = ()) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows_json = [dict(asdict(r), model=r.model if math.isfinite(r.model) else None, difference=r.difference,
                      tolerance=r.tolerance, verdict=r.verdict) for r in rows]
    data = {"meta": meta, "sign_convention": SIGN_CONVENTION, "rows": rows_json, "inconsistencies": notes,
            "miss_reasons": reasons, "sizing_bounds": list(sizing)}
    (out / "paper.json").write_text(strict_json.dumps(data), encoding="utf-8")
    predicted = [r for r in rows if r.status == "predicted" and r.paper is not None]
    within = sum(1 for r in predicted if r.verdict.startswith("within"))
    lines = [
        "# The paper's results beside the model's",
        "",
        f"Model: {meta['parameters']}, vdlm-hil {meta['version']}, {meta['cases']} cases in {meta['wall_time_s']:.1f} s.",
        "",
        f"Sign convention: {SIGN_CONVENTION}",
        "",
        f"Fitted rows are paper numbers the geometry was identified against (`vdlm-hil mechanism --choose-geometry`); "
        f"predicted rows are the test: {within} of {len(predicted)} within {TOLERANCE['predicted']:.0%}.",
        "",
        "| result | paper | model | unit | difference | status | verdict | source | note |",
        "|---|---:|---:|---|---:|---|---|---|---|",
    ]
    for r in rows:
        paper = "—" if r.paper is None else f"{r.paper:g}"
        diff = "—" if r.difference is None else f"{100 * r.difference:+.1f} %"
        model = f"{r.model:.4g}" if math.isfinite(r.model) else "—"
        lines.append(f"| {r.result} | {paper} | {model} | {r.unit} | {diff} | {r.status} | {r.verdict} | {r.source} | {r.note} |")
    lines += ["", "## The paper's actuator sizing", ""] + [f"- {n}" for n in sizing]
    lines += ["", "## Where the paper's numbers disagree with each other", ""] + [f"- {n}" for n in notes]
    lines += ["", "## What sets the misses", ""] + [f"- {n}" for n in reasons]
    (out / "paper.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


SIGN_CONVENTION = ("forces are the total of both actuators, positive = extension (the paper's Fig 9); percentages "
                   "compare peak magnitudes |F|.")


def run_paper(out: Path, executor: cf.Executor | None = None, parameter_file=DEFAULT_PARAMETER_FILE,
              progress: bool = True) -> list[Row]:
    """The whole `vdlm-hil paper`: sweep (the figures' series on the same executor), rows, report, figures."""
    from vdlm_hil.analysis.paper_figures import draw_figures

    start = time.perf_counter()
    model = MotorModel.load(parameter_file)
    cases = grid_cases(model)
    named = series_cases(model)
    summaries_list, analyses = run_sweep(cases, executor, parameter_file, progress, "paper grid", list(named.values()))
    summaries = dict(zip(cases, summaries_list))
    series = {name: analyses[case] for name, case in named.items()}
    rows = paper_rows(model, summaries, series["constant"], series["flow25"], series["flow50"])
    draw_figures(out, series, summaries, model)
    meta = {"parameters": str(model.proto.source), "version": __version__, "cases": len(cases),
            "wall_time_s": time.perf_counter() - start}
    bounds = sizing_bounds(summaries, model.proto.motor.l14_full_m)
    cases_25 = sum(1 for c in summaries if c.settling_time_s is None or c.settling_time_s >= SIZING_SETTLING_TIME_S - 1e-12)
    write_report(rows, out, meta, inconsistencies(model, summaries), miss_reasons(model, summaries),
                 sizing_lines(bounds, cases_25))
    return rows
