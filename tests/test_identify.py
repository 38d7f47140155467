"""`vdlm-hil identify` and the identification campaign.

Fast: the cheap evaluations against the full model path (`plant.analysis.analyse`, Eq 12 for five
cylinders over two lobes), the folding of the targets' regression onto the model's grids, the
parameter file rewritten with its comments, bad input as one line, and the campaign's margins
against the actuators' capacity computed from the model in use (no number of today's geometry).

Slow: the hidden truth (a parameter file changed within stated ranges runs `identification` and the
default campaign on the simulated rig; `identify` from the shipped file recovers it; the held-out
default run compares PASS against the fitted file and FAIL against the shipped one), too little data
(holds at 100 % only: the geometry is reported as not identifiable and left alone).
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from plant.analysis import MotorModel, analyse
from plant.cylinder_pressure import integrate_pressures
from plant.geometry_design import actuator_force_limits_n
from plant.kinematics import MotorKinematics
from plant.parameters import DEFAULT_PARAMETER_FILE, load_prototype
from vdlm_hil.cli import main
from vdlm_hil.identify.model import HoldCondition, kinematics, predict_holds

PROTO = load_prototype()


@pytest.fixture(scope="module")
def kin():
    return kinematics(PROTO)


# ---------------------------------------------------------------------------------- the cheap evaluations
@pytest.mark.parametrize("l14, rpm, dp", [(0.121, 40.0, 22e6), (0.135, 96.0, 5e6), (0.147, 40.0, 4e6)])
def test_a_holds_force_is_the_full_models(kin, l14, rpm, dp):
    """The hold's batched balance over one force period, pressures from one cylinder's cycle, against
    `plant.analysis.analyse` (all five cylinders integrated in time, the balances at 20 kHz over a
    revolution): the mean mid-band force within 0.5 % or 5 N (a tenth of a hold target's 1σ, ~30-80 N;
    0.49 % measured at 100 %, 22 MPa, where this geometry's force has two sharp maxima per period that
    48 samples and the 1° pressure grid resolve to ~9 N)."""
    full = analyse(MotorModel.load(DEFAULT_PARAMETER_FILE), rpm, dp, l14)
    mean = float(np.mean(full.actuator_force_n[full.window(full.t_step_s)]))
    pred = predict_holds(kin, [HoldCondition(l14, rpm, dp)])[0]
    assert pred.force_n == pytest.approx(mean, rel=5e-3, abs=5.0)
    assert pred.peak_extension_n >= pred.force_n + pred.band_n * 0.99 >= pred.peak_retraction_n


def test_a_holds_pressure_cycle_is_eq12_for_five_cylinders(kin):
    """One cylinder from mid power stroke over a cycle against the five cylinders from the ideal start
    over two lobes at a 10 µs step (the second lobe), in the targets' 5° bins of stroke phase: within
    0.1 MPa (the cylinder transducer's 1σ; on single samples the steepest edges differ by ~0.5 MPa,
    a fraction of a degree of timing), 60 kPa rms."""
    l14, rpm, dp = 0.135, 40.0, 10e6
    omega = -rpm * 2 * math.pi / 60
    lobe_s = 2 * math.pi / 7 / abs(omega)
    t = np.arange(1441) / 720 * lobe_s
    cam = omega * t
    ref_kin = MotorKinematics(PROTO)
    st = ref_kin.solve(cam, l14, 0.0, 0.0, omega)
    ref = integrate_pressures(PROTO, t, st.linkage.s, st.linkage.s_dot, cam, -1, 2e6 + dp, 2e6, max_step_s=1e-5)
    keep = slice(720, 1440)
    phase = np.mod(-7 * cam[keep], 2 * math.pi)
    pred = predict_holds(kin, [HoldCondition(l14, rpm, dp)])[0]
    mine = np.interp(phase, pred.phase_rad, pred.pressure_pa, period=2 * math.pi)
    bins = (phase / (2 * math.pi / 72)).astype(int)
    diff = np.array([np.mean(mine[bins == b] - ref.pressure_pa[0, keep][bins == b]) for b in range(72)])
    assert np.max(np.abs(diff)) < 0.1e6 and np.sqrt(np.mean(diff**2)) < 60e3
    s_ref = np.interp(pred.phase_rad, phase[np.argsort(phase)], st.linkage.s[0, keep][np.argsort(phase)], period=2 * math.pi)
    assert np.max(np.abs(pred.travel_m - s_ref)) < 2e-6  # the cycle assembled from five modules is module 0's


def test_folding_onto_a_periodic_grid_is_exact_for_piecewise_linear_functions():
    from vdlm_hil.identify.targets import _fold_periodic

    rng = np.random.default_rng(1)
    grid = np.arange(36) * (2 * math.pi / 36)
    values = rng.normal(size=36)
    x = rng.uniform(-20, 20, 500)
    weights = rng.normal(size=(2, 500))
    f = np.interp(np.mod(x, 2 * math.pi), grid, values, period=2 * math.pi)
    assert np.allclose(weights @ f, _fold_periodic(weights, x, grid, 2 * math.pi) @ values, atol=1e-10)


# ---------------------------------------------------------------------------------- the parameter file
def test_the_parameter_file_keeps_its_comments_and_layout(tmp_path):
    from vdlm_hil.identify.paramfile import rewritten

    text = DEFAULT_PARAMETER_FILE.read_text(encoding="utf-8")
    out = rewritten(text, {("geometry", "theta8_rad"): (-1.63, "identified: run-a, ±0.002 rad"),
                           ("cylinder", "dead_volume_m3"): (7e-6, "identified: run-a, ±5e-07 m³")},
                    ["Identified by a test."])
    path = tmp_path / "fitted.toml"
    path.write_text(out, encoding="utf-8")
    fitted = load_prototype(path)
    assert fitted.geometry.theta8_rad == -1.63 and fitted.cylinder.dead_volume_m3 == 7e-6
    assert fitted.geometry.theta12_full_rad == PROTO.geometry.theta12_full_rad
    old, new = text.splitlines(), out.splitlines()
    changed = [line for line in new if line not in old]
    assert len(new) == len(old) + 2 and len(changed) == 4  # two header lines, two values
    line = next(line for line in new if line.startswith("theta8_rad"))
    assert "# identified: run-a, ±0.002 rad; was " in line and "(fitted: angle of L8" in line
    assert line.index("#") == next(o for o in old if o.startswith("theta8_rad")).index("#")  # the comment column kept


# ---------------------------------------------------------------------------------- bad input
def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_an_unknown_free_name_is_one_line(tmp_path, capsys):
    assert main(["identify", str(tmp_path), "--free", "theta8_rad,theta9_rad", "--out", str(tmp_path / "p.toml")]) == 2
    assert "--free theta9_rad: not a parameter identify can fit (known: theta8_rad," in _one_line(capsys)


def test_a_folder_without_a_run_is_one_line(tmp_path, capsys):
    assert main(["identify", str(tmp_path / "nope"), "--out", str(tmp_path / "p.toml")]) == 2
    assert "nope: no run.mcap" in _one_line(capsys)


def test_a_run_without_dithered_holds_is_one_line(tmp_path, capsys):
    """The default campaign has holds but no dither: nothing to read the friction band from."""
    from campaign_texts import campaign, step

    path = tmp_path / "plain.toml"
    path.write_text(campaign("plain", step("hold", 0.4)))
    assert main(["run", str(path), "--out", str(tmp_path / "logs"), "--quiet"]) == 0
    capsys.readouterr()
    run = next((tmp_path / "logs").iterdir())
    assert main(["identify", str(run), "--out", str(tmp_path / "p.toml")]) == 2
    assert "no hold with a dither (dither_amplitude_m) in its campaign 'plain'" in _one_line(capsys)


# ---------------------------------------------------------------------------------- the campaign
def test_the_identification_campaigns_pressures_leave_a_30_percent_margin():
    """Every hold and move of the shipped campaign, by the model of the shipped parameter file (not
    numbers of today's geometry): the actuators' capacity at the 10.34 MPa supply over the model's
    peak force with friction (holds: at l14 ± the dither ± the Hall's ±1 mm; moves: with inertia) is
    at least 1.3; and each hold's sweep stays 1 mm of Hall accuracy clear of the end stops."""
    from vdlm_hil.identify import design
    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.estimator import DisplacementMap

    campaign = load_campaign("identification")
    k = kinematics(PROTO)
    dmap = DisplacementMap(k)
    lo, hi = k.l14_range_m
    hall = PROTO.sensors.hall_accuracy_fs * PROTO.sensors.hall_range_m
    retract, extend = actuator_force_limits_n(PROTO)
    assert retract < 0 < extend
    holds = [s for s in campaign.steps if s.dither_amplitude_m]
    moves = [s for s in campaign.steps if s.moves]
    assert len({s.displacement for s in holds}) >= 5 and min(s.displacement for s in holds) >= 0.55
    assert {s.speed_rpm for s in holds} == {40.0, 96.0}
    for d in {s.displacement for s in holds}:
        assert len({s.delta_p_pa for s in holds if s.displacement == d}) == 2  # two Δp at every displacement
    assert len({s.settling_time_s for s in moves if {s.displacement, s.previous_displacement} == {1.0, 0.55}}) == 2
    assert {s.displacement < s.previous_displacement for s in moves} == {True, False}  # both ways
    for s in holds:
        l14 = dmap.l14_at(s.displacement)
        assert lo < l14 - s.dither_amplitude_m - hall and l14 + s.dither_amplitude_m + hall < hi
        assert design.hold_margins(k, l14, [s.delta_p_pa])[0] >= design.FORCE_MARGIN, s.name
    for s in moves:
        margin = design.move_margin(k, dmap.l14_at(s.previous_displacement), dmap.l14_at(s.displacement),
                                    s.settling_time_s, s.speed_rpm, s.delta_p_pa)
        assert margin >= design.FORCE_MARGIN, s.name


# ---------------------------------------------------------------------------------- slow: the hidden truth
DEGREE = math.pi / 180
HIDDEN = {  # (section, key): change, each within the range the identification covers (README)
    ("geometry", "theta8_rad"): ("add", 0.015),  # the example: 100 % force -2.7 kN at 22 MPa
    ("geometry", "theta12_full_rad"): ("add", -0.010),
    ("geometry", "tdc_x_m"): ("add", 5e-4),
    ("geometry", "tdc_y_m"): ("add", -4e-4),  # more and the default campaign's 50 % hold fails its own force criterion
    ("dynamics", "mu_plain"): ("times", 1.5),
    ("dynamics", "mu_seal"): ("times", 0.75),
    ("cylinder", "inlet_close_rad"): ("add", -5 * DEGREE),  # the example
    ("cylinder", "outlet_close_rad"): ("add", 2 * DEGREE),
    ("cylinder", "dead_volume_m3"): ("times", 1.45),  # ×1.27 lay 1.8σ (0.82 cm³) from BASE with this geometry
    ("cylinder", "oil_bulk_modulus_pa"): ("times", 0.875),
}


def _hidden_truth_file(path: Path) -> Path:
    from vdlm_hil.identify.paramfile import rewritten

    values = {}
    for (section, key), (how, amount) in HIDDEN.items():
        base = getattr(getattr(PROTO, section), key)
        values[(section, key)] = base + amount if how == "add" else base * amount
    path.write_text(rewritten(DEFAULT_PARAMETER_FILE.read_text(encoding="utf-8"),
                              {k: (v, "hidden truth of tests/test_identify.py") for k, v in values.items()},
                              ["The hidden truth of tests/test_identify.py."]), encoding="utf-8")
    return path


def _run(campaign: str, params: Path, out: Path) -> Path:
    before = set(out.iterdir()) if out.exists() else set()
    assert main(["run", campaign, "--params", str(params), "--out", str(out), "--quiet"]) == 0
    (run,) = set(out.iterdir()) - before
    return run


@pytest.fixture(scope="module")
def hidden(tmp_path_factory):
    """The rig of the hidden truth: its identification run, a held-out default run, and `identify` from
    the shipped file (2 workers)."""
    folder = tmp_path_factory.mktemp("hidden")
    truth = _hidden_truth_file(folder / "truth.toml")
    logs = folder / "logs"
    ident = _run("identification", truth, logs)
    held_out = _run("default", truth, logs)
    fitted = folder / "fitted.toml"
    assert main(["identify", str(ident), "--params", str(DEFAULT_PARAMETER_FILE), "--out", str(fitted),
                 "--workers", "2", "--quiet"]) == 0
    report = json.loads(fitted.with_suffix(".json").read_text(encoding="utf-8"))
    return {"truth": truth, "ident": ident, "held_out": held_out, "fitted": fitted, "report": report}


@pytest.mark.slow
def test_the_identification_campaign_passes_without_an_alarm(hidden):
    summary = json.loads((hidden["ident"] / "summary.json").read_text(encoding="utf-8"))
    assert summary["status"] == "passed"
    assert not [a for s in summary["steps"] for a in s["alarms"]]


@pytest.mark.slow
def test_identify_recovers_the_hidden_truth(hidden):
    """Within 3σ of the truth (σ from the Jacobian, the targets' 1σ from the sensors' datasheet accuracy),
    and each σ below half the change from BASE (the data tell the truth from BASE): geometry angles and TDC, the valves' closing
    angles, dead volume and bulk modulus. Friction: the simulated rig's law is not the model's (seal
    force + a constant share of the load, plant/rig.py), so μ_plain and μ_seal are not comparable one
    by one; the band the fitted model gives is within 25 % of the rig's at 80, 62 and 55 % (−1 … −16 %
    measured). Not at 100 %: there the rig's law sees a net load of ~1 kN where the model's pins carry
    the linkage's large joint forces, so no friction of the model's law meets it (the truth's own file
    is +46 % off at 2 MPa, the fit +95 %; README "The hidden truth"). The rig's sensor terms: the Hall's
    reading error at 100 % and the transducer offsets as the sensor units drawn from the campaign's seed."""
    from plant.rig import Rig
    from plant.sensors import SensorSuite
    from vdlm_hil.run.estimator import DisplacementMap

    truth = load_prototype(hidden["truth"])
    fitted = load_prototype(hidden["fitted"])
    rows = {p["name"]: p for p in hidden["report"]["parameters"]}
    for (section, key), _ in HIDDEN.items():
        if section == "dynamics":
            continue
        row, true = rows[key], getattr(getattr(truth, section), key)
        assert row["identified"], f"{key}: left at BASE"
        assert abs(row["value"] - true) <= 3 * row["sigma"], f"{key}: {row['value']} vs {true} ± {row['sigma']}"
        assert abs(row["base"] - true) > 2 * row["sigma"], f"{key}: σ {row['sigma']} cannot tell BASE from the truth"
        assert getattr(getattr(fitted, section), key) == pytest.approx(row["value"], rel=1e-12)
    kin_truth = MotorKinematics(truth)
    rig = Rig(truth, 40.0, 18e6, kin=kin_truth)
    dmap = DisplacementMap(kin_truth)
    holds = [HoldCondition(dmap.l14_at(d), 40.0, dp) for d in (0.8, 0.62, 0.55) for dp in (2e6, 4e6)]
    for h, model, true in zip(holds, predict_holds(kinematics(fitted), holds), predict_holds(kinematics(truth), holds)):
        rig_band = rig.seal_n + rig.pin_ratio * float(np.mean(np.abs(true.force_period_n)))
        assert model.band_n == pytest.approx(rig_band, rel=0.25), h
    units = SensorSuite(truth.sensors, 0).units
    hall = units["actuator_stroke"].error_fs((truth.motor.l14_full_m - truth.servo.actuator_retracted_l14_m)
                                             / truth.sensors.hall_range_m) * truth.sensors.hall_range_m
    assert abs(rows["hall_offset_m"]["value"] - hall) <= 3 * rows["hall_offset_m"]["sigma"]
    cylinder = units["cylinder_pressure"].error_fs(12e6 / truth.sensors.cylinder_pressure_range_pa)
    assert rows["cylinder_offset_pa"]["value"] == pytest.approx(cylinder * truth.sensors.cylinder_pressure_range_pa,
                                                                abs=15e3)


def _compare(run: Path, params: Path, out: Path) -> dict:
    code = main(["compare", str(run), "--params", str(params), "--out", str(out)])
    result = json.loads((out / "compare.json").read_text(encoding="utf-8"))
    assert code == (0 if result["passed"] else 1)
    return result


@pytest.mark.slow
def test_the_held_out_run_compares_pass_against_the_fitted_file_and_fail_against_the_shipped(hidden, tmp_path):
    """The default campaign on the hidden truth's rig: against the shipped file it fails (the 50 %
    stroke, the forces), against the fitted one it passes (compare's bands hold for any valid
    parameter file, issue 21, item 4: with the geometry before they failed the truth's own file too)."""
    shipped = _compare(hidden["held_out"], DEFAULT_PARAMETER_FILE, tmp_path / "shipped")
    fitted = _compare(hidden["held_out"], hidden["fitted"], tmp_path / "fitted")
    assert not shipped["passed"], shipped["headline"]
    assert fitted["passed"], fitted["headline"]


@pytest.mark.slow
def test_run_takes_the_fitted_file(hidden, tmp_path):
    assert main(["run", "default", "--params", str(hidden["fitted"]), "--out", str(tmp_path), "--no-logs", "--quiet"]) == 0


@pytest.mark.slow
def test_holds_at_100_percent_only_leave_the_geometry_alone(tmp_path):
    """Too little data: at 100 % the cam is synthesised to the motion law, so the piston's travel says
    nothing of the geometry and the holding force one combination of four: the geometry is reported
    as not identifiable and its lines of the file are BASE's, not fitted to noise."""
    from vdlm_hil.run.campaign import load_campaign

    shipped = load_campaign("identification")
    text = shipped.text.split("[[step]]")[0]
    for s in shipped.steps:
        if s.dither_amplitude_m and s.displacement == 1.0:
            text += (f'[[step]]\nname = "{s.name}"\nspeed_rpm = {s.speed_rpm}\ndelta_p_pa = {s.delta_p_pa}\n'
                     f"displacement = 1.0\nduration_s = {s.duration_s}\ndither_amplitude_m = {s.dither_amplitude_m}\n"
                     f"dither_period_s = {s.dither_period_s}\n[step.criteria]\nhold_after_s = {s.criteria.hold_after_s}\n"
                     f"hold_within = {s.criteria.hold_within}\n\n")
    path = tmp_path / "full_only.toml"
    path.write_text(text, encoding="utf-8")
    run = _run(str(path), DEFAULT_PARAMETER_FILE, tmp_path / "logs")
    out = tmp_path / "fitted.toml"
    assert main(["identify", str(run), "--out", str(out), "--workers", "2", "--quiet"]) == 0
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    geometry = {"theta8_rad", "theta12_full_rad", "tdc_x_m", "tdc_y_m"}
    assert geometry <= set(report["left_at_base"])
    written = tomllib.loads(out.read_text(encoding="utf-8"))["geometry"]
    assert all(written[k] == getattr(PROTO.geometry, k) for k in geometry)
    md = out.with_suffix(".md").read_text(encoding="utf-8")
    assert all(f"- `{k}`: the data cannot tell it apart" in md for k in geometry)
