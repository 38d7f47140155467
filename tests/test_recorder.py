"""The recorder: every record reaches every sink once and in order, losses and sink failures are
counted and reported as events, a run of the simulated rig leaves files that rerun's and MCAP's own
tools accept, and a process killed mid-run loses at most about one second of its MCAP."""

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from log_streams import run_sim, synthetic_samples
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from plant.rig import Rig
from vdlm_hil.cli import main
from vdlm_hil.recording.channels import EVENTS_TOPIC, GROUPS
from vdlm_hil.recording.mcap_log import McapSink, read_run
from vdlm_hil.recording.recorder import Recorder
from vdlm_hil.recording.recover import rerun_cli
from vdlm_hil.recording.rerun_log import RerunSink
from vdlm_hil.run.samples import SAMPLE_DTYPE, Event, EventLog, SampleRing

ROOT = Path(__file__).resolve().parents[1]
RERUN = rerun_cli()


class ListSink:
    """Keeps what it is given."""

    def __init__(self, fail_on_write: int | None = None):
        self.metadata, self.batches, self.events, self.reason = None, [], [], None
        self.fail_on_write = fail_on_write
        self.writes = 0

    def open(self, metadata):
        self.metadata = metadata

    def write(self, samples, events):
        self.writes += 1
        if self.fail_on_write is not None and self.writes >= self.fail_on_write:
            raise OSError(28, "No space left on device")
        self.batches.append(samples)
        self.events.extend(events)

    def close(self, stop_reason):
        self.reason = stop_reason

    @property
    def samples(self):
        return np.concatenate(self.batches) if self.batches else np.zeros(0, SAMPLE_DTYPE)


def produce(ring, events, n, pace_s=0.0, batch=10):
    """The loop's side: fill and commit n records (in bursts of `batch` every pace_s)."""
    for start in range(0, n, batch):
        for rec in synthetic_samples(min(batch, n - start), start):
            ring.buffer[ring.count % ring.capacity] = rec  # what filling ring.slot() field by field leaves
            ring.commit()
        if start % 500 == 0:
            events.append(Event(start * 1e-3, "phase", f"at {start}"))
        if pace_s:
            time.sleep(pace_s)


def test_every_record_once_in_order_while_the_loop_runs():
    ring, events = SampleRing(capacity=4096), EventLog()
    sink = ListSink()
    rec = Recorder(ring, events, [sink], period_s=0.01)
    rec.start({"run_id": "x"})
    producer = threading.Thread(target=produce, args=(ring, events, 3000, 0.002))
    producer.start()
    producer.join()
    report = rec.stop("completed")
    got = sink.samples
    assert np.array_equal(got["period"], np.arange(3000))
    assert got.tobytes() == synthetic_samples(3000).tobytes()  # bit for bit
    assert [e.cause for e in sink.events] == [f"at {k}" for k in range(0, 3000, 500)]
    assert sink.metadata == {"run_id": "x"} and sink.reason == "completed"
    assert report.samples == 3000 and report.lost == 0 and not report.errors
    assert max(len(b) for b in sink.batches) <= rec.slice_samples


def test_records_lost_when_the_ring_laps_are_counted_and_reported():
    """A recorder that falls a ring's capacity behind loses the oldest records, counts them, and
    says so on the events channel; what it does hand on has no duplicates. The ring hands out
    capacity - 1 records: the last slot is the one the producer fills next."""
    ring, events = SampleRing(capacity=64), EventLog()
    sink = ListSink()
    rec = Recorder(ring, events, [sink], period_s=10.0)  # drains only at the stop
    rec.start({})
    produce(ring, events, 1000)
    report = rec.stop("completed")
    assert report.lost == 1000 - 63 == rec.lost
    assert np.array_equal(sink.samples["period"], np.arange(1000 - 63, 1000))
    lost = [e for e in events.all() if e.kind == "log_lost"]
    assert len(lost) == 1 and "937 records lost" in lost[0].cause and lost[0].t_s == pytest.approx(0.937)


