"""The run's rerun recording: verified by rerun's own tool, one row per sample on every series, the
linkage drawn at the display rate with the mechanism's true link lengths, model series beside it."""

import math
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from log_streams import synthetic_samples

from vdlm_hil.recording.channels import GROUPS
from vdlm_hil.recording.recover import recover_rrd
from vdlm_hil.recording.recover import rerun_cli as rerun_executable
from vdlm_hil.recording.rerun_log import (FIG8_ROWS, LOOP_PANELS, MODEL, RerunSink, default_blueprint, entity, linkage_parts,
                                linkage_strips, write_model_recording)
from vdlm_hil.run.samples import Event

RERUN = rerun_executable()


def rerun_cli(*args) -> str:
    out = subprocess.run([RERUN, *map(str, args)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    return out.stdout + out.stderr


DATA = ("Scalars:scalars", "LineStrips2D:strips", "TextLog:text", "TextDocument:text")


def rows_per_entity(path) -> Counter:
    """Rows of data (series values, strips, texts; not styles) per entity, from `rerun rrd print -v`."""
    rows = Counter()
    text = rerun_cli("rrd", "print", "-v", path)
    for n, path_, columns in re.findall(r"with (\d+) rows .*? - (/\S+) - data columns: \[(.*)\]", text):
        if any(f"@{d}" in columns for d in DATA):
            rows[path_] += int(n)
    return rows


@pytest.fixture(scope="module")
def recording(kin, tmp_path_factory):
    """2 s of synthetic samples in 50-record batches, three events."""
    path = tmp_path_factory.mktemp("logs") / "run-rr" / "run.rrd"
    sink = RerunSink(path, kin)
    sink.open({"run_id": "run-rr", "backend": "sim"})
    for start in range(0, 2000, 50):
        events = [Event(start * 1e-3, "phase", f"step {start // 1000}", step=start // 1000)] if start % 1000 == 0 else []
        if start == 1500:
            events.append(Event(1.5, "alarm", "cap pressure above 9 MPa", channel="actuator1_cap_pa", value=9.1e6))
        sink.write(synthetic_samples(50, start), events)
    sink.close("completed")
    return path


def test_rrd_verify_passes(recording):
    assert "verified without error" in rerun_cli("rrd", "verify", recording)


def test_one_row_per_sample_on_every_series(recording):
    rows = rows_per_entity(recording)
    for g in GROUPS:
        for f in g.fields:
            assert rows[entity(f.name)] == 2000, f.name
    # linkage at ~30 Hz: 2 s of data gives 60 ± 1 frames
    assert abs(rows["/measured/linkage"] - 60) <= 1
    assert rows["/events"] == 3 + 1  # the stop is logged too
    assert rows["/run/start"] == rows["/run/stop"] == 1


def test_linkage_strips_keep_the_link_lengths(kin):
    """Each rocker, coupler side and DAM link keeps its length over frames at different displacements
    (the strips are the kinematic solution, drawn in the world frame)."""
    cam = np.array([0.0, -0.7, -2.1])
    l14 = np.array([kin.proto.motor.l14_full_m, 0.135, kin.proto.motor.l14_half_m])
    strips = linkage_strips(kin, cam, l14)
    parts = linkage_parts(kin)
    assert strips.shape == (3, len(parts))

    def length(points):
        return float(np.hypot(*(points[1] - points[0])))

    for k in range(3):
        rockers = [s for s, p in zip(strips[k], parts) if p == "rocker"]
        couplers = [s for s, p in zip(strips[k], parts) if p == "coupler"]
        assert len(rockers) == len(couplers) == kin.n_modules
        for r, c in zip(rockers, couplers):
            assert length(r) == pytest.approx(kin.l4, abs=1e-9)
            assert length(c[:2]) == pytest.approx(kin.l3, abs=1e-9)  # rocker joint → wrist pin
            assert length(c[1:3]) == pytest.approx(kin.l5, abs=1e-9)  # wrist pin → roller
    # modules are 72° apart: the rocker pivots of module 0 and 1 at the same radius, turned by 2π/5
    pivots = [s[0] for s, p in zip(strips[0], parts) if p == "rocker"]
    z0, z1 = complex(*pivots[0]), complex(*pivots[1])
    assert abs(z1) == pytest.approx(abs(z0), rel=1e-12)
    assert np.angle(z1 / z0) == pytest.approx(2 * np.pi / 5, abs=1e-9)


def test_model_recording_joins_the_run(recording, kin):
    """A model recording has the run's recording id, passes verify, and merges into one store."""
    t = np.arange(0, 2.0, 0.005)
    model = write_model_recording(recording.parent, {"cylinder_pa": (t, 2e7 + 1e6 * np.sin(t)), "force_n": (t, 0 * t)},
                                  kin=kin, linkage=(t[:4], -4.19 * t[:4], np.full(4, 0.13)))
    rerun_cli("rrd", "verify", model)
    rows = rows_per_entity(model)
    assert rows[entity("cylinder_pa", MODEL)] == len(t) and rows["/model/linkage"] == 4
    ids = set(re.findall(r'StoreId\(\s*Recording,\s*"vdlm-hil",\s*"([^"]+)"', rerun_cli("rrd", "print", recording, model)))
    assert ids == {"run-rr"}
    merged = recording.parent / "merged.rrd"
    with open(merged, "wb") as f:
        subprocess.run([RERUN, "rrd", "merge", recording, model], stdout=f, check=True, timeout=120)
    rows = rows_per_entity(merged)
    assert rows[entity("cylinder_pa")] == 2000 and rows[entity("cylinder_pa", MODEL)] == len(t)


def test_model_series_must_be_sample_fields(tmp_path):
    with pytest.raises(ValueError, match="cylinder_pressure"):
        write_model_recording(tmp_path, {"cylinder_pressure": ([0.0], [1.0])})


def test_blueprint_shows_fig8_rows_with_model_slots():
    """Every panel's field is a logged series, and each Fig 8 row has its /model twin in view."""
    for _, fields in FIG8_ROWS + LOOP_PANELS:
        for f in fields:
            assert entity(f).startswith("/measured/") and entity(f, MODEL).startswith("/model/")
    assert [title for title, _ in FIG8_ROWS] == ["piston position", "cylinder pressure", "cap/rod pressures",
                                                 "displacement", "actuator force"]
    default_blueprint()  # builds


def test_live_stream_reaches_a_running_viewer_server(kin, tmp_path):
    """`connect`: a headless rerun server on 127.0.0.1 (`rerun --bind 127.0.0.1 --port P --save`)
    receives the same series the file gets."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    live = tmp_path / "live.rrd"
    server = subprocess.Popen([RERUN, "--bind", "127.0.0.1", "--port", str(port), "--save", str(live)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # until it listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        sink = RerunSink(tmp_path / "run-live" / "run.rrd", kin, connect=f"rerun+http://127.0.0.1:{port}/proxy")
        sink.open({})
        for start in range(0, 500, 50):
            sink.write(synthetic_samples(50, start), [])
        sink.close("completed")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and rows_per_entity_lenient(live)[entity("cylinder_pa")] < 500:
            time.sleep(0.2)
    finally:  # the whole group: `rerun` is a wrapper whose server binary outlived it (one left per suite run)
        os.killpg(server.pid, signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:  # seen once under load: the server kept running after SIGINT;
            os.killpg(server.pid, signal.SIGKILL)  # what it saved by then is judged below, as after a clean exit
            server.wait(timeout=30)
        _wait_for_group(server.pid)
    assert rows_per_entity(live)[entity("cylinder_pa")] == 500 == rows_per_entity(sink.path)[entity("cylinder_pa")]


def _wait_for_group(pgid: int, timeout_s: float = 30.0) -> None:
    """Until no process of the group is left (SIGKILL at the timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        if time.monotonic() > deadline:
            os.killpg(pgid, signal.SIGKILL)
            deadline = math.inf
        time.sleep(0.1)


def rows_per_entity_lenient(path) -> Counter:
    """rows_per_entity of a file still being written (none yet if it cannot be read)."""
    try:
        return rows_per_entity(path)
    except (AssertionError, FileNotFoundError):
        return Counter()


KILLED = """
import os, signal, sys
sys.path.insert(0, {tests!r})
from log_streams import synthetic_samples
from vdlm_hil.recording.rerun_log import RerunSink
sink = RerunSink.from_parameters({path!r})
sink.open({{}})
for start in range(0, 3000, 50):
    sink.write(synthetic_samples(50, start), [])
sink.rec.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_recover_rewrites_a_killed_recording(tmp_path):
    """A recording whose process was SIGKILLed has no footer (verify refuses it); recover rewrites
    it with rerun's own tool and keeps every row it had."""
    path = tmp_path / "run-killed" / "run.rrd"
    script = KILLED.format(tests=str(Path(__file__).parent), path=str(path))
    subprocess.run([sys.executable, "-c", script], timeout=120)
    assert subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True).returncode != 0
    before = rows_per_entity(path)
    line, changed = recover_rrd(path)
    assert changed and "verifies" in line
    rerun_cli("rrd", "verify", path)
    after = rows_per_entity(path)
    assert after[entity("cylinder_pa")] == before[entity("cylinder_pa")] == 3000
