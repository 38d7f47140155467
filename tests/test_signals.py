"""Crash-safe logs: `vdlm-hil run` stopped by SIGINT/SIGTERM finishes both files; killed by SIGKILL,
`vdlm-hil recover` salvages them losing at most about a second; a log folder that cannot take the
run is refused before anything runs."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vdlm_hil.run.campaign import load_campaign
from vdlm_hil.analysis.fault_matrix import FAULTS_CAMPAIGN
from vdlm_hil.recording.mcap_log import read_run
from vdlm_hil.recording.recover import rerun_cli

LOSS_BOUND_S = 1.0
"""The issue's "at most about one second" after a SIGKILL (the design's own bound is ~0.3 s)."""


def long_campaign(tmp_path: Path) -> Path:
    """campaigns/faults.toml held for 30 s, its shipped limits unchanged: the real-time runs below ask
    for SCHED_FIFO (the `beside` fixture skips them where it is refused, or where the machine cannot
    keep 1 kHz by itself: tests/conftest.py)."""
    text = FAULTS_CAMPAIGN.read_text().replace("duration_s = 1.0", "duration_s = 30.0")
    path = tmp_path / "long.toml"
    path.write_text(text)
    return path


def start_run(tmp_path: Path, started) -> tuple[subprocess.Popen, Path, float]:
    """`vdlm-hil run` in real time on the sim backend; returns once its steps are under way
    (`started`, tests/conftest.py), with the monotonic time they were seen to start."""
    out = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "run", str(long_campaign(tmp_path)), "--pacing",
                             "realtime", "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,  # its own group: the logger process can be killed with it
                            env=started.env)
    run_dir, seen = started.wait(proc, out)
    return proc, run_dir, seen


def rerun_checks(run_dir: Path) -> None:
    for cmd in (["mcap", "check", str(run_dir / "run.mcap")], ["rrd", "verify", str(run_dir / "run.rrd")]):
        done = subprocess.run([rerun_cli(), *cmd], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, f"rerun {' '.join(cmd[:2])}: {done.stderr[-500:]}"


@pytest.mark.parametrize("sig", [pytest.param(signal.SIGINT, marks=pytest.mark.slow), signal.SIGTERM])
def test_signal_stops_the_run_with_finished_files(tmp_path, sig, beside, started):
    proc, run_dir, _ = start_run(tmp_path, started)
    try:
        with beside:
            time.sleep(1.0)
            sent = time.monotonic()
            proc.send_signal(sig)
            _, stderr = proc.communicate(timeout=60)
            stopped_s = time.monotonic() - sent
    finally:
        proc.kill()
    assert proc.returncode == 3, stderr
    s = json.loads((run_dir / "summary.json").read_text())
    beside.judge_overruns(s)  # a machine that cannot keep time aborts the run before the signal
    assert s["status"] == "aborted" and s["stop_reason"] == sig.name
    assert s["loop_time_s"] < 25 and stopped_s < 30  # stopped, not run out; closing both files takes a moment
    stop = [e for e in s["events"] if e["kind"] == "stop"]
    assert stop and stop[-1]["cause"] == sig.name
    samples, _, meta = read_run(run_dir / "run.mcap")
    assert meta["complete"] and meta["stop"]["reason"] == sig.name
    assert len(samples) == s["timing"]["periods"]  # every period recorded
    rerun_checks(run_dir)


SIGNAL_AS_THE_FOLDER_IS_MADE = """
import os, signal, sys
from vdlm_hil.cli import main
from vdlm_hil.run import folders
made = folders.make_run_dir
def make_and_signal(*args, **kwargs):
    run_dir = made(*args, **kwargs)
    os.kill(os.getpid(), signal.SIGTERM)
    return run_dir