def test_a_failing_sink_is_dropped_and_reported_the_others_go_on():
    ring, events = SampleRing(), EventLog()
    good, bad = ListSink(), ListSink(fail_on_write=3)
    rec = Recorder(ring, events, [bad, good], period_s=0.01, slice_samples=100)
    rec.start({})
    produce(ring, events, 1000, 0.001)
    report = rec.stop("completed")
    assert len(good.samples) == 1000 and good.reason == "completed"
    assert set(report.errors) == {"ListSink#1"} and "No space left on device" in report.errors["ListSink#1"]
    assert len(bad.batches) == 2 and bad.reason.startswith("fail: OSError")  # its third write failed
    assert bad.samples.tobytes() == good.samples[:len(bad.samples)].tobytes()
    faults = [e for e in good.events if e.kind == "fault"]
    assert len(faults) == 1 and "stopped logging" in faults[0].cause and "No space left" in faults[0].cause


def test_a_sink_that_cannot_open_stops_the_start(tmp_path):
    class Broken(ListSink):
        def open(self, metadata):
            raise PermissionError(13, "Permission denied", str(tmp_path / "run.mcap"))

    first = ListSink()
    rec = Recorder(SampleRing(), EventLog(), [first, Broken()])
    with pytest.raises(PermissionError):
        rec.start({})
    assert first.reason.startswith("fail: Broken could not open")


@pytest.fixture(scope="module")
def sim_run(proto, kin, tmp_path_factory):
    """2 s of the simulated rig at 1 kHz (100 % → 50 %) recorded to both files."""
    folder = tmp_path_factory.mktemp("logs") / "sim-run"
    ring, events = SampleRing(), EventLog()
    metadata = {"run_id": "sim-run", "backend": "sim", "bus": "", "rig": {"speed_rpm": 40.0, "delta_p_pa": 5e6},
                "campaign": None, "software_version": "test", "host": "ci", "calibration": {"actuator1_cap": {"scale_pa": 1.0}}}
    rec = Recorder(ring, events, [McapSink(folder / "run.mcap"), RerunSink(folder / "run.rrd", kin)])
    rec.start(metadata)
    rig = Rig(proto, speed_rpm=40.0, delta_p_pa=5e6, kin=kin, seed=3)
    run_sim(rig, 2000, ring, events, proto.motor.l14_half_m - proto.servo.actuator_retracted_l14_m)
    report = rec.stop("completed")
    return folder, ring, events, metadata, report


def test_sim_run_files_pass_the_tools(sim_run):
    folder, *_ = sim_run
    for args in (["rrd", "verify", folder / "run.rrd"], ["mcap", "check", folder / "run.mcap"]):
        out = subprocess.run([RERUN, *map(str, args)], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]


def test_sim_run_mcap_holds_every_sample_and_event(sim_run):
    """Per-channel counts equal the samples the loop produced, log times strictly increase (events: never decrease), the
    metadata is all there, the alarm and the phase change are on the events channel with their cause."""
    folder, ring, events, metadata, report = sim_run
    assert report.samples == ring.count == 2000 and report.lost == 0 and not report.errors
    with open(folder / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == {g.topic: 2000 for g in GROUPS} | {EVENTS_TOPIC: 2}
        last: dict[str, int] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == EVENTS_TOPIC:  # two events may share a period
                assert message.log_time >= last.get(channel.topic, -1)
            else:
                assert message.log_time > last.get(channel.topic, -1)
            last[channel.topic] = message.log_time
    samples, got_events, meta = read_run(folder / "run.mcap")
    assert samples.tobytes() == ring.buffer[:2000].tobytes()  # bit for bit, NaNs included
    assert {k: meta[k] for k in metadata} == metadata
    assert meta["stop"]["exit_status"] == "success" and meta["complete"]
    kinds = {e.kind: e for e in got_events}
    assert kinds["phase"].cause.startswith("step 0") and kinds["alarm"].cause == "stroke error above 5 mm"
    assert kinds["alarm"].channel == "actuator_stroke_m" and np.isfinite(kinds["alarm"].value)


def test_logger_process_writes_what_the_thread_writes(tmp_path):
    """process=True: the same MCAP content from sink factories run in a child process, and a
    recording that rerun verifies."""
    ring, events = SampleRing(), EventLog()
    rec = Recorder(ring, events, [partial(McapSink, tmp_path / "child" / "run.mcap"),
                                  partial(RerunSink.from_parameters, tmp_path / "child" / "run.rrd")], process=True)
    rec.start({"run_id": "child"})
    produce(ring, events, 2000, 0.001, batch=20)
    report = rec.stop("completed")
    assert report.samples == 2000 and not report.errors and report.write_s["McapSink"] > 0
    samples, got_events, meta = read_run(tmp_path / "child" / "run.mcap")
    assert samples.tobytes() == synthetic_samples(2000).tobytes()
    assert [e.cause for e in got_events] == [f"at {k}" for k in range(0, 2000, 500)]
    assert meta["complete"] and meta["stop"]["reason"] == "completed"
    out = subprocess.run([RERUN, "rrd", "verify", str(tmp_path / "child" / "run.rrd")], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]


class AffinitySink:
    """Writes, as it closes, the CPUs each thread of its process may run on (one line per thread)."""

    def __init__(self, path):
        self.path = path

    def open(self, metadata):
        pass

    def write(self, samples, events):
        pass

    def close(self, stop_reason):
        lines = []
        for tid in os.listdir(f"/proc/{os.getpid()}/task"):
            try:
                lines.append(f"{tid} {sorted(os.sched_getaffinity(int(tid)))}")
            except ProcessLookupError:  # ended meanwhile (rerun's, as its sink closed: seen under load)
                pass
        self.path.write_text("\n".join(lines))


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2 or not Path("/proc/self/task").is_dir(),
                    reason="needs two CPUs and Linux's /proc")
