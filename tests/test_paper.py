"""The paper's results, computed by the model: each row against the paper's value (typed in here from
the paper, not taken from vdlm_hil.analysis.paper), each model value pinned by a regression window.

One module fixture runs the whole `vdlm-hil paper` (the grid, the figures' series, the report).
"""

import json
import math

import numpy as np
import pytest

from plant.analysis import MotorModel
from vdlm_hil.analysis import paper
from vdlm_hil.analysis.sweep import Case, analyse_case

PAPER = {
    # key: (the paper's value, where it says so)
    "displacement_50": (50.0, "Table 1: l14 = 0.150 m at 50 %"),
    "holding_force_100": (-1859.6, "§3.1, signed as a retraction (the percentages' reading)"),
    "peaks_per_revolution": (35.0, "§3.1"),
    "dec19_vs_constant": (55.8, "§3.2"),
    "inc19_vs_constant": (12.6, "§3.2"),
    "dec50_to_19": (75.6, "§5"),
    "dec150_to_25_33": (33.33, "§4"),
    "dec150_to_25_22": (47.1, "§4"),
    "inertia_threshold": (75.0, "§4, §5"),
    "cap_area": (328.0, "§3.2"),
    "rod_area": (299.0, "§3.2"),
    "cap_area_15": (448.0, "§3.2"),
    "flow_25": (137.0, "§3.2, Fig 12"),
}
FITTED = {"displacement_50", "holding_force_100"}
WITHIN_10 = {"cap_area"}
"""The predicted rows this model gets within 10 % of the paper; the others miss (paper.md says why).
With the geometry inside the paper's sizing the cap area came within 10 % (−1.9 %); the force
peaks per revolution went out (70: two per force period, paper.md's row)."""
SIZED_EXTENSION_N = 2 * 328e-6 * 13.79e6
"""§3.2: the cap area and pressure the paper sizes the two actuators with, typed in from the paper."""
SIZED_RETRACTION_N = 2 * 299e-6 * 13.79e6


@pytest.fixture(scope="module")
def model():
    return MotorModel.load()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    rows = paper.run_paper(out, progress=False)
    return {r.key: r for r in rows}, out


def test_rows_obey_the_models_physics_and_arithmetic(report):
    """Independent checks of the rows: finite; force peaks a whole number of the 5 × 7 = 35 force
    periods per revolution (the modules are phase-shifted copies); the cap and rod-side areas within
    the paper's own sizing (the geometry's third target); 1.5 × A_rod and the flow of Eq 7's peak
    speed A·ω_n/e (Eq 10's 5.8339, typed in) redone here; a computed torque a little below the ideal."""
    rows, _ = report
    assert all(np.isfinite(r.model) for r in rows.values())
    assert rows["peaks_per_revolution"].model % 35 == 0
    assert rows["cap_area"].model <= 328.0 and rows["rod_area"].model <= 299.0
    assert rows["cap_area_15"].model == pytest.approx(1.5 * rows["rod_area"].model, rel=1e-12)
    v_peak = 0.029 * (5.8339 / 0.025) / math.e
    assert rows["flow_25"].model == pytest.approx(2 * rows["cap_area_15"].model * 1e-6 * v_peak * 60e3, rel=1e-3)
    assert 19.0 <= rows["inertia_threshold"].model <= 150.0


def test_fitted_rows_meet_the_paper_within_2_percent(report):
    rows, _ = report
    for key in FITTED:
        value, where = PAPER[key]
        assert rows[key].status == "fitted" and rows[key].paper == value
        assert abs(rows[key].model - value) <= 0.02 * abs(value), f"{key} ({where}): {rows[key].model:.4g}"
    assert {k for k, r in rows.items() if r.status == "fitted"} == FITTED  # at most three paper numbers


def test_predicted_rows_against_the_paper_at_10_percent(report):
    """The rows in WITHIN_10 are within 10 % of the paper's value; every other predicted row misses
    by more, and paper.md gives, for each, the computed forces behind it."""
    rows, out = report
    md = (out / "paper.md").read_text(encoding="utf-8")
    for key, (value, where) in PAPER.items():
        if key in FITTED:
            continue
        row = rows[key]
        assert row.status == "predicted" and row.paper == value, key
        miss = abs(row.model - value) / abs(value)
        if key in WITHIN_10:
            assert miss <= 0.10, f"{key} ({where}): {row.model:.4g} against {value}"
        else:
            assert miss > 0.10, f"{key} now within 10 %: move it to WITHIN_10"
            assert row.note and any(ch.isdigit() for ch in row.note), key
    assert "## What sets the misses" in md and "## Where the paper's numbers disagree" in md


def test_the_report_states_the_sizing_check(report):
    """paper.md's section on the sizing says every force at T_s >= 25 ms lies within it (the full
    check is the slow test below)."""
    _, out = report
    data = json.loads((out / "paper.json").read_text(encoding="utf-8"))
    assert "## The paper's actuator sizing" in (out / "paper.md").read_text(encoding="utf-8")
    assert "every force lies within the paper's sizing" in data["sizing_bounds"][0]


