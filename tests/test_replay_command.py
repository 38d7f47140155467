"""`vdlm-hil replay bus.blf`: the can backend's trace of a run across processes (the rig node serving
socketcand in a child process, as tests/test_run.py) replayed through the estimator and the
recorder into a run folder: from its run folder it gives the run's measurements and estimates
exactly, a corrected calibration changes them by exactly that, `compare` takes the folder and
passes; a trace on its own is replayed by its campaign's plan and passes too; bad input is one line.
All `slow` (CI's slow set): the run across processes they replay takes ~30 s."""

import shutil

import numpy as np
import pytest
from campaign_texts import campaign, can_steps

import vdlm_hil
from drivers.calibration import SIM_RIG
from drivers.daq import CHANNELS
from vdlm_hil.cli import main

pytestmark = pytest.mark.slow

CAN_SHORT = campaign("can-short", *can_steps(settle_within_s=0.3), tables=(
    "[safety]\nstale_periods = 20\noverrun_budget = 200\n"))
"""tests/test_run.py's cross-process campaign: hold 100 % for 1.5 s, then Eq 7 to 50 % (2.5 s)."""
REPLAYED = (*CHANNELS, "daq_t_s", "fresh_mask", "displacement", "force_n", "force1_n", "force2_n")
"""What the replay derives from the trace itself; the rest of a record is the run's."""


@pytest.fixture(scope="module")
def can_run(tmp_path_factory, machine):
    """A run on the can backend against the rig node in another process, real time under SCHED_FIFO
    (skipped where it is refused, or where the machine cannot keep 1 kHz, as every cross-process
    test: tests/conftest.py), with its logs and bus.blf."""
    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.realtime import DEFAULT_PRIORITY, probe_fifo
    from vdlm_hil.run.rig_command import start_rig_process
    from vdlm_hil.run.runner import execute

    reason = probe_fifo(DEFAULT_PRIORITY)
    if reason:
        pytest.skip(f"real-time scheduling refused here: {reason}")
    folder = tmp_path_factory.mktemp("can")
    path = folder / "can.toml"
    path.write_text(CAN_SHORT)
    beside = machine.beside()
    with start_rig_process() as node, beside:
        result = execute(load_campaign(path), backend="can", out=folder / "logs", bus_options=node.daq_options)
    beside.judge_overruns(result.summary)
    assert result.summary["stop_reason"] == "completed" and (result.run_dir / "bus.blf").stat().st_size > 0
    return result.run_dir


def replay(capsys, *args) -> tuple[int, str]:
    code = main(["replay", *map(str, args)])
    out = capsys.readouterr().out
    folder = out.strip().splitlines()[-1].removeprefix("run folder: ") if code in (0, 1, 3) else ""
    return code, folder


@pytest.fixture(scope="module")
def replayed(can_run, tmp_path_factory):
    """The trace replayed from its run folder (the run's campaign and calibration)."""
    from vdlm_hil.run.replay import replay_trace

    return replay_trace(can_run / "bus.blf", out=tmp_path_factory.mktemp("replayed")).run_dir


def test_replay_from_its_run_folder_gives_the_runs_measurements_exactly(can_run, replayed):
    """Every measured channel, its freshness and time and every estimate equal the run's record for
    record (the frames placed on the periods that read them, the DBC and the run's calibration
    again); the steps are judged as in the run; the metadata says what was replayed."""
    run, again = vdlm_hil.open_run(can_run), vdlm_hil.open_run(replayed)
    assert again.samples.index.equals(run.samples.index)  # the run's periods, overruns' gaps and all
    for name in REPLAYED:
        a, b = again.samples[name].to_numpy(), run.samples[name].to_numpy()
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name
    assert np.array_equal(again.samples["step"], run.samples["step"])
    assert again.steps["status"].tolist() == run.steps["status"].tolist()
    replay_doc = again.metadata["replay"]
    assert replay_doc["trace"] == str((can_run / "bus.blf").resolve()) and replay_doc["of_run"] == can_run.name
    assert again.metadata["backend"] == "replay" and again.complete
    assert again.summary["backend"] == "replay" and again.summary["replay"]["of_run"] == can_run.name


