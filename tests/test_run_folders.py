"""Run folders: made atomically, never shared; two runs started at the same instant get their own
folders and files that verify with rerun's own tools."""

import subprocess
import sys
import threading
from datetime import datetime, timezone

import pytest

from vdlm_hil.recording.recover import rerun_cli
from vdlm_hil.run.folders import make_run_dir
from campaign_texts import HOLD_100, campaign, step

SHORT = campaign("twin", step(duration_s=0.2, criteria=f"hold_within = {HOLD_100}\n"))


def test_runs_in_the_same_second_race_for_folders_and_each_gets_its_own(tmp_path):
    """Eight threads make a run folder for one campaign at the same second, released together: eight
    folders, the first name and -2 … -8, each made by exactly one of them."""
    now = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)
    start, made = threading.Barrier(8), []

    def one():
        start.wait()
        made.append(make_run_dir(tmp_path, "Twin run", now))

    threads = [threading.Thread(target=one) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    base = "20260102T030405Z-twin-run"
    assert sorted(p.name for p in made) == sorted([base] + [f"{base}-{k}" for k in range(2, 9)])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in made)


@pytest.mark.slow
def test_two_runs_started_at_the_same_instant_get_two_folders_that_verify(tmp_path):
    """Two `vdlm-hil run` processes on one campaign and one log folder, started together: both pass,
    two run folders, and their run.rrd and run.mcap pass `rerun rrd verify` and `rerun mcap check`."""
    campaign = tmp_path / "twin.toml"
    campaign.write_text(SHORT)
    out = tmp_path / "logs"
    argv = [sys.executable, "-m", "vdlm_hil.cli", "run", str(campaign), "--out", str(out), "--quiet"]
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    folders = sorted(out.iterdir())
    assert len(folders) == 2
    said = {line.removeprefix("run folder: ") for stdout, _ in results for line in stdout.splitlines()
            if line.startswith("run folder: ")}
    assert said == {str(f) for f in folders}  # each process names its own folder
    rerun = rerun_cli()
    for folder in folders:
        for args in (("rrd", "verify", folder / "run.rrd"), ("mcap", "check", folder / "run.mcap")):
            check = subprocess.run([rerun, *map(str, args)], capture_output=True, text=True, timeout=120)
            assert check.returncode == 0, (args, check.stdout[-2000:], check.stderr[-2000:])
