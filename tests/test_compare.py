"""Measurements against the model (`vdlm-hil compare`) on runs of the simulated rig.

Runs: 40 rpm, Δp 5 MPa (the rig's low-pressure running), 4 s (2.7 revolutions; the first two lobe
periods are the model's start-up and not scored), a proportional controller on the Hall position.
"""

import subprocess

import numpy as np
import pytest

from plant.parameters import AsBuilt
from vdlm_hil.compare.records import record_from_samples
from vdlm_hil.compare.scoring import compare
from vdlm_hil.compare.model import CompareModel, SimStep, simulated_record
from vdlm_hil.compare.report import write_outputs
from vdlm_hil.recording.recover import rerun_cli

SPEED_RPM, DELTA_P_PA, DURATION_S = 40.0, 5e6, 4.0


@pytest.fixture(scope="module")
def model(proto, kin):
    return CompareModel(proto, kin)


def run(model, displacement, **kw):
    samples, _events, metadata = simulated_record(model, [SimStep(SPEED_RPM, DELTA_P_PA, displacement, DURATION_S)],
                                                  seed=3, **kw)
    return samples, metadata


@pytest.fixture(scope="module")
def nominal(model):
    """The paper's Fig 8 case: 100 % displacement, 40 rpm."""
    return run(model, 1.0)


@pytest.fixture(scope="module")
def nominal_result(model, nominal):
    return compare(record_from_samples(*nominal, "nominal"), model)


def test_nominal_run_compares_within_the_sensor_accuracy_bands(nominal_result):
    """Every signal inside its band (sensor accuracy, what the Hall's error does to the model's input,
    the model's friction band and valve timing: see `default_tolerances`), aligned by the shaft angle
    with no residual lag (within a sample), and no lobe-periodic difference."""
    r = nominal_result
    assert set(r.signals) == {"piston_travel_m", "cylinder_pa", "force_n"}  # measurements against their model only
    assert r.alignment.method == "shaft angle" and r.alignment.aligned
    assert abs(r.alignment.lag_s) < 1e-3 and r.alignment.confidence > 0.99
    for s in r.signals.values():
        assert s.passed, (s.name, s.outside_fraction, s.worst_excess)
        assert not s.lobe_periodic, s.name
    assert r.passed
    assert r.signals["piston_travel_m"].correlation > 0.999
    assert abs(r.signals["cylinder_pa"].mean_diff_pct) < 3


def test_outputs_are_written_and_readable(nominal_result, tmp_path):
    """compare.md/.json/.png and model.rrd; the .rrd passes rerun's own verifier."""
    import json

    paths = write_outputs(nominal_result, tmp_path)
    assert [p.name for p in paths] == ["compare.md", "compare.json", "compare.png", "compare_run.png", "model.rrd"]
    doc = json.loads(paths[1].read_text())
    assert doc["passed"] is True and len(doc["signals"]["force_n"]["per_lobe"]) == 7
    assert "| force_n |" in paths[0].read_text()
    assert paths[2].stat().st_size > 20_000
    subprocess.run([rerun_cli(), "rrd", "verify", str(paths[4])], check=True, capture_output=True)


def test_actuator_force_ten_percent_high_is_found(model):
    """At 60 % (where the nominal force, +1.4 kN at 5 MPa, agrees within 2 %; nearer 100 % it is a few
    hundred newtons, the size of the DAM's friction band) the measured force scaled by 1.10 — an
    indirect force measurement reading 10 % high — is reported as ~+10 % and as the largest difference."""
    samples, metadata = run(model, 0.6)
    nominal = compare(record_from_samples(samples, metadata, "60 %"), model)
    assert abs(nominal.signals["force_n"].mean_diff_pct) < 2
    high = samples.copy()
    high["force_n"] *= 1.10
    r = compare(record_from_samples(high, metadata, "60 %, force × 1.10"), model)
    assert r.largest == "force_n"
    assert 8.0 < r.signals["force_n"].mean_diff_pct < 12.0
    for name in ("piston_travel_m", "cylinder_pa"):  # the other signals unchanged
        assert r.signals[name].mean_diff == pytest.approx(nominal.signals[name].mean_diff)


