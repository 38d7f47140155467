"""`vdlm-hil run` → `vdlm-hil compare` end to end on the default campaign (no stand-in loop): the run
compares PASS against the model; the recorded force scaled by 1.30 fails and is named in the
headline; a 20 MPa spike where the band's time widening would have hidden it fails."""

import numpy as np
import pytest

from plant.parameters import load_prototype
from vdlm_hil.compare.model import CompareModel
from vdlm_hil.compare.records import record_from_samples
from vdlm_hil.compare.scoring import compare, summary_line
from vdlm_hil.recording.mcap_log import read_run
from vdlm_hil.strict_json import loads


@pytest.fixture(scope="module")
def recorded(default_run):
    samples, _events, metadata = read_run(default_run / "run.mcap")
    return samples, metadata


@pytest.fixture(scope="module")
def model(recorded, kin):
    return CompareModel(load_prototype(recorded[1]["parameters"]), kin)


@pytest.fixture(scope="module")
def nominal(recorded, model):
    return compare(record_from_samples(*recorded, "default run"), model)


def test_the_default_run_compares_pass_through_the_command(default_run, capsys):
    """`vdlm-hil compare RUN` on a real run folder: exit 0, the headline says PASS, and compare.json
    (strict JSON) says the same, with exact counts: no sample outside, no spike."""
    from vdlm_hil.cli import main

    assert main(["compare", str(default_run)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("PASS: piston_travel_m, cylinder_pa, force_n within their bands")
    doc = loads((default_run / "compare.json").read_text())
    assert doc["passed"] is True and doc["failed_signals"] == []
    assert set(doc["signals"]) == {"piston_travel_m", "cylinder_pa", "force_n"}  # no setpoint tracking
    for s in doc["signals"].values():
        assert s["n_outside"] == 0 and s["n_spikes"] == 0
    assert (default_run / "compare_run.png").stat().st_size > 20_000


def test_the_default_campaign_runs_every_step_at_22_mpa_passes_and_compares_pass(default_run, capsys):
    """Issue 21: the shipped default campaign asks Δp 22 MPa of every step, the 100 → 50 → 100 %
    moves and the 50 % hold among them (they ran at 5 MPa while the 50 % holding force was +19.7 kN);
    its run on the simulated rig passes every step without an alarm, and `vdlm-hil compare` on the
    run says PASS."""
    import tomllib

    from vdlm_hil.cli import main
    from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN

    steps = tomllib.loads(DEFAULT_CAMPAIGN.read_text(encoding="utf-8"))["step"]
    assert steps and all(step["delta_p_pa"] == 22e6 for step in steps)
    assert any(step["displacement"] == 0.5 and "settling_time_s" not in step for step in steps)  # the 50 % hold
    assert {step["displacement"] for step in steps if "settling_time_s" in step} == {0.5, 1.0}  # both moves
    summary = loads((default_run / "summary.json").read_text())
    assert [row["delta_p_pa"] for row in summary["steps"]] == [22e6] * len(steps)
    assert all(row["status"] == "pass" and row["alarms"] == [] for row in summary["steps"])
    assert main(["compare", str(default_run)]) == 0
    assert capsys.readouterr().out.startswith("PASS:")


def test_force_thirty_percent_high_fails_and_is_named(recorded, model, nominal):
    """The recorded force × 1.30 (an indirect force measurement reading 30 % high): the force fails
    its band, the headline names it with the count of samples outside, the other signals unchanged.
    (× 1.10 no longer fails this run: its forces, at most ~5 kN with the geometry inside the paper's
    sizing, move by less than the band's ±0.6 kN of DAM friction; it failed while the run held 50 %
    with +6.5 kN at 5 MPa.)"""
    samples, metadata = recorded
    high = samples.copy()
    high["force_n"] *= 1.30
    r = compare(record_from_samples(high, metadata, "force × 1.30"), model)
    assert not r.passed and r.failed_signals == ["force_n"]
    f = r.signals["force_n"]
    line = summary_line(r)
    assert line.startswith(f"FAIL: force_n: {f.n_outside} of {f.n} samples outside its band")
    assert f.n_outside == int(np.count_nonzero(r.failing["force_n"] & r.compared)) > 0
    for name in ("piston_travel_m", "cylinder_pa"):
        assert r.signals[name].mean_diff == pytest.approx(nominal.signals[name].mean_diff)


def test_a_spike_the_time_widening_hides_fails(recorded, model, nominal):
    """A 20 MPa one-sample spike on the cylinder pressure, put where the model's own peak lies within
    the band's ±time of it (the widened band admits it: the old verdict passed), fails the spike
    check, and the headline names the cylinder pressure."""
    samples, metadata = recorded
    t = nominal.t_s
    room = np.where(nominal.compared, nominal.band_high["cylinder_pa"] - nominal.measured["cylinder_pa"], -np.inf)
    k = int(np.argmax(room))
    assert room[k] > 20e6  # the widened band leaves more than 20 MPa above the measurement here (29.5 MPa measured)
    i = int(np.argmin(np.abs(samples["t_s"] - t[k])))
    spiked = samples.copy()
    spiked["cylinder_pa"][i] += 20e6
    r = compare(record_from_samples(spiked, metadata, "spike"), model)
    c = r.signals["cylinder_pa"]
    assert c.band_passed  # inside the widened band ...
    assert not c.spike_passed and not r.passed  # ... but a spike
    assert summary_line(r).startswith("FAIL: cylinder_pa: ") and "spike" in summary_line(r)
    assert r.failed_signals == ["cylinder_pa"]


def test_force_ringing_after_a_load_step_passes_within_the_oil_spring_bound(recorded, model, nominal):
    """The measured force follows a step of the load through the actuators' oil springs and the DAM's
    mass; a run across processes rang 53 % of a 1.95 kN step below the model. Ringing, decaying, put
    after one of the model's largest drops within the chambers' response time (the band's ±time),
    deep enough to leave the band without the overshoot allowance and at most 80 % of the drop:
    inside the band that admits an overshoot of up to the step (the undamped bound), outside the band
    without it; the 30 % error still fails (test above)."""
    from dataclasses import replace

    from vdlm_hil.compare.scoring import band

    samples, metadata = recorded
    t, force = nominal.t_s, nominal.model["force_n"]
    tol = nominal.signals["force_n"].tolerance
    plain_low, _ = band(force, replace(tol, overshoot=0.0), nominal.dt_s)
    half = int(round(tol.time_s / nominal.dt_s))
    drop = np.full(force.size, -np.inf)
    drop[half:] = np.where(nominal.compared[half:], force[:-half] - force[half:], -np.inf)
    room = nominal.measured["force_n"] - plain_low  # how deep a dip leaves the plain band
    # 15 % of the drop beyond the plain band: the alignment's sub-sample lag blends the next sample in.
    k = next(j for j in np.argsort(drop)[::-1][:50] if room[j] + 0.15 * drop[j] <= 0.8 * drop[j])
    depth = room[k] + 0.15 * drop[k]
    i = int(np.argmin(np.abs(samples["t_s"] - t[k])))
    rung = samples.copy()
    rung["force_n"][i:i + 6] -= depth * (-0.6) ** np.arange(6)
    record = record_from_samples(rung, metadata, "ringing")
    assert compare(record, model).signals["force_n"].passed
    plain = compare(record, model, {"force_n": {"overshoot": 0.0}}).signals["force_n"]
    assert not plain.passed and plain.n_outside >= 1


def test_a_cut_run_is_not_compared_unless_allowed_and_says_so(default_run, tmp_path, capsys):
    """A run.mcap cut at 60 % of its bytes (a run that did not close): the headline says INCOMPLETE
    with what it holds of the plan, exit 1, nothing written; with --allow-incomplete it is compared
    over what it holds and still says so, in the headline and compare.json (before: PASS, exit 0,
    no word of the cut). Recovered by `vdlm-hil recover`, it is still a run that did not close."""
    from vdlm_hil.cli import main

    data = (default_run / "run.mcap").read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "run.mcap").write_bytes(data[:int(0.6 * len(data))])
    assert main(["compare", str(cut)]) == 1
    out = capsys.readouterr().out.strip()
    assert out.startswith("INCOMPLETE: run.mcap is cut short (no stop document): the run did not close; holds ")
    assert "of 6000 planned periods" in out and out.endswith("not compared (--allow-incomplete compares what it holds)")
    assert not (cut / "compare.json").exists()
    assert main(["compare", str(cut), "--allow-incomplete"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("INCOMPLETE: run.mcap is cut short") and "; PASS: " in out
    doc = loads((cut / "compare.json").read_text())
    assert doc["headline"].startswith("INCOMPLETE: ") and doc["incomplete"].startswith("run.mcap is cut short")
    assert (cut / "compare.md").read_text().startswith("# Measured against the model: INCOMPLETE, PASS")
    main(["recover", str(cut)])
    capsys.readouterr()
    assert main(["compare", str(cut)]) == 1
    assert capsys.readouterr().out.startswith("INCOMPLETE: run.mcap was recovered by `vdlm-hil recover`")