def test_every_thread_of_the_logger_process_stays_off_the_loops_cpu(tmp_path):
    """Started from a thread pinned to one CPU (the loop's) with `cpus` another, every thread of the
    logger process, rerun's and those its imports start, may run only on `cpus`. At nice 0: at its
    shipped nice 19 the load generator starved the child's close past the report's 120 s (no threads.txt)."""
    loop_cpu, logger_cpu = sorted(os.sched_getaffinity(0))[-1], sorted(os.sched_getaffinity(0))[0]
    own = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {loop_cpu})
    try:
        rec = Recorder(SampleRing(), EventLog(), [partial(RerunSink.from_parameters, tmp_path / "run.rrd"),
                                                  partial(AffinitySink, tmp_path / "threads.txt")],
                       process=True, cpus=(logger_cpu,), nice=0)
        rec.start({})
        assert os.sched_getaffinity(0) == {loop_cpu}  # the caller is back where it was
        report = rec.stop("completed")
        assert not report.errors, report.errors
    finally:
        os.sched_setaffinity(0, own)
    threads = (tmp_path / "threads.txt").read_text().splitlines()
    assert len(threads) >= 3, threads  # rerun's threads among them
    assert all(line.endswith(f" [{logger_cpu}]") for line in threads), threads


def test_a_killed_logger_process_stops_the_run_with_its_exit_code(tmp_path):
    """SIGKILL of the logger process mid-run: within a few drains the recorder's flag says the logger
    process ended, with its exit code (-9), whether the next send or the next poll notices first."""
    import multiprocessing

    ring, events = SampleRing(), EventLog()
    rec = Recorder(ring, events, [partial(McapSink, tmp_path / "run.mcap")], process=True)
    earlier = set(multiprocessing.active_children())  # an earlier test's logger may still be exiting under load
    rec.start({})
    produce(ring, events, 200, 0.001, batch=20)
    (child,) = [p for p in set(multiprocessing.active_children()) - earlier if p.name == "vdlm-hil logger"]
    os.kill(child.pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while not rec.failed.is_set() and time.monotonic() < deadline:
        produce(ring, events, 20, 0.001, batch=20)
    report = rec.stop("completed")
    assert rec.failed.reason == "log write failed: logger process: ended (exit code -9); records since lost"
    assert report.errors["logger process"].startswith("ended (exit code -9)")


def test_logger_process_reports_a_sink_that_cannot_open(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    rec = Recorder(SampleRing(), EventLog(), [partial(McapSink, blocker / "run.mcap")], process=True)
    with pytest.raises(OSError):  # the run folder's parent is a file
        rec.start({})


CHILD = """
import sys, time
from functools import partial
sys.path.insert(0, {tests!r})
from log_streams import synthetic_samples
from vdlm_hil.recording.mcap_log import McapSink
from vdlm_hil.recording.recorder import Recorder
from vdlm_hil.run.samples import EventLog, SampleRing
if __name__ == "__main__":
  ring, events = SampleRing(), EventLog()
  sink = partial(McapSink, {path!r}) if {process!r} else McapSink({path!r})
  rec = Recorder(ring, events, [sink], process={process!r})
  rec.start({{"run_id": "killed"}})
  block = synthetic_samples(60000)
  t0 = time.monotonic()
  last_report = 0.0
  while True:  # 1 kHz on the wall clock: commit what is due, ~1 ms sleeps
    due = min(int((time.monotonic() - t0) * 1000), len(block))
    while ring.count < due:
        ring.buffer[ring.count % ring.capacity] = block[ring.count]
        ring.commit()
    if time.monotonic() - last_report >= 0.02:
        print(ring.count, ring.count - rec.behind, flush=True)  # committed, and handed to the sinks (a lower bound)
        last_report = time.monotonic()
    time.sleep(0.001)
"""


def run_and_kill(tmp_path, process: bool) -> tuple[Path, int, int]:
    """Run the CHILD script with the recorder (in-thread or with its logger process) until ~3 s of
    records are committed, SIGKILL it; the MCAP path and the last counts it reported: records
    committed, and records the recorder had handed to its sinks (or the logger process) by then."""
    path = tmp_path / "killed" / "run.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(tests=str(ROOT / "tests"), path=str(path), process=process))
    child = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    committed = handed = 0
    deadline = time.monotonic() + 120
    try:
        while committed < 3000 and time.monotonic() < deadline:  # ~3 s of run
            line = child.stdout.readline()
            if not line:
                break
            committed, handed = map(int, line.split())
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    assert committed >= 3000, "the child did not run"
    return path, committed, handed


def test_killed_process_loses_at_most_about_a_second(tmp_path):
    """SIGKILL while logging at 1 kHz: NonSeekingReader reads every complete chunk; the periods read
    are gapless from 0 and at most 1 s (1000 records: the chunk being filled) short of what the
    recorder had handed to the sink when it was killed (on a loaded machine its thread lags the loop)."""
    path, committed, handed = run_and_kill(tmp_path, process=False)
    periods = {g.topic: [] for g in GROUPS}
    with open(path, "rb") as f, pytest.raises((McapError, struct.error)):  # no footer: the cut shows
        for _, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
            periods[channel.topic].append(json.loads(message.data)["period"])
            if channel.topic == "/timing" and len(periods["/timing"]) > 10 * committed:
                break
    for topic, got in periods.items():
        assert got == list(range(len(got))), topic
    read = len(periods["/timing"])
    assert handed - 1000 <= read <= committed + 20
    samples, _, meta = read_run(path)
    assert len(samples) == read and meta["stop"] is None and not meta["complete"]
    # vdlm-hil recover: a finished file with the same records, the cut one kept beside it
    assert main(["recover", str(path.parent)]) == 0
    recovered, _, meta2 = read_run(path)
    assert recovered.tobytes() == samples.tobytes() and meta2["complete"]
    assert meta2["uid"] == meta["uid"] and meta2["time_origin_ns"] == meta["time_origin_ns"]
    assert meta2["stop"]["exit_status"] == "fail" and "recovered" in meta2["stop"]["reason"]
    assert meta2["recovered"]["periods"] == read and (path.parent / "run.partial.mcap").exists()
    out = subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_killed_loop_process_leaves_a_finished_file(tmp_path):
    """SIGKILL of the loop's process only: its logger process sees the pipe close, writes what it
    had and finishes the file (footer, stop document "fail: …"): every record the recorder had
    handed to it is there, whatever was still in the pipe included. (What the recorder's thread had
    not drained yet is lost with the process: ~0.1 s on a quiet machine, more where load starves it.)"""
    path, committed, handed = run_and_kill(tmp_path, process=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the logger process finishes on its own
        try:
            samples, _, meta = read_run(path)
            if meta["complete"]:
                break
        except Exception:
            pass
        time.sleep(0.2)
    assert meta["complete"] and meta["stop"]["exit_status"] == "fail"
    assert "ended without stopping the recorder" in meta["stop"]["reason"]
    assert np.array_equal(samples["period"], np.arange(len(samples)))
    assert handed <= len(samples) <= committed + 20