def test_a_lobe_lift_error_shows_in_the_per_lobe_table(model, nominal_result):
    """One cam lobe lifting 5 % more (as built): the piston's range differs by ~5 % of the stroke in
    that lobe beyond the others', and the piston travel is flagged lobe-periodic; the nominal run's
    lobes agree with each other. Every lobe's range differs by the same ~0.1 mm besides: the model
    runs at the Hall sensor's l14, off by the unit's calibration error, and near 100 % this geometry's
    stroke changes by 0.4 mm per mm of l14."""
    errors = [0.0] * 7
    errors[2] = 0.05
    samples, metadata = run(model, 1.0, as_built=AsBuilt(lobe_lift_errors=tuple(errors)))
    r = compare(record_from_samples(samples, metadata, "lobe 2 + 5 %"), model).signals["piston_travel_m"]
    assert r.lobe_periodic
    range_diff = np.array([d["range_diff"] for d in r.per_lobe])
    assert np.argmax(range_diff) == 2
    others = np.delete(range_diff, 2)
    excess = range_diff[2] - np.median(others)
    assert excess == pytest.approx(0.05 * 0.012, rel=0.15)
    assert np.ptp(others) < 0.1 * excess
    nominal = nominal_result.signals["piston_travel_m"]
    assert np.ptp([d["range_diff"] for d in nominal.per_lobe]) < 0.1 * excess


def test_a_channel_delay_is_recovered_against_the_shaft_angle(model, nominal):
    """Piston, pressure and force channels recorded 7 ms late (another DAQ's filter): the lag is found
    within 0.3 ms, with high confidence, and the aligned signals pass again."""
    samples, metadata = nominal
    late = samples.copy()
    t = samples["t_s"]
    for name in ("piston_travel_m", "cylinder_pa", "force_n"):
        late[name] = np.interp(t - 0.007, t, samples[name])
    r = compare(record_from_samples(late, metadata, "late"), model)
    assert r.alignment.aligned and r.alignment.confidence > 0.99
    assert r.alignment.lag_s == pytest.approx(0.007, abs=3e-4)
    assert r.signals["piston_travel_m"].passed and r.signals["cylinder_pa"].passed


def test_without_a_shaft_angle_the_lag_is_found_by_cross_correlation(model, nominal):
    """The record starts 60 ms into the run, without angle or speed channels: the model assumes the
    shaft at 0 at the record's start; the lag comes out as -60 ms (modulo the lobe period)."""
    samples, metadata = nominal
    cut = samples[60:].copy()
    cut["t_s"] -= cut["t_s"][0]
    cut["shaft_angle_rad"] = np.nan
    cut["shaft_speed_rad_s"] = np.nan
    r = compare(record_from_samples(cut, metadata, "no angle"), model)
    a = r.alignment
    assert a.method == "cross-correlation" and a.aligned and a.confidence > 0.99
    assert a.modulo_s == pytest.approx(60 / 40 / 7)
    assert a.lag_s == pytest.approx(-0.060, abs=5e-4)
    assert r.signals["piston_travel_m"].passed


def test_uncorrelated_data_is_low_confidence_not_aligned(model, nominal):
    """Noise in place of the measured piston, pressure and force: the alignment reports low
    confidence and is not applied; the comparison fails."""
    samples, metadata = nominal
    noise = samples.copy()
    rng = np.random.default_rng(1)
    for name in ("piston_travel_m", "cylinder_pa", "force_n"):
        noise[name] = samples[name].mean() + samples[name].std() * rng.standard_normal(samples.size)
    r = compare(record_from_samples(noise, metadata, "noise"), model)
    assert not r.alignment.aligned and r.alignment.confidence < 0.2
    assert "low confidence" in r.alignment.note
    assert not r.passed


def test_cli_compares_a_run_folder(model, nominal, tmp_path, capsys):
    """A run's folder with its run.mcap (written by the run log's own sink): `vdlm-hil compare DIR`
    reads it back, takes Δp and speed from the campaign in its metadata and writes beside it."""
    from vdlm_hil.cli import main
    from vdlm_hil.recording.mcap_log import McapSink

    samples, metadata = nominal
    run_dir = tmp_path / "run-1"
    sink = McapSink(run_dir / "run.mcap")
    sink.open(metadata)
    sink.write(samples, [])
    sink.close("completed")
    assert main(["compare", str(run_dir)]) == 0
    assert capsys.readouterr().out.startswith("PASS")
    assert {p.name for p in run_dir.iterdir()} >= {"compare.md", "compare.json", "compare.png", "model.rrd"}