def test_a_corrected_certificate_changes_exactly_its_channel(can_run, tmp_path, capsys):
    """--rig-config with the cylinder pressure's certificate scale 1.01: the replayed cylinder pressure
    is 1.01 × the run's, every other channel unchanged: the values come from the trace's frames."""
    text = SIM_RIG.read_text()
    start = text.index("[calibration.cylinder_pa]")
    end = text.index("[calibration.", start + 1)
    section = "[calibration.cylinder_pa]\ncertificate = \"test: scale 1.01\"\noffset = 0.0\nscale = 1.01\n\n"
    config = tmp_path / "rig.toml"
    config.write_text(text[:start] + section + text[end:])
    code, folder = replay(capsys, can_run / "bus.blf", "--out", tmp_path, "--rig-config", config)
    assert code in (0, 1)
    run, again = vdlm_hil.open_run(can_run), vdlm_hil.open_run(folder)
    assert np.array_equal(again.samples["cylinder_pa"], 1.01 * run.samples["cylinder_pa"])
    for name in CHANNELS:
        if name != "cylinder_pa":
            assert np.array_equal(again.samples[name], run.samples[name], equal_nan=True), name
    assert again.metadata["replay"]["calibration_from"] == str(config)
    assert again.metadata["calibration"]["cylinder_pa"]["coefficients"] == [0.0, 1.01]


def test_the_replayed_run_compares_pass(replayed, capsys):
    """`vdlm-hil compare` on the replay's folder: exit 0, PASS (`slow`: the model run, ~30 s on 2 cores)."""
    assert main(["compare", str(replayed)]) == 0
    assert capsys.readouterr().out.startswith("PASS: piston_travel_m, cylinder_pa, force_n within their bands")


def test_a_trace_on_its_own_is_replayed_by_its_campaign_and_compares_pass(can_run, tmp_path, capsys):
    """The bus.blf copied out of its folder: without --campaign one line, exit 2; with it, the plan's
    2500 periods from the first operating point, each step judged, and `compare` passes."""
    lone = tmp_path / "trace"
    lone.mkdir()
    shutil.copy(can_run / "bus.blf", lone)
    assert replay(capsys, lone / "bus.blf", "--out", tmp_path)[0] == 2
    code, folder = replay(capsys, lone / "bus.blf", "--out", tmp_path, "--campaign", can_run.parent.parent / "can.toml")
    again = vdlm_hil.open_run(folder)
    assert code in (0, 1) and len(again.samples) == 2500 and again.metadata["replay"]["of_run"] is None
    assert again.steps["periods"].tolist() == [1500, 1000] and again.steps["status"].notna().all()
    assert np.isnan(again.samples["pi_p"]).all()  # no controller ran
    assert main(["compare", folder]) == 0
    assert capsys.readouterr().out.startswith("PASS:")


def test_bad_input_is_one_line_and_exit_2(can_run, tmp_path, capsys):
    """No such trace; --campaign beside a run folder's own; a trace that holds no operating point
    (a cut copy of the first 3 kB) — each one line naming the file, exit 2, no run folder."""
    short = tmp_path / "short.blf"
    short.write_bytes((can_run / "bus.blf").read_bytes()[:3000])
    cases = [((tmp_path / "none.blf", "--campaign", "default"), f"cannot replay {tmp_path / 'none.blf'}: no such file"),
             ((can_run / "bus.blf", "--campaign", "default"), f"--campaign: {can_run / 'bus.blf'} sits in its run folder"),
             ((short, "--campaign", "default"), f"cannot replay {short}: it holds no operating point")]
    for args, message in cases:
        assert main(["replay", *map(str, args), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"vdlm-hil: {message}"), err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
