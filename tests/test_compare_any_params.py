"""A run on a healthy simulated rig passes its own criteria and compares PASS against the parameters
it ran with, whatever valid file that is (issue 21): the default campaign with parameter files that
are not the shipped one (tests/param_variants.py: geometry angles and TDC, friction, valve timing,
dead volume and bulk modulus). The bands and the force criterion are the model's own uncertainty
for those parameters (`vdlm_hil.model_uncertainty`), so the same runs judged against a clearly
different file fail. Each run records the parameter file it used (path and SHA-256) in summary.json,
run.mcap and the catalog; each comparison in compare.json and compare.md.

One file runs in the fast suite (the issue's force failure: θ8 + 0.015 rad, an end stop 0.12 mm from
the 50 % setpoint); all six with `-m slow` (CI runs them). Each prints its comparison's smallest margins (run with -s)."""

import json

import numpy as np
import pytest

from param_variants import VARIANTS, write_variant
from plant.parameters import DEFAULT_PARAMETER_FILE, load_prototype
from vdlm_hil.compare.model import CompareModel
from vdlm_hil.compare.records import record_from_samples
from vdlm_hil.compare.scoring import compare, summary_line
from vdlm_hil.parameter_file import sha256
from vdlm_hil.recording.mcap_log import read_run
from vdlm_hil.strict_json import loads

FAST = ("theta8",)


@pytest.fixture(scope="module")
def variant_run(tmp_path_factory):
    """`variant_run(name)`: (parameter file, RunResult) of the default campaign on that file, run once."""
    from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
    from vdlm_hil.run.runner import execute

    done = {}

    def run(name):
        if name not in done:
            folder = tmp_path_factory.mktemp(name)
            params = write_variant(name, folder)
            done[name] = params, execute(load_campaign(DEFAULT_CAMPAIGN), out=folder / "logs", params=params,
                                         progress=False)
        return done[name]

    return run


def _compare(run_dir, params):
    samples, _events, metadata = read_run(run_dir / "run.mcap")
    return compare(record_from_samples(samples, metadata, str(run_dir)), CompareModel(load_prototype(params)))


def _margins(result) -> str:
    """Per signal the smallest distance of a compared sample to its band's nearer edge."""
    out = []
    for name, r in result.signals.items():
        i = result.compared
        m = result.measured[name][i]
        room = np.minimum(result.band_high[name][i] - m, m - result.band_low[name][i])
        out.append(f"{name} {np.min(room):.4g} {r.unit}")
    return ", ".join(out)


@pytest.mark.parametrize("name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow) for n in VARIANTS])
def test_a_run_passes_its_criteria_and_compares_pass_against_its_own_parameters(name, variant_run):
    params, result = variant_run(name)
    failed = [(s["name"], s.get("failed_by")) for s in result.summary["steps"] if s["status"] != "pass"]
    assert result.exit_code == 0 and not failed, failed
    r = _compare(result.run_dir, params)
    print(f"{name}: {summary_line(r)}; smallest margins: {_margins(r)}")
    assert r.passed, summary_line(r)


@pytest.mark.slow
def test_the_runs_against_a_clearly_different_file_fail(variant_run, default_run):
    """θ8 + 0.015 rad moves the 50 % stroke by 0.35 mm and the 100 % force by 0.9 kN: the θ8 run
    against the shipped file, and the shipped run against the θ8 file, fail on the piston travel
    (the LVDT's independent check of the displacement)."""
    params, result = variant_run("theta8")
    for run_dir, other in ((result.run_dir, DEFAULT_PARAMETER_FILE), (default_run, params)):
        r = _compare(run_dir, other)
        assert not r.passed and "piston_travel_m" in r.failed_signals, summary_line(r)


@pytest.mark.slow
def test_the_force_criterion_holds_for_a_small_force_and_fails_for_the_wrong_file(variant_run, default_run):
    """TDC 0.6 mm higher holds 100 % with −0.83 kN at 22 MPa: step 1's mean force criterion, relative
    + absolute (the friction band at that operating point and the transducers), passes on this
    healthy rig, where the relative 15 % alone failed (issue 21: 24.5 %). The same samples judged
    as `vdlm-hil recover` re-judges a run, against the shipped file's −1.86 kN, fail it; so does the
    shipped run against the TDC file."""
    from vdlm_hil.recording.recover import _judge_steps

    params, result = variant_run("tdc_y")
    row = next(c for c in result.summary["steps"][0]["criteria"] if c["criterion"] == "mean force within")
    assert row["passed"] and row["unit"] == "N"
    assert row["absolute_limit_n"] > row["friction_n"] > 0 and abs(row["model_force_n"]) < 1000
    for run_dir, other in ((result.run_dir, DEFAULT_PARAMETER_FILE), (default_run, params)):
        samples, events, metadata = read_run(run_dir / "run.mcap")
        rows = _judge_steps({**metadata, "parameters": str(other)}, samples, events)
        force = next(c for c in rows[0]["criteria"] if c["criterion"] == "mean force within")
        assert not force["passed"] and force["measured"] > force["limit"], force


@pytest.mark.slow
def test_each_run_and_comparison_records_its_parameter_file(variant_run, capsys):
    """summary.json, run.mcap's metadata and the catalog name the parameter file and the SHA-256 of
    its bytes; compare.json and compare.md name the file compared against and whether it is the
    run's; a file changed since the run is refused (one line, exit 2) unless given with --params."""
    from vdlm_hil.catalog.store import Catalog
    from vdlm_hil.cli import main

    params, result = variant_run("theta8")
    digest = sha256(params)
    assert len(digest) == 64
    summary = loads((result.run_dir / "summary.json").read_text())
    assert (summary["parameters"], summary["parameters_sha256"]) == (str(params), digest)
    _samples, _events, metadata = read_run(result.run_dir / "run.mcap")
    assert (metadata["parameters"], metadata["parameters_sha256"]) == (str(params), digest)
    with Catalog.open() as catalog:
        row = catalog.find(str(result.run_dir))
    assert (row["parameters"], row["parameters_sha256"]) == (str(params), digest)

    out = result.run_dir.parent / "cmp-own"
    assert main(["compare", str(result.run_dir), "--out", str(out)]) == 0
    doc = loads((out / "compare.json").read_text())
    assert doc["parameters"]["sha256"] == digest and doc["parameters"]["same_as_run"] is True
    assert digest in (out / "compare.md").read_text()
    other = result.run_dir.parent / "cmp-shipped"
    assert main(["compare", str(result.run_dir), "--params", str(DEFAULT_PARAMETER_FILE), "--out", str(other)]) == 1
    doc = loads((other / "compare.json").read_text())
    assert doc["parameters"]["same_as_run"] is False and doc["parameters"]["run"]["sha256"] == digest

    text = params.read_text()
    params.write_text(text + "\n# edited after the run\n")
    try:
        capsys.readouterr()
        assert main(["compare", str(result.run_dir), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(params) in err[0] and "not the file the run used" in err[0]
        assert main(["compare", str(result.run_dir), "--params", str(params), "--out", str(out)]) == 0
        assert json.loads((out / "compare.json").read_text())["parameters"]["same_as_run"] is False
    finally:
        params.write_text(text)
