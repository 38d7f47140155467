"""The raw bus trace (`bus.blf`, or any file python-can's `can.Logger` writes by its suffix), written
by a child process so that the trace never holds the interpreter lock of the process that reads
the bus.

The reading process only packs each frame into a buffer (`TraceRecorder.put`: a few µs, no I/O)
and hands the buffer over through a pipe every `FLUSH_BYTES`, without blocking; the child
(`python -m drivers.bus_trace PATH CHANNEL`, started by `TraceRecorder`) unpacks the frames and
feeds python-can's writer. Why not a thread: python-can's writers are Python (~10 µs a frame, 5-7
frames a 1 kHz period); a thread running them holds the interpreter lock when the control loop
wakes, and where other real-time work on the loop's CPU preempts that thread it keeps the loop
waiting for the lock (bench/bench_cross.py).

A child that falls behind fills the pipe; what it has not taken waits in the buffer up to
`MAX_PENDING_BYTES` (about a minute of the rig's traffic), beyond that frames are dropped and
counted (`lost`), so the loop never waits for the trace. A trace that fails — the child could not
write (disk full: it says why on its stderr and exits), or it fell that far behind — ends there:
`error` says why in one line (the can backend's "log write failed: bus.blf: …", which stops the
run), later frames are dropped, and `close` finishes the file as far as it can, never raising.
When the reading process ends, killed or not, the child sees the pipe close, writes what it has
and closes the file. SIGINT (a Ctrl-C in the terminal reaches the whole process group) is the
run's to handle: the child ignores it.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import can

from drivers.daq import DaqError

FLUSH_BYTES = 4096
"""Buffered bytes handed to the child at once (~200 frames, some 30 periods of the rig's traffic)."""
MAX_PENDING_BYTES = 8 << 20
"""Bytes kept for a child that does not keep up before frames are dropped."""
CLOSE_TIMEOUT_S = 60.0
"""How long `close` waits for the child to write what is left and close the file."""
_HEAD = struct.Struct("<dIBBB")  # timestamp, arbitration id, flags, dlc, data length; then the data
_EXTENDED, _RX, _ERROR, _REMOTE, _FD, _BRS, _ESI = (1 << k for k in range(7))


def pack(msg: can.Message) -> bytes:
    """One frame as a trace record."""
    flags = (_EXTENDED * msg.is_extended_id | _RX * msg.is_rx | _ERROR * msg.is_error_frame
             | _REMOTE * msg.is_remote_frame | _FD * msg.is_fd | _BRS * msg.bitrate_switch
             | _ESI * msg.error_state_indicator)
    data = msg.data
    return _HEAD.pack(msg.timestamp, msg.arbitration_id, flags, msg.dlc, len(data)) + bytes(data)


def unpack(buffer: bytes | bytearray, channel: str | None) -> tuple[list[can.Message], int]:
    """The complete records at the start of `buffer` as frames (received ones on `channel`, as the
    bus gave them), and how many bytes they took."""
    out, offset, size = [], 0, _HEAD.size
    while len(buffer) - offset >= size:
        t, can_id, flags, dlc, n = _HEAD.unpack_from(buffer, offset)
        if len(buffer) - offset - size < n:
            break
        data = bytes(buffer[offset + size:offset + size + n])
        rx = bool(flags & _RX)
        out.append(can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=bool(flags & _EXTENDED),
                               is_rx=rx, is_error_frame=bool(flags & _ERROR), is_remote_frame=bool(flags & _REMOTE),
                               is_fd=bool(flags & _FD), bitrate_switch=bool(flags & _BRS),
                               error_state_indicator=bool(flags & _ESI), dlc=dlc, data=data,
                               channel=channel if rx else None, check=False))
        offset += size + n
    return out, offset


class TraceRecorder:
    """Frames to the trace file at `path` through the child process (module docstring); `channel`
    is the bus's, given back to the received frames as the bus client gave it."""

    def __init__(self, path: str | Path, channel: str | None = None):
        self.path = Path(path)
        try:  # the folder and the suffix checked here, in one line; the child writes the file again
            self.path.parent.mkdir(parents=True, exist_ok=True)
            can.Logger(str(self.path)).stop()
        except (OSError, ValueError) as exc:
            raise DaqError(f"cannot record the CAN trace to {self.path}: {getattr(exc, 'strerror', None) or exc}") from None
        self._errors = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: the child never blocks on it
        self._proc = subprocess.Popen([sys.executable, "-m", "drivers.bus_trace", str(self.path), channel or ""],
                                      stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._errors,
                                      close_fds=True)
        self._fd = self._proc.stdin.fileno()
        os.set_blocking(self._fd, False)
        self._buffer = bytearray()
        self.error = ""  # why the trace ended early ("" while it is whole)
        self._gone = False  # the child ended before `close`
        self.lost = 0  # frames dropped: the child did not keep up, or it ended

    def put(self, msg: can.Message) -> None:
        """Queue one frame (no I/O but, every `FLUSH_BYTES`, one write that never blocks)."""
        if self.error:
            self.lost += 1
            return
        if len(self._buffer) > MAX_PENDING_BYTES:
            self.lost += 1
            self.error = f"{self.path.name}: its writer fell {MAX_PENDING_BYTES / 2**20:.3g} MiB behind, frames dropped"
            return
        self._buffer += pack(msg)
        if len(self._buffer) >= FLUSH_BYTES:
            self._flush()

    def _flush(self) -> None:
        try:
            sent = os.write(self._fd, self._buffer)
        except BlockingIOError:
            return
        except OSError:  # the child ended: it says why
            self._ended()
            return
        del self._buffer[:sent]

    def _ended(self) -> None:
        """The child ended early: `error` from what it said (its last line on stderr)."""
        self._gone = True
        code = self._proc.wait()
        self._errors.seek(0)
        lines = self._errors.read().strip().splitlines()
        self.lost += len(unpack(self._buffer, None)[0])  # handed to no one
        self._buffer.clear()
        self.error = self.error or f"{self.path.name}: {lines[-1] if lines else f'its writer exited with {code}'}"

    def close(self) -> None:
        """Hand over what is left and let the child finish the file (complete, readable by
        `can.LogReader`); a child that could not write it leaves its reason in `error`. Never raises."""
        try:
            if not self._gone:  # what it was handed before a trace that fell behind ended is written too
                os.set_blocking(self._fd, True)
                self._proc.stdin.write(self._buffer)
            self._proc.stdin.close()
        except OSError:
            pass
        self._buffer.clear()
        try:
            code = self._proc.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            code = self._proc.wait()
        if code != 0:
            self._ended()
        self._errors.close()


def main(argv: list[str]) -> int:
    """The child: records from stdin into python-can's writer for PATH until stdin closes; off the
    reading process's CPU (it inherits a real-time loop's pinning), at normal priority."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except OSError:
        pass
    path, channel = argv[0], argv[1] or None
    try:
        writer = can.Logger(path)
    except (OSError, ValueError) as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    code, buffer = 0, bytearray()
    try:
        while chunk := os.read(0, 1 << 16):
            buffer += chunk
            frames, used = unpack(buffer, channel)
            del buffer[:used]
            for msg in frames:
                writer.on_message_received(msg)
    except Exception as exc:  # the writers raise OSError, and their own types on a broken file
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        code = 1
    try:
        writer.stop()
    except Exception as exc:
        if not code:
            print(f"{type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        code = 1
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
