"""The replay backend on damaged traces: empty, cut, garbage, a .blf never closed, .mf4 — each either
one `DaqError` line naming the file, or a replay of what the file holds up to the damage."""

import os
import random

import can
import numpy as np
import pytest

from drivers import open_daq
from drivers.codec import FrameCodec
from drivers.daq import DaqError, Status
from drivers.replay import ReplayDaq

FRAMES = 400
"""Sensor frames of the test trace (100 periods of the rig's four frames): several BLF containers."""


def write_trace(path, closed: bool = True, frames: int = FRAMES):
    """A .blf of the rig's frames (what a run's bus.blf holds), closed by its writer or left open."""
    codec = FrameCodec(receives=())
    writer = can.Logger(str(path))
    for k in range(frames // 4):
        for name in ("RigActuator1", "RigActuator2", "RigMotorCylinder", "RigShaft"):
            signals = {s.name: 0 for s in codec.message(name).signals if s.name not in ("Counter", "Checksum")}
            msg = codec.encode(name, signals, timestamp=1000.0 + k * 1e-3, scaling=False)
            writer.on_message_received(msg)
    if closed:
        writer.stop()
    else:  # as a killed run leaves it: what was handed to the OS, no final header
        writer.file.flush()
        os.fsync(writer.file.fileno())
    return path


def one_line_failure(path):
    daq = ReplayDaq(path)
    status = daq.configure()
    assert status is Status.FAILURE, f"{path.name} configured"
    assert daq.reason.startswith(f"cannot replay {path}") and "\n" not in daq.reason, daq.reason
    return daq.reason


def replay_all(daq):
    """Read the whole trace (never raising); the sensor frames it delivered."""
    taken = 0
    while not daq.finished:
        m = daq.read(0.0, 1e-3)
        taken += int(m.fresh.sum())
    return taken


def test_a_zero_byte_bus_trace_is_one_line(tmp_path):
    """What a run that died as it started leaves (before: struct.error out of configure)."""
    (tmp_path / "bus.blf").write_bytes(b"")
    assert "empty (0 bytes" in one_line_failure(tmp_path / "bus.blf")
    with pytest.raises(DaqError, match="empty"):
        with open_daq("replay", path=tmp_path / "bus.blf"):
            pass


@pytest.mark.parametrize("suffix", [".blf", ".mf4", ".asc", ".log"])
def test_garbage_and_empty_traces_are_one_line(tmp_path, suffix):
    """Random bytes under each suffix (before: BLFParseError, NotImplementedError out of configure)."""
    garbage = tmp_path / f"garbage{suffix}"
    garbage.write_bytes(random.Random(1).randbytes(5000))
    one_line_failure(garbage)
    empty = tmp_path / f"empty{suffix}"
    empty.write_bytes(b"")
    assert "empty" in one_line_failure(empty)


def test_a_blf_cut_in_its_header_is_one_line(tmp_path):
    data = write_trace(tmp_path / "good.blf").read_bytes()
    for n in (10, 100, 143):
        cut = tmp_path / f"cut{n}.blf"
        cut.write_bytes(data[:n])
        one_line_failure(cut)


def test_a_blf_cut_part_way_replays_up_to_the_cut_and_says_so(tmp_path):
    """The frames before the cut are replayed; the cut is counted (one decode_error) and `truncated`."""
    good = write_trace(tmp_path / "good.blf")
    with ReplayDaq(good) as daq:
        assert replay_all(daq) > 0 and not daq.truncated and daq.measurement.errors["decode_error"] == 0
    data = good.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[:len(data) // 2])
    with ReplayDaq(cut) as daq:
        replay_all(daq)
        assert daq.truncated and daq.measurement.errors["decode_error"] == 1


def test_a_blf_its_writer_never_closed_replays_and_is_truncated(tmp_path):
    """A killed run's bus.blf: the header still says 144 bytes; every frame handed to the OS replays
    (the writer keeps ~128 kB of frames before its first container: 20 000 frames fill several)."""
    path = write_trace(tmp_path / "open.blf", closed=False, frames=20_000)
    with ReplayDaq(path) as daq:
        assert replay_all(daq) > 0
        assert daq.truncated and daq.measurement.errors["decode_error"] == 1
    short = write_trace(tmp_path / "short.blf", closed=False)  # only its header handed to the OS
    assert one_line_failure(short).endswith(": no frames")


def test_every_cut_and_a_damaged_container_is_a_line_or_a_replay(tmp_path):
    """A cut at every 11th byte, and bytes flipped inside the compressed data: configure fails with
    one line, or the replay reads to its end without raising."""
    data = write_trace(tmp_path / "good.blf").read_bytes()
    path = tmp_path / "damaged.blf"
    outcomes = set()
    damaged = [data[:n] for n in range(0, len(data), 11)]
    rng = np.random.default_rng(0)
    for _ in range(30):
        b = bytearray(data)
        at = int(rng.integers(200, len(data)))
        b[at:at + 4] = rng.integers(0, 256, 4, dtype=np.uint8).tobytes()
        damaged.append(bytes(b))
    for content in damaged:
        path.write_bytes(content)
        daq = ReplayDaq(path)
        if daq.configure() is Status.FAILURE:
            assert daq.reason.startswith(f"cannot replay {path}") and "\n" not in daq.reason
            outcomes.add("line")
            continue
        daq.activate()
        replay_all(daq)
        daq.close()
        outcomes.add("replayed")
    assert outcomes == {"line", "replayed"}