@pytest.mark.slow
def test_every_force_at_25_ms_and_slower_is_within_the_papers_sizing(model):
    """Issue 21's target, by the full model directly (`plant.analysis.analyse`, not the report): every
    move of the grid at 33 MPa (the larger pressure) and T_s 25–150 ms, both directions, every speed,
    from one lobe in (the pressures' start-up) to its end, needs no more extension than
    2 × 328 mm² × 13.79 MPa and no more retraction than 2 × 299 mm² × 13.79 MPa (typed in)."""
    from plant.analysis import analyse

    m = model.proto.motor
    worst_ext = worst_ret = 0.0
    for ts in (0.025, 0.050, 0.075, 0.100, 0.150):
        for speed in (40.0, 96.0, 148.0):
            for start, end in ((m.l14_full_m, m.l14_half_m), (m.l14_half_m, m.l14_full_m)):
                a = analyse(model, speed, 33e6, start, end, ts, forces_only=True)
                f = a.actuator_force_n[a.t_s >= a.t_step_s / 2]
                worst_ext, worst_ret = max(worst_ext, f.max()), max(worst_ret, -f.min())
    assert worst_ext <= SIZED_EXTENSION_N and worst_ret <= SIZED_RETRACTION_N, (worst_ext, worst_ret)


def test_report_is_signed_strict_json_and_states_its_convention(report):
    rows, out = report
    text = (out / "paper.json").read_text(encoding="utf-8")
    data = json.loads(text, parse_constant=lambda name: pytest.fail(f"non-strict JSON constant {name}"))
    assert "positive = extension" in data["sign_convention"]
    assert rows["holding_force_100"].model < 0  # a retraction at 100 %
    md = (out / "paper.md").read_text(encoding="utf-8")
    assert "positive = extension" in md
    for name in ("fig9.png", "fig10.png", "fig11.png", "fig12.png"):
        assert (out / name).stat().st_size > 1000


def test_inconsistency_arithmetic_uses_the_papers_numbers(report):
    """The section's arithmetic, redone here from the paper's numbers alone."""
    _, out = report
    md = (out / "paper.md").read_text(encoding="utf-8")
    assert f"{1.558 / 1.756:.3f}·P₀" in md  # +55.8 % and +75.6 % put the 50 ms peak below the constant one
    assert f"{2 * 328e-6 * 13.79e6 / 1e3:.2f} kN of extension" in md
    assert f"{(1859.6 - 1664.9) / 1859.6:.2%}" in md
    v_peak = 0.029 * (5.8339 / 0.025) / math.e  # Eq 7's peak speed, Eq 10's constant
    assert f"{2 * 448e-6 * v_peak * 60e3:.1f} l/min" in md


def test_computed_torque_is_slightly_below_ideal(report):
    rows, _ = report
    assert 0.95 < rows["torque_ratio"].model < 1.0


def test_faster_adjustments_need_more_inertial_force(model):
    """Paper Fig 11: faster adjustments need more force. The inertial force (with minus without
    inertia) scales with the reference motion's acceleration, 1/T_s²: the 19 ms and 50 ms values
    differ by (50/19)² = 6.9, within 30 % (the linkage's own cam-driven inertia and the changing lever
    arms make it no exact square law)."""
    from vdlm_hil.analysis.sweep import summarise

    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    inertial = {ts: summarise(c, analyse_case(model, c)).max_inertial_force_n
                for ts in (0.019, 0.050) for c in [Case(96.0, 33e6, full, half, ts)]}
    assert inertial[0.019] / inertial[0.050] == pytest.approx((50 / 19) ** 2, rel=0.3)


def test_adjustments_start_and_end_at_the_constant_forces(model):
    """Paper §4: the signals of every settling time match the constant-displacement forces at the
    beginning (within 2 % of the force range) and at the end of the adjustment (within 5 %, two lobes
    after the settling time: the cylinders the check valves emptied or refilled take a lobe or two to
    come back on their cycle). At the end the actuator still creeps outwards (Eq 7 only decays), so
    its force is the extending edge of the constant case's friction band, not the band's middle."""
    from plant.analysis import analyse

    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    lobe_s = 2 * np.pi / 7 / (148.0 * 2 * np.pi / 60)
    run = analyse(model, 148.0, 22e6, full, half, 0.025, duration_s=4 * lobe_s + 0.025)
    before = analyse_case(model, Case(148.0, 22e6, full))
    after = analyse_case(model, Case(148.0, 22e6, half))
    span = np.ptp(run.actuator_force_n)
    lobe = run.t_step_s / 2
    start = (run.t_s > lobe) & (run.t_s < run.t_step_s)
    assert np.max(np.abs(run.actuator_force_n[start] - before.actuator_force_n[: run.t_s.size][start])) < 0.02 * span
    end = run.t_s > run.t_s[-1] - lobe / 2
    n = min(after.t_s.size, run.t_s.size)
    end = end[:n]
    extending = after.actuator_force_n[:n] + after.actuator_band_n[:n]
    assert np.max(np.abs(run.actuator_force_n[:n][end] - extending[end])) < 0.05 * span


@pytest.mark.slow
def test_whole_paper_command_writes_its_report(tmp_path):
    rows = paper.run_paper(tmp_path, progress=False)
    data = json.loads((tmp_path / "paper.json").read_text(), parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert len(data["rows"]) == len(rows)
    for name in ("fig9.png", "fig10.png", "fig11.png", "fig12.png", "paper.md"):
        assert (tmp_path / name).stat().st_size > 1000
