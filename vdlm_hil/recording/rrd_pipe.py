"""run.rrd through a pipe: rerun's file writer writes into a FIFO, a thread here copies it to the file.

rerun's `FileSink` (0.41) ends its writer thread at the first write error (a full disk) and leaves
the stream's own threads waiting for it for ever: the next flush, log call or the stream's
destructor then hangs the process (measured: a run's garbage collection blocked in
`RecordingStream.__del__`). Behind the pipe rerun never meets a disk error: `RrdPipe` takes the
bytes as the writer produces them (the same file, byte for byte), keeps the first `OSError` of its
own writes and from there drains the pipe unwritten, so the stream flushes and closes as usual and
the sink reports the error (`check`, `close`).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
from pathlib import Path

CHUNK_BYTES = 1 << 16


class RrdPipe:
    """A FIFO (`path`, for `rr.FileSink`) whose bytes go to `target`; its copier thread starts at once
    and waits for the writer to open the FIFO."""

    def __init__(self, target: str | Path):
        self.target = Path(target)
        self._out = open(self.target, "wb", buffering=0)  # a folder that cannot take the file fails here
        self._dir = tempfile.mkdtemp(prefix="vdlm-hil-rrd-")
        self.path = os.path.join(self._dir, "run.rrd.pipe")
        os.mkfifo(self.path, 0o600)
        self.error: OSError | None = None
        self.bytes_written = 0
        self._thread = threading.Thread(target=self._copy, name="rrd-pipe", daemon=True)
        self._thread.start()

    def _copy(self) -> None:
        fd = os.open(self.path, os.O_RDONLY)  # until the writer opens its end
        try:
            while chunk := os.read(fd, CHUNK_BYTES):  # b"" once the writer has closed its end
                if self.error is None:
                    try:
                        self._out.write(chunk)
                        self.bytes_written += len(chunk)
                    except OSError as exc:
                        self.error = exc
        finally:
            os.close(fd)
            try:
                self._out.close()
            except OSError as exc:
                self.error = self.error or exc

    def check(self) -> None:
        """Raise the first error writing the file, if there was one."""
        if self.error is not None:
            raise OSError(self.error.errno, self.error.strerror, str(self.target))

    def close(self, timeout_s: float) -> None:
        """Once the writer has closed its end: wait for the copy (at most `timeout_s`), remove the FIFO,
        raise the copy's error. Where no writer ever opened the FIFO, its open is released first."""
        if self._thread.is_alive():
            try:  # a writer that never came (its sink failed to open) would leave the copier waiting
                os.close(os.open(self.path, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass  # ENXIO: the copier has its end open, a writer is or was there
        self._thread.join(timeout_s)
        shutil.rmtree(self._dir, ignore_errors=True)
        if self._thread.is_alive():
            raise TimeoutError(f"{self.target}: rerun's writer did not finish within {timeout_s:g} s")
        self.check()