def test_a_given_tolerance_replaces_the_default(model, nominal, capsys):
    """`--tol force_n:abs=1` (here through `compare`) narrows the force band to 1 N: the force fails,
    the other bands stay; a malformed --tol is one line."""
    from vdlm_hil.cli import main
    from vdlm_hil.compare.scoring import parse_tolerance

    name, fields = parse_tolerance("force_n:abs=1,time=0")
    r = compare(record_from_samples(*nominal, "narrow"), model, {name: fields})
    assert r.signals["force_n"].tolerance.abs == 1.0 and not r.signals["force_n"].passed
    assert r.signals["piston_travel_m"].passed and not r.passed
    assert main(["compare", "nowhere", "--tol", "force:abs=1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--tol 'force:abs=1'" in err


def test_a_skipped_deadline_is_not_compared_and_a_stalled_read_counts_at_its_frames_time(model, nominal):
    """Real time on a stalled machine: period k began 0.2 ms late and its read stalled, taking the
    frames the rig sent 3 ms after the deadline (its `daq_t_s`), at the piston's fastest stretch; its
    work ended past the next two deadlines, which are skipped (no records). Placed at its frames'
    time the record stays on the rig's clock and passes; the base times of the gap that no sample is
    within half a period of are not compared, being interpolated rather than measured. The same
    sample placed at its period's start (deadline + lateness) fails the piston travel's band."""
    samples, metadata = nominal
    base = compare(record_from_samples(samples, metadata, "nominal"), model)
    speed = np.where(base.compared, np.abs(np.gradient(base.model["piston_travel_m"])), -np.inf)
    k = int(np.argmin(np.abs(samples["t_s"] - base.t_s[int(np.argmax(speed))])))
    stalled = np.delete(samples.copy(), np.s_[k + 1:k + 3])
    stalled["lateness_s"][k] = 0.2e-3
    read_at = samples["t_s"][k] + 3e-3
    stalled["daq_t_s"][k] = read_at
    for name in ("piston_travel_m", "cylinder_pa", "shaft_angle_rad", "actuator1_cap_pa", "actuator1_rod_pa",
                 "actuator2_cap_pa", "actuator2_rod_pa", "actuator_stroke_m", "force_n"):
        stalled[name][k] = np.interp(read_at, samples["t_s"], samples[name])
    result = compare(record_from_samples(stalled, metadata, "stalled"), model)
    gap = np.isin(np.round(result.t_s, 9), np.round(samples["t_s"][k + 1:k + 3], 9))
    assert np.count_nonzero(gap) == 2 and not np.any(result.compared[gap])
    assert result.passed, result.failed_signals
    at_start = stalled.copy()
    at_start["daq_t_s"][k] = samples["t_s"][k] + 0.2e-3
    assert not compare(record_from_samples(at_start, metadata, "at the period's start"), model).signals[
        "piston_travel_m"].passed


def test_periods_outside_a_step_take_the_operating_point_of_the_step_that_follows():
    """A safe state's re-approach (step -1) runs after the sequencer has set the next step's speed and
    Δp; a run with one compares (it was refused: "Δp unknown"), at the next step's Δp; periods after
    the last step keep the last step's."""
    from vdlm_hil.run.samples import SAMPLE_DTYPE

    samples = np.zeros(9, SAMPLE_DTYPE)
    samples["t_s"] = np.arange(9) * 1e-3
    samples["step"] = [0, 0, 0, -1, -1, 1, 1, -1, -1]
    metadata = {"campaign": {"steps": [{"delta_p_pa": 5e6, "speed_rpm": 40.0}, {"delta_p_pa": 22e6, "speed_rpm": 96.0}]}}
    record = record_from_samples(samples, metadata, "re-approach")
    assert record.delta_p_pa.tolist() == [5e6] * 3 + [22e6] * 6
    assert np.allclose(np.abs(record.speed_rad_s), [40 * np.pi / 30] * 3 + [96 * np.pi / 30] * 6)


def test_a_period_that_read_no_new_frame_is_not_compared(model, nominal):
    """A rig node that stalls leaves the loop reading its last frames again: those periods hold older
    measurements (fresh_mask bits clear). Seven such periods holding the piston travel while the
    piston moves fail the band when counted at their read time; marked stale, they are left out and
    the record passes, with seven fewer samples compared."""
    samples, metadata = nominal
    base = compare(record_from_samples(samples, metadata, "nominal"), model)
    travel = base.model["piston_travel_m"]
    speed = np.where(base.compared, np.abs(np.gradient(travel)), -np.inf)
    k = int(np.argmax(speed))  # the piston's fastest stretch: a held value drifts furthest from the model
    i = int(np.argmin(np.abs(samples["t_s"] - base.t_s[k])))
    held = samples.copy()
    held["piston_travel_m"][i:i + 7] = samples["piston_travel_m"][i - 1]
    counted = held.copy()
    counted["fresh_mask"][i:i + 7] = counted["fresh_mask"][i - 1]  # claims the held values are new
    assert not compare(record_from_samples(counted, metadata, "held, counted"), model).signals["piston_travel_m"].passed
    held["fresh_mask"][i:i + 7] = 0
    r = compare(record_from_samples(held, metadata, "held, stale"), model)
    assert r.signals["piston_travel_m"].passed
    assert r.signals["piston_travel_m"].n == base.signals["piston_travel_m"].n - 7