folders.make_run_dir = make_and_signal
sys.exit(main(sys.argv[1:]))
"""


def test_signal_before_the_steps_stops_the_run_with_its_summary(tmp_path):
    """A SIGTERM once the run's folder exists, before the steps (the logs and the logger process
    starting, a first kernel compile: seconds on a loaded machine), here sent by the run itself as
    its folder is made: the run stops at its first period with its summary and finished logs, where
    it died with neither."""
    out = tmp_path / "logs"
    done = subprocess.run([sys.executable, "-c", SIGNAL_AS_THE_FOLDER_IS_MADE, "run", str(long_campaign(tmp_path)),
                           "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 3, (done.returncode, done.stderr[-800:])
    (run_dir,) = out.iterdir()
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "aborted" and s["stop_reason"] == "SIGTERM"
    assert s["timing"]["periods"] == 1  # the loop stopped after its first period, as for any signal
    samples, _, meta = read_run(run_dir / "run.mcap")
    assert meta["complete"] and meta["stop"]["reason"] == "SIGTERM" and len(samples) == 1


def test_sigkill_mid_campaign_is_recovered_losing_at_most_a_second(tmp_path, beside, started):
    """SIGKILL to the run and its logger process at once (as a power loss: a killed loop alone leaves
    the logger to finish the files, tests/test_recorder.py): `vdlm-hil recover` salvages them."""
    import os

    proc, run_dir, appeared = start_run(tmp_path, started)
    try:
        time.sleep(2.5)
        os.killpg(proc.pid, signal.SIGKILL)
        killed = time.monotonic()
        proc.communicate(timeout=30)
    finally:
        proc.kill()
    ran_s = killed - appeared  # the loop started after its socket appeared: this over-states what ran
    _, _, before = read_run(run_dir / "run.mcap")
    assert not before["complete"]
    done = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "recover", str(run_dir)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "recovered" in done.stdout and "lost" in done.stdout
    samples, events, meta = read_run(run_dir / "run.mcap")
    assert meta["complete"] and meta["stop"]["reason"].startswith("fail: the run did not close")
    last_t = float(samples["t_s"][-1])
    assert ran_s - last_t <= LOSS_BOUND_S, f"ran ≤ {ran_s:.2f} s, recovered up to {last_t:.2f} s"
    assert meta["recovered"]["periods"] == len(samples)
    planned = meta["recovered"]["planned_periods"]  # counted against the campaign, not the files' times
    assert planned > len(samples) and meta["recovered"]["missing_periods"] == planned - len(samples)
    rerun_checks(run_dir)
    again = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "recover", str(run_dir)], capture_output=True,
                           text=True, timeout=120)
    assert again.returncode == 0 and "left as it is" in again.stdout


def test_unwritable_log_folder_is_refused_before_the_run(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    proc = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "run", str(FAULTS_CAMPAIGN), "--out", str(blocked / "logs"),
                           "--quiet"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "not writable" in proc.stderr


def test_too_little_free_space_is_refused_before_the_run(tmp_path, monkeypatch):
    import shutil

    from vdlm_hil.run import runner as run

    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10 << 30, 10 << 30, 50 << 20))
    with pytest.raises(run.LogFolderError, match=r"50 MiB free, the run needs 102 MiB") as info:
        run.execute(load_campaign(FAULTS_CAMPAIGN), out=tmp_path / "logs", logs=False)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


def test_a_sink_failing_mid_run_stops_the_run_safely(tmp_path, monkeypatch):
    """The disk filling up during a run with the sinks in the recorder's thread (simulated pacing; the
    logger process's case is in tests/test_realtime.py): the MCAP sink's write raises ENOSPC; the run
    stops with the valve safe and says why, and the other file is finished. The first batch fails: in
    simulated time the loop holds the interpreter lock for most of the recorder's thread's time, so a
    later batch may come only after the run's end."""
    import errno

    from vdlm_hil.recording import mcap_log

    from vdlm_hil.run import runner as run

    original = mcap_log.McapSink.write
    calls = [0]

    def failing(self, samples, events):
        calls[0] += 1
        if calls[0] > 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        original(self, samples, events)

    monkeypatch.setattr(mcap_log.McapSink, "write", failing)
    campaign = load_campaign(long_campaign(tmp_path))
    result = run.execute(campaign, out=tmp_path / "logs", pacing="simulated")
    assert result.summary["stop_reason"].startswith("log write failed: McapSink: OSError")
    # stopped, not run out (the step is 30 s); in simulated time the loop runs several times faster than the
    # wall clock and the recorder's thread waits for the interpreter lock behind it, so how far the loop got
    # before it saw the failure varies (16.6 s seen once): only "before the end" is this test's to judge
    assert result.exit_code == 3 and result.summary["loop_time_s"] < 29.0, (result.summary["loop_time_s"],
                                                                            result.summary["wall_time_s"])
    done = subprocess.run([rerun_cli(), "rrd", "verify", str(result.run_dir / "run.rrd")], capture_output=True, text=True)
    assert done.returncode == 0
