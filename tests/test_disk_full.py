"""Disk full at any moment of a run: before the logs open, in the middle of the steps, as the logs
close, at the summary; on sim and on can. Each time the valve goes safe, the run exits 3 with the
stop reason "log write failed: …", the summary and report are written (in the run folder, else in a
fallback folder the console names), the catalog has the run's row, and on can the bus is shut down.
(Before: exit 4, "internal error", summary.json empty, no report, no row, on can the bus left open.)

The full disk is a real one: a tmpfs mounted for the test (skipped where mount is refused), filled
at the moment asked for. `test_a_sink_raising_enospc_…` gives the same without a mount, on any
machine: the log sink and the summary's files raise ENOSPC themselves."""

import errno
import gc
import logging
import subprocess
import tempfile
from pathlib import Path

import pytest

from campaign_texts import campaign, can_steps
from vdlm_hil.catalog.store import Catalog
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.runner import execute
from vdlm_hil.strict_json import loads

DISK_MIB = 120
"""The test's file system: the default campaign's 6 s need 112 MiB free before the run (100 + 2 per s)."""


@pytest.fixture
def disk(tmp_path, monkeypatch):
    """A small tmpfs as the log folder (skipped where mount is refused), the fallback folder's base
    in the test's own folder; `disk.fill()` fills it to the last byte."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_MIB}m", "tmpfs", str(mnt)],
                          capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {(done.stderr or done.stdout).strip()}")
    spare = tmp_path / "tmp"
    spare.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(spare))
    try:
        yield Disk(mnt, spare)
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


class Disk:
    def __init__(self, root: Path, spare: Path):
        self.root, self.logs, self.spare = root, root / "logs", spare

    def fill(self) -> None:
        chunk = bytes(1 << 20)
        with open(self.root / "filler", "wb", buffering=0) as f:
            try:
                while True:
                    f.write(chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
        for size in (4096, 1):  # the last blocks
            try:
                with open(self.root / f"filler{size}", "wb", buffering=0) as f:
                    while True:
                        f.write(bytes(size))
            except OSError:
                pass


def fallback_summary(disk, result):
    """The summary the run wrote, from the fallback folder the summary names, checked against it."""
    s = result.summary
    where = Path(s["fallback"]["folder"])
    assert where.parent == disk.spare and s["fallback"]["run_folder"] == str(result.run_dir)
    doc = loads((where / "summary.json").read_text())
    assert doc["stop_reason"] == s["stop_reason"] and doc["exit_code"] == 3
    assert (where / "summary.md").read_text().startswith("# Run ") and (where / "report.html").stat().st_size > 1000
    assert not (result.run_dir / "summary.json").exists()  # no empty or cut file left in the full folder
    return doc


def catalog_row(result):
    with Catalog.open() as catalog:
        rows = [r for r in catalog.runs() if r["run_id"] == result.run_dir.name]
    assert len(rows) == 1
    return rows[0]


def on_call(monkeypatch, owner, name, n, then):
    """Call `then()` at the n-th call of owner.name (1-based), before the call itself."""
    original = getattr(owner, name)
    calls = [0]

    def wrapped(*args, **kwargs):
        calls[0] += 1
        if calls[0] == n:
            then()
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)


def assert_log_write_failed(result, capsys):
    s = result.summary
    assert result.exit_code == 3 and s["status"] == "aborted", s["stop_reason"]
    assert s["stop_reason"].startswith("log write failed: ") and "\n" not in s["stop_reason"]
    assert "No space left on device" in s["stop_reason"]
    stop = [e for e in result.events if e.kind == "stop"]
    assert stop and stop[-1].action == "safe_valve"
    err = capsys.readouterr().err
    assert "internal error" not in err
    return err


def test_disk_full_in_the_middle_of_the_steps_on_sim(disk, monkeypatch, capsys):
    from drivers.sim import SimDaq

    on_call(monkeypatch, SimDaq, "set_operating_point", 2, disk.fill)  # as step 2 begins
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=disk.logs)
    err = assert_log_write_failed(result, capsys)
    s = result.summary
    assert s["steps"][0]["status"] == "pass" and s["steps"][-1]["status"] == "not run"
    assert f"are in {s['fallback']['folder']}" in err
    fallback_summary(disk, result)
    row = catalog_row(result)
    assert row["stop_reason"] == s["stop_reason"] and row["folder"] == s["fallback"]["folder"]


def test_disk_full_before_the_logs_open_on_sim(disk, monkeypatch, capsys):
    """The folder made, then the disk full: the rig is never driven, every step "not run"."""
    import vdlm_hil.run.folders as folders

    make = folders.make_run_dir

    def make_then_fill(*args, **kwargs):
        run_dir = make(*args, **kwargs)
        disk.fill()
        return run_dir

    monkeypatch.setattr(folders, "make_run_dir", make_then_fill)
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=disk.logs)
    assert_log_write_failed(result, capsys)
    assert {st["status"] for st in result.summary["steps"]} == {"not run"} and not len(result.records)
    fallback_summary(disk, result)
    catalog_row(result)


@pytest.mark.slow
def test_disk_full_as_the_logs_close_on_sim(disk, monkeypatch, capsys):
    """Every step completed, then the files' ends cannot be written: not a passed run."""
    from vdlm_hil.recording.recorder import Recorder

    on_call(monkeypatch, Recorder, "stop", 1, disk.fill)
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=disk.logs)
    assert_log_write_failed(result, capsys)
    assert all(st["status"] == "pass" for st in result.summary["steps"])
    fallback_summary(disk, result)
    catalog_row(result)


