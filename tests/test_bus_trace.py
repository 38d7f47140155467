"""The bus trace written by its child process (drivers/bus_trace.py): every frame put arrives in the
file as it was (python-can's reader gives it back), the reading process runs no thread for it, a
killed reader still leaves a complete file, and a writer that does not keep up costs frames that are
counted, never a wait."""

import os
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from drivers import bus_trace
from drivers.bus_trace import TraceRecorder
from drivers.daq import DaqError


def frames():
    """Received and sent, standard and extended, an error frame, a short and an empty payload."""
    t = 1_700_000_000.0
    return [can.Message(timestamp=t + 1e-3, arbitration_id=0x101, is_extended_id=False, data=bytes(range(8)), is_rx=True,
                        channel="can0"),
            can.Message(timestamp=t + 2e-3, arbitration_id=0x080, is_extended_id=False, data=b"\x01\x02", is_rx=False),
            can.Message(timestamp=t + 3e-3, arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\xff" * 8, is_rx=True,
                        channel="can0"),
            can.Message(timestamp=t + 4e-3, arbitration_id=0x20000080, is_error_frame=True, is_extended_id=True,
                        data=b"\x00", is_rx=True, channel="can0"),
            can.Message(timestamp=t + 5e-3, arbitration_id=0x701, is_extended_id=False, data=b"", is_rx=True,
                        channel="can0")]


def fields(msg: can.Message) -> tuple:
    return (msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, msg.is_remote_frame, msg.is_rx,
            msg.dlc, bytes(msg.data), msg.channel)


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_every_frame_put_is_in_the_file_and_no_thread_writes_it(tmp_path, suffix):
    """The file reads back exactly as one that python-can's writer made from the same frames in this
    process (each format's own conventions, error frames and ASC's relative times, included)."""
    path, reference = tmp_path / f"bus{suffix}", tmp_path / f"reference{suffix}"
    sent = frames() * 400  # 2000 frames: several hand-overs of FLUSH_BYTES
    threads = threading.active_count()
    trace = TraceRecorder(path, "can0")
    for msg in sent:
        trace.put(msg)
    assert threading.active_count() == threads  # the writer is a process, not a thread of this one
    trace.close()
    writer = can.Logger(str(reference))
    for msg in sent:
        writer.on_message_received(msg)
    writer.stop()
    back, expected = list(can.LogReader(str(path))), list(can.LogReader(str(reference)))
    assert len(back) == len(sent) and [fields(m) for m in back] == [fields(m) for m in expected]


def test_a_killed_reader_leaves_a_complete_file(tmp_path):
    """The process putting frames is killed: the child sees its pipe close and finishes the file."""
    path = tmp_path / "bus.blf"
    code = ("import sys, time, can\n"
            "from drivers.bus_trace import TraceRecorder\n"
            f"trace = TraceRecorder({str(path)!r}, 'can0')\n"
            "for k in range(3000):\n"
            "    trace.put(can.Message(timestamp=k * 1e-3, arbitration_id=0x101, data=bytes(8), is_rx=True))\n"
            "trace._flush()\n"
            "print(trace._proc.pid, flush=True)\n"
            "time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline())
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    back = list(can.LogReader(str(path)))  # a BLF without its last container or header update fails here
    assert len(back) >= 1000  # what had reached the pipe, in order
    assert [m.timestamp for m in back] == pytest.approx([k * 1e-3 for k in range(len(back))], abs=1e-9)


def test_a_writer_that_does_not_keep_up_costs_counted_frames_not_a_wait(tmp_path, monkeypatch):
    monkeypatch.setattr(bus_trace, "MAX_PENDING_BYTES", 100_000)
    trace = TraceRecorder(tmp_path / "bus.blf", "can0")
    os.kill(trace._proc.pid, signal.SIGSTOP)  # the writer gets no CPU
    try:
        msg = frames()[0]
        t0 = time.perf_counter()
        for _ in range(20_000):  # ~460 kB: more than the pipe and the pending bound hold
            trace.put(msg)
        took = time.perf_counter() - t0
    finally:
        os.kill(trace._proc.pid, signal.SIGCONT)
    assert trace.lost > 0 and took < 5.0  # ~2 µs a frame here: nothing waited for the stopped writer
    assert trace.error == "bus.blf: its writer fell 0.0954 MiB behind, frames dropped"  # the run stops on it
    trace.close()
    assert len(list(can.LogReader(str(tmp_path / "bus.blf")))) == 20_000 - trace.lost


def test_a_writer_that_ends_early_ends_the_trace_with_its_reason(tmp_path):
    """The child gone mid-run (as one that could not write: it exits): the next hand-over meets the
    closed pipe, `error` names the file and why, later frames are counted lost, `close` does not raise."""
    trace = TraceRecorder(tmp_path / "bus.blf", "can0")
    trace._proc.kill()
    trace._proc.wait()
    msg = frames()[0]
    for _ in range(1000):  # several hand-overs
        trace.put(msg)
    assert trace.error == "bus.blf: its writer exited with -9" and trace.lost > 0
    trace.close()
    assert trace.error == "bus.blf: its writer exited with -9"


def test_a_trace_that_cannot_be_written_is_one_line(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    with pytest.raises(DaqError, match=r"cannot record the CAN trace to .*bus\.blf") as info:
        TraceRecorder(blocked / "bus.blf")
    assert "\n" not in str(info.value)
