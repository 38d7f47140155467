"""The paper's results, computed by the model on a reduced grid, within the bands the table reports.

The fast test uses only the cases its rows need at one speed; `-m slow` runs the whole command.
"""

import json

import numpy as np
import pytest

from plant.analysis import MotorModel
from vdlm_hil.analysis import paper
from vdlm_hil.analysis.sweep import Case, analyse_case, run_sweep


@pytest.fixture(scope="module")
def model():
    return MotorModel.load()


@pytest.fixture(scope="module")
def reduced(model):
    """Every case of the grid at 96 and 148 rpm (the rows' speeds), plus the 40 rpm constant."""
    cases = [c for c in paper.grid_cases(model) if c.speed_rpm in (96.0, 148.0) or c.settling_time_s is None]
    summaries = dict(zip(cases, run_sweep(cases, progress=False)))
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    constant = analyse_case(model, Case(96.0, 33e6, full))
    adjust_25 = analyse_case(model, Case(96.0, 33e6, full, half, 0.025))
    adjust_50 = analyse_case(model, Case(96.0, 33e6, full, half, 0.050))
    rows = paper.paper_rows(model, summaries, constant, adjust_25, adjust_50)
    return rows, summaries


def test_the_tables_verdicts_are_computed(reduced):
    """A row called within 10 % is within 10 %; a row that misses says why in its note."""
    rows, _ = reduced
    for row in rows:
        if row.verdict == "within 10 %":
            assert abs(row.difference) <= 0.10
        elif row.paper is not None:
            assert row.note, f"{row.result} misses without a reason"


def test_35_force_peaks_per_revolution(reduced):
    peaks = next(r for r in reduced[0] if r.result.startswith("force peaks"))
    assert peaks.model == 35


def test_computed_torque_is_slightly_below_ideal(reduced):
    ratio = next(r for r in reduced[0] if r.result.startswith("computed / ideal")).model
    assert 0.95 < ratio < 1.0


def test_faster_adjustments_need_more_force_and_inertia(model, reduced):
    """Paper Fig 11: smaller settling times increase the actuation forces. The inertial force
    (with minus without inertia) scales with the reference motion's acceleration, 1/T_s²: the
    19 ms and 50 ms values differ by (50/19)² = 6.9, within 30 % (the linkage's own cam-driven
    inertia and the changing lever arms make it no exact square law)."""
    _, summaries = reduced
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    peaks = [summaries[Case(96.0, 33e6, full, half, ts)].max_abs_force_n for ts in paper.SETTLING_TIMES_S]
    assert all(a > b for a, b in zip(peaks, peaks[1:]))
    inertial = {ts: summaries[Case(96.0, 33e6, full, half, ts)].max_inertial_force_n for ts in (0.019, 0.050)}
    assert inertial[0.019] / inertial[0.050] == pytest.approx((50 / 19) ** 2, rel=0.3)


def test_adjustments_start_and_end_at_the_constant_forces(model):
    """Paper §4: the signals of every settling time match the constant-displacement forces at the
    beginning and at the end of the adjustment (within 2 % of the force range: the pressures' history
    differs a little after a fast adjustment)."""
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
    assert np.max(np.abs(run.actuator_force_n[:n][end] - after.actuator_force_n[:n][end])) < 0.02 * span


@pytest.mark.slow
def test_whole_paper_command_writes_its_report(tmp_path):
    rows = paper.run_paper(tmp_path, progress=False)
    data = json.loads((tmp_path / "paper.json").read_text(), parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert len(data["rows"]) == len(rows)
    for name in ("fig9.png", "fig10.png", "fig11.png", "fig12.png", "paper.md"):
        assert (tmp_path / name).stat().st_size > 1000
