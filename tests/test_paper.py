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
WITHIN_10 = {"peaks_per_revolution"}
"""The predicted rows this model gets within 10 % of the paper; the others miss (paper.md says why)."""
WINDOWS = {
    # key: (low, high) of the model's value: a change of the model outside these is a change to review.
    "displacement_50": (49.9, 50.3),
    "holding_force_100": (-1880.0, -1840.0),
    "peaks_per_revolution": (35, 35),
    "dec19_vs_constant": (800.0, 1000.0),
    "inc19_vs_constant": (-1.0, 1.0),
    "dec50_to_19": (-1.0, 2.0),
    "dec150_to_25_33": (-3.0, 1.0),
    "dec150_to_25_22": (-3.0, 1.0),
    "inertia_threshold": (105.0, 135.0),
    "cap_area": (1150.0, 1400.0),
    "rod_area": (130.0, 165.0),
    "cap_area_15": (195.0, 245.0),
    "flow_25": (58.0, 73.0),
    "flow_50": (29.0, 37.0),
    "torque_ratio": (0.985, 0.997),
}


@pytest.fixture(scope="module")
def model():
    return MotorModel.load()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    rows = paper.run_paper(out, progress=False)
    return {r.key: r for r in rows}, out


def test_every_row_is_pinned_by_its_window(report):
    rows, _ = report
    assert set(rows) == set(WINDOWS)
    for key, (low, high) in WINDOWS.items():
        assert low <= rows[key].model <= high, f"{key}: model {rows[key].model:.4g} outside [{low}, {high}]"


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
    beginning (within 2 % of the force range) and at the end of the adjustment (within 5 %: after a
    25 ms move the cylinders the check valves emptied or refilled are still off their cycle; measured 4.0 %)."""
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    run = analyse_case(model, Case(148.0, 22e6, full, half, 0.025))
    before = analyse_case(model, Case(148.0, 22e6, full))
    after = analyse_case(model, Case(148.0, 22e6, half))
    span = np.ptp(run.actuator_force_n)
    lobe = run.t_step_s / 2
    start = (run.t_s > lobe) & (run.t_s < run.t_step_s)
    assert np.max(np.abs(run.actuator_force_n[start] - before.actuator_force_n[: run.t_s.size][start])) < 0.02 * span
    end = run.t_s > run.t_s[-1] - lobe / 2
    n = min(after.t_s.size, run.t_s.size)
    end = end[:n]
    assert np.max(np.abs(run.actuator_force_n[:n][end] - after.actuator_force_n[:n][end])) < 0.05 * span


@pytest.mark.slow
def test_whole_paper_command_writes_its_report(tmp_path):
    rows = paper.run_paper(tmp_path, progress=False)
    data = json.loads((tmp_path / "paper.json").read_text(), parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert len(data["rows"]) == len(rows)
    for name in ("fig9.png", "fig10.png", "fig11.png", "fig12.png", "paper.md"):
        assert (tmp_path / name).stat().st_size > 1000
