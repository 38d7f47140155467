"""`vdlm_hil.open_run`: a run folder as pandas tables, checked against run.mcap read by the MCAP
library's own reader (not through `read_run`); a cut run.mcap (a killed run) opens with what its
complete chunks hold and says it is incomplete; `import vdlm_hil` and `--help` stay free of pandas."""

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import vdlm_hil
from vdlm_hil.recording.mcap_log import RunLogError
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign

ROOT = Path(__file__).resolve().parent.parent


def mcap_messages(path: Path) -> tuple[dict[str, list[dict]], dict[str, dict]]:
    """Every message of a (closed) run.mcap by topic, and each channel's `units` map, by mcap's reader."""
    by_topic, units = {}, {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            by_topic.setdefault(channel.topic, []).append(json.loads(message.data))
            if "units" in channel.metadata:
                units[channel.topic] = json.loads(channel.metadata["units"])
    return by_topic, units


@pytest.fixture(scope="module")
def complete(default_run):
    return vdlm_hil.open_run(default_run)


@pytest.fixture(scope="module")
def cut_run(default_run, tmp_path_factory):
    """The default run's folder as a SIGKILL at 55 % of run.mcap would leave it: no footer, no stop
    document, no summary."""
    folder = tmp_path_factory.mktemp("cut") / default_run.name
    folder.mkdir()
    data = (default_run / "run.mcap").read_bytes()
    (folder / "run.mcap").write_bytes(data[:int(len(data) * 0.55)])
    return folder


def test_samples_are_the_mcap_messages_with_their_units(complete, default_run):
    """One row per period indexed by t_s (1 ms apart, 6000 of them), one column per field of every
    channel; each value equals the JSON message mcap's reader gives (null as NaN), each unit the
    channel metadata's."""
    s = complete.samples
    assert s.index.name == "t_s" and len(s) == 6000
    assert np.allclose(np.diff(s.index.to_numpy()), 1e-3, rtol=0, atol=1e-12)
    by_topic, units = mcap_messages(default_run / "run.mcap")
    seen = {"t_s"}
    for topic, messages in by_topic.items():
        if topic == "/events" or topic.startswith("/residual/"):  # the twin's residuals: their own records (read_residuals)
            continue
        assert [m["t_s"] for m in messages] == s.index.tolist(), topic
        for name, unit in units[topic].items():
            if name == "t_s":
                assert complete.units["t_s"] == s.attrs["units"]["t_s"] == unit
                continue
            column = s[name].to_numpy()
            values = np.array([math.nan if m[name] is None else m[name] for m in messages], dtype=column.dtype)
            assert np.array_equal(column, values, equal_nan=column.dtype.kind == "f"), name
            assert complete.units[name] == s.attrs["units"][name] == unit, name
            seen.add(name)
    assert seen == set(s.columns) | {"t_s"}  # every column is a channel's field, and the other way round
    assert s.attrs["sensors"]["cylinder_pa"].startswith("pressure transducer")
    assert complete.units["actuator1_cap_pa"] == "Pa" and complete.units["displacement"] == "1"


def test_events_steps_summary_and_metadata_of_a_complete_run(complete, default_run):
    """The campaign's five steps with the loop time they span (their planned durations, back to
    back), their periods and the summary's verdicts; the events in time order; the metadata's stop."""
    campaign = load_campaign(DEFAULT_CAMPAIGN)
    steps = complete.steps
    assert steps.index.tolist() == [1, 2, 3, 4, 5]
    assert steps["name"].tolist() == [s.name for s in campaign.steps]
    starts = np.cumsum([0.0] + [s.duration_s for s in campaign.steps[:-1]])
    assert np.allclose(steps["start_s"], starts, atol=1e-9)
    assert steps["periods"].tolist() == [round(s.duration_s / 1e-3) for s in campaign.steps]
    assert steps["status"].tolist() == ["pass"] * 5
    phases = complete.events[complete.events["kind"] == "phase"]
    assert phases["t_s"].tolist() == pytest.approx(starts.tolist())
    assert complete.events["t_s"].is_monotonic_increasing and complete.events["kind"].iloc[-1] == "stop"
    assert complete.complete and complete.metadata["stop"]["reason"] == "completed"
    assert complete.summary["status"] == "passed" and complete.run_id == default_run.name


def test_a_cut_run_gives_what_its_complete_chunks_hold(cut_run, complete):
    """A run.mcap cut at 55 %: `complete` False (also in the samples' attrs), no stop, no summary;
    its samples are the full run's first periods, value for value; the steps count what it holds."""
    cut = vdlm_hil.open_run(cut_run)
    assert not cut.complete and cut.metadata["stop"] is None and cut.summary is None
    assert cut.samples.attrs["complete"] is False and complete.samples.attrs["complete"] is True
    n = len(cut.samples)
    assert 1000 < n < 6000
    head = complete.samples.iloc[:n]
    assert cut.samples.index.equals(head.index)
    for name in head.columns:
        assert np.array_equal(cut.samples[name].to_numpy(), head[name].to_numpy(), equal_nan=head[name].dtype.kind == "f")
    assert cut.steps["periods"].sum() == n and cut.steps["status"].isna().all()
    assert cut.steps["periods"].iloc[-1] == 0  # the last step was never reached
    assert len(cut.events) < len(complete.events) and "stop" not in cut.events["kind"].tolist()


def test_no_run_is_one_line(tmp_path, default_run):
    with pytest.raises(RunLogError, match="no such run folder"):
        vdlm_hil.open_run(tmp_path / "nothing")
    empty = tmp_path / "summary-only"
    empty.mkdir()
    shutil.copy(default_run / "summary.json", empty)
    with pytest.raises(RunLogError, match="no run.mcap in this folder"):
        vdlm_hil.open_run(empty)


def test_open_run_is_imported_only_when_used():
    """`import vdlm_hil` and `vdlm-hil --help` load neither pandas, pyarrow nor asammdf (nor numpy);
    `vdlm_hil.open_run` then is the run-data reader."""
    code = ("import sys, vdlm_hil\nfrom vdlm_hil.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pandas', 'pyarrow', 'asammdf', 'numpy')))\n"
            "print(vdlm_hil.open_run.__module__)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    *_help, loaded, module = proc.stdout.strip().splitlines()
    assert loaded == "[]" and module == "vdlm_hil.recording.run_data"
