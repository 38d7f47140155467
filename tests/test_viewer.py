"""`vdlm-hil run --viewer`: a viewer that cannot be reached, or one that is served, never holds the run
(the old sink blocked for ever in its gRPC shutdown); both files pass rerun's own checks."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from vdlm_hil.recording.recover import rerun_cli
from vdlm_hil.recording.rerun_log import VIEWER_CLOSE_TIMEOUT_S
from campaign_texts import campaign, step

pytestmark = pytest.mark.slow  # four runs beside a viewer and a baseline run: ~70 s

CAMPAIGN = campaign("viewer", step(duration_s=1.0))
MARGIN_S = VIEWER_CLOSE_TIMEOUT_S + 6.0
"""What a viewer may add to a run: the close's bounded wait, plus the shared machine's variation
between two runs of the same command (seen up to ~3 s when neighbours start their suites)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(tmp_path, *extra) -> tuple[subprocess.CompletedProcess, float]:
    path = tmp_path / "viewer.toml"
    path.write_text(CAMPAIGN)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "run", str(path), "--out", str(tmp_path / "logs"),
                           "--quiet", *extra], capture_output=True, text=True, timeout=300)
    return proc, time.monotonic() - t0


def verified(proc):
    """Both files of the run the output names pass `rerun rrd verify` and `rerun mcap` can read the MCAP."""
    from pathlib import Path

    from vdlm_hil.recording.mcap_log import read_run

    run_dir = Path(proc.stdout.strip().splitlines()[-1].removeprefix("run folder: "))
    check = subprocess.run([rerun_cli(), "rrd", "verify", str(run_dir / "run.rrd")], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    samples, _, meta = read_run(run_dir / "run.mcap")
    assert meta["complete"] and meta["stop"]["reason"] == "completed" and len(samples) == 1000
    return run_dir


class Baseline:
    """The same run without a viewer: the wall time a viewer run is judged against. Measured once
    per module, and again (the baseline, never the viewer's run) where a viewer run took longer
    than the first figure allows: the shared machine's pace changes within minutes (the same
    command 14 s, then 25 s under other suites' load)."""

    def __init__(self, factory):
        self.factory, self.walls = factory, []
        self.measure()

    def measure(self) -> float:
        proc, wall = run(self.factory.mktemp("baseline"))
        assert proc.returncode == 0, proc.stderr
        self.walls.append(wall)
        return wall

    def ends_in_time(self, wall: float) -> None:
        """`wall` within `MARGIN_S` of the baseline as it was then, or as it is now."""
        if wall < self.walls[0] + MARGIN_S or wall < self.measure() + MARGIN_S:
            return
        raise AssertionError(f"the run took {wall:.1f} s, the same run without a viewer {self.walls} s")


@pytest.fixture(scope="module")
def baseline_s(tmp_path_factory):
    return Baseline(tmp_path_factory)


def test_unreachable_viewer_is_one_line_and_the_run_ends_in_time(tmp_path, baseline_s):
    """Nothing listens at --viewer-url: one line on stderr, the run passes within the margin, files good."""
    proc, wall = run(tmp_path, "--viewer-url", f"rerun+http://127.0.0.1:{free_port()}/proxy")
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if "viewer" in ln]
    assert len(lines) == 1 and "records to its files only" in lines[0], proc.stderr
    baseline_s.ends_in_time(wall)
    verified(proc)


def test_spawned_viewer_that_cannot_start_is_one_line(tmp_path, baseline_s):
    """--viewer on a machine where the viewer cannot open a window (no display here): it exits, the
    line says why, the run goes on. Where a display exists the viewer opens and the run ends in time."""
    proc, wall = run(tmp_path, "--viewer", "--viewer-port", str(free_port()))
    assert proc.returncode == 0, proc.stderr
    assert len([ln for ln in proc.stderr.splitlines() if "viewer" in ln]) <= 1, proc.stderr
    baseline_s.ends_in_time(wall)
    verified(proc)


@pytest.mark.parametrize("how", ["--viewer-url", "--viewer"])
def test_served_viewer_gets_the_run_and_the_run_ends_in_time(tmp_path, baseline_s, how):
    """A headless viewer server (`rerun --serve-grpc`) at --viewer-url, or on the port --viewer would
    spawn one on (the spawned viewer hands over to it and exits 0): no complaint, the run ends in time."""
    port = free_port()
    server = subprocess.Popen([rerun_cli(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        args = (how, f"rerun+http://127.0.0.1:{port}/proxy") if how == "--viewer-url" else (how, "--viewer-port", str(port))
        proc, wall = run(tmp_path, *args)
    finally:  # the whole group: `rerun` is a wrapper whose viewer binary would outlive it
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert "viewer" not in proc.stderr, proc.stderr
    baseline_s.ends_in_time(wall)
    verified(proc)