@pytest.mark.slow
def test_disk_full_at_the_summary_on_sim(disk, monkeypatch, capsys):
    """The logs whole, the summary cannot be written in the run folder: its stop reason says so."""
    import vdlm_hil.run.summary_files as summary_files

    on_call(monkeypatch, summary_files, "write_files", 1, disk.fill)
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=disk.logs)
    assert_log_write_failed(result, capsys)
    assert result.summary["stop_reason"].startswith("log write failed: summary.json: No space left on device")
    fallback_summary(disk, result)
    assert catalog_row(result)["status"] == "aborted"


@pytest.mark.slow
def test_disk_full_in_the_middle_of_a_run_on_can(disk, monkeypatch, capsys, caplog, beside):
    """Over socketcand to the rig node's process, in real time (the sinks in the logger process, the
    bus trace in its child process): the same, and the bus shut down (no "SocketCanDaemonBus was not
    properly shut down")."""
    from drivers.can_daq import CanDaq
    from vdlm_hil.run.rig_command import start_rig_process

    backends = []
    configure = CanDaq._on_configure
    monkeypatch.setattr(CanDaq, "_on_configure", lambda self: (backends.append(self), configure(self))[1])
    on_call(monkeypatch, CanDaq, "set_operating_point", 2, disk.fill)
    path = disk.spare / "can.toml"  # two steps (2.5 s in real time: the less a loaded machine can stall it)
    path.write_text(campaign("can-disk", *can_steps(), tables="[safety]\nstale_periods = 20\n"))
    with caplog.at_level(logging.WARNING, logger="can"), start_rig_process() as node, beside:
        result = execute(load_campaign(path), backend="can", out=disk.logs, bus_options=node.daq_options)
        gc.collect()
    beside.judge_overruns(result.summary)  # a machine that cannot keep time aborts it before the disk fills
    assert_log_write_failed(result, capsys)
    assert backends and backends[0].bus._is_shutdown
    assert "not properly shut down" not in caplog.text
    fallback_summary(disk, result)
    catalog_row(result)


def test_a_sink_raising_enospc_stops_the_run_and_the_summary_falls_back(tmp_path, monkeypatch, capsys):
    """Without a mount: run.mcap's writer and the run folder's summary files raise ENOSPC themselves."""
    import vdlm_hil.run.summary_files as summary_files
    from vdlm_hil.recording.mcap_log import McapSink

    spare = tmp_path / "tmp"
    spare.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(spare))
    write = McapSink.write

    def full(self, samples, events):
        if len(samples) and samples["t_s"][-1] > 2.0:
            raise OSError(errno.ENOSPC, "No space left on device")
        write(self, samples, events)

    files = summary_files.write_files

    def full_in_the_run_folder(folder, summary, records):
        if folder.parent == tmp_path / "logs":
            raise OSError(errno.ENOSPC, "summary.json: No space left on device")
        files(folder, summary, records)

    monkeypatch.setattr(McapSink, "write", full)
    monkeypatch.setattr(summary_files, "write_files", full_in_the_run_folder)
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=tmp_path / "logs")
    assert_log_write_failed(result, capsys)
    assert result.summary["stop_reason"].startswith("log write failed: McapSink: OSError: [Errno 28]")
    where = Path(result.summary["fallback"]["folder"])
    assert where.parent == spare and loads((where / "summary.json").read_text())["exit_code"] == 3
    catalog_row(result)


def test_run_rrd_on_a_full_disk_is_an_error_and_rerun_is_left_whole(disk, kin):
    """run.rrd's writer meets the full disk: the sink's next write raises ENOSPC naming run.rrd, its
    close raises it again, and rerun's stream is torn down at once (rerun's own file writer left its
    stream's threads waiting for ever there, and the next garbage collection hung the process:
    `vdlm_hil.recording.rrd_pipe`). The teardown runs in a thread, so that a hang fails the test."""
    import threading

    from log_streams import synthetic_samples
    from vdlm_hil.recording.rerun_log import RerunSink

    sink = RerunSink(disk.root / "run-full" / "run.rrd", kin)
    sink.open({"run_id": "run-full", "backend": "sim"})
    sink.write(synthetic_samples(500), [])
    disk.fill()
    with pytest.raises(OSError) as raised:
        for start in range(500, 60_000, 500):  # the writer's next bytes meet the full disk
            sink.write(synthetic_samples(500, start), [])
            sink.rec.flush(timeout_sec=10)
    assert raised.value.errno == errno.ENOSPC and raised.value.filename.endswith("run.rrd")
    with pytest.raises(OSError, match="No space left on device"):
        sink.close("fail: disk full")
    done = threading.Event()

    def teardown():
        nonlocal sink
        del sink
        gc.collect()
        done.set()

    threading.Thread(target=teardown, daemon=True).start()
    assert done.wait(30), "rerun's stream did not come apart within 30 s"
