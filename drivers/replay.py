"""The `replay` backend: a recorded CAN trace (`.blf`, `.asc`, `.log`, … through `can.LogReader`)
played back into the same `Measurement` as the live `can` backend, on the trace's own clock.

Each `read(t_s, period_s)` advances the trace clock by period_s and applies every frame stamped up
to it (the trace keeps its own clock: t_s is the caller's and only orders the calls). The
clock starts half a period after the first frame, so that each read takes one whole group of
frames the rig sent together (they span tens of µs); frames the application sent do not hold the
clock back (they are stamped when sent, so a trace may hold them before frames received earlier,
and they change no channel). `seek(t_s)` moves the clock to any time
(forward only), e.g. to line the trace up with a model run. Ages are on the trace clock. `write()`
and `set_operating_point()` cannot change a recording: they are kept (`last_command`) and ignored.
A file that cannot be read gives one `DaqError` line naming it and what is wrong (`configure`'s
FAILURE, or `DaqError` from `with`): missing, empty (0 bytes: what a run that died as it started
leaves as its bus.blf), not a trace of its suffix's format (garbage, a cut header), a format whose
reader is not installed (.mf4 needs asammdf), whatever type of error the format's reader raised,
or no frame at all. A file corrupt part-way ends the replay there (counted as one `decode_error`,
`truncated`), as the end of the file does (`finished`); so does a .blf cut short, or never closed
by its writer (its header's file size is not the file's).
"""

from __future__ import annotations

import math
from pathlib import Path

import can

from drivers.codec import HEARTBEAT_TIMEOUT_S, MeasurementDecoder
from drivers.daq import DaqBackend, DaqError, Measurement, Readiness, no_more_options
from plant.errors import OptionError


class ReplayDaq(DaqBackend):
    """A recorded trace behind the DAQ interface; see the module docstring."""

    name = "replay"

    def __init__(self, path: str | Path, *, period_s: float = 1e-3, calibration=None,
                 heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.path = Path(path)
        self.period_s = period_s
        self.decoder = MeasurementDecoder(calibration, heartbeat_timeout_s)
        # The application's own frames (known ids it does not consume) are taken whenever they come:
        # stamped at sending, they may sit in the file before frames received earlier.
        self._ignored_ids = {m.frame_id for m in self.decoder.codec.db.messages} - self.decoder.codec.receives
        self.last_command: float | None = None
        self.finished = True
        self.start_s = math.nan
        """The first frame's time on the trace clock (after `configure`)."""
        self.clock_s = math.nan
        self.truncated = False
        """The trace ended before its end: corrupt part-way, cut short, or a .blf its writer never closed."""

    def _on_configure(self) -> None:
        """Open the trace and take its first frame; DaqError naming the file and what is wrong."""
        where = f"cannot replay {self.path}"
        try:
            size = self.path.stat().st_size
        except OSError as exc:
            raise DaqError(f"{where}: {exc.strerror or exc}") from None
        if size == 0:
            raise DaqError(f"{where}: empty (0 bytes; a run that ended as it started leaves its trace so)")
        try:
            self._reader = can.LogReader(str(self.path))
        except NotImplementedError as exc:  # python-can's readers whose optional package is missing (.mf4)
            raise DaqError(f"{where}: {str(exc).splitlines()[0]}") from None
        except Exception as exc:  # the readers raise what their parser meets (struct.error, BLFParseError, …)
            raise DaqError(f"{where}: not a readable {self.path.suffix or 'trace'} file: {_why(exc)}") from None
        try:
            self._frames = iter(self._reader)
            self._pending = next(self._frames, None)
        except Exception as exc:  # the first frame's container already damaged (zlib.error, struct.error, …)
            self._reader.stop()
            raise DaqError(f"{where}: damaged before its first frame: {_why(exc)}") from None
        self._declared_size = getattr(self._reader, "file_size", None)  # a .blf's header: its size once closed
        self._actual_size = size
        if self._pending is None:
            self._reader.stop()
            cut = self._declared_size is not None and self._declared_size != size
            raise DaqError(f"{where}: no frames" + (" (cut, or never closed by its writer)" if cut else ""))
        self.finished = False
        self.start_s = self._pending.timestamp
        self.clock_s = self.start_s - self.period_s / 2

    @classmethod
    def from_options(cls, config, period_s: float, *, path=None, **options) -> ReplayDaq:
        if path is None:
            raise OptionError("open_daq('replay'): needs path= (a recorded CAN trace)")
        no_more_options(cls.name, options)
        return cls(path, period_s=period_s, calibration=config.calibration)

    @property
    def measurement(self) -> Measurement:
        return self.decoder.measurement

    def _on_activate(self, readiness: Readiness) -> None:
        """Nothing to wait for: `configure` found the first frame."""

    def _read(self, t_s: float, period_s: float) -> Measurement:
        return self.seek(self.clock_s + period_s)

    def seek(self, t_s: float) -> Measurement:
        """Apply every frame stamped up to t_s [s, trace clock] and return the measurement there."""
        d = self.decoder
        d.begin_read()
        self.clock_s = max(self.clock_s, t_s)
        ignored = self._ignored_ids
        while self._pending is not None and (self._pending.timestamp <= self.clock_s
                                             or self._pending.arbitration_id in ignored
                                             or not math.isfinite(self._pending.timestamp)):  # counted, dropped
            d.apply(self._pending)
            try:
                self._pending = next(self._frames, None)
            except Exception:  # the readers raise various types on a truncated or corrupt file
                self.truncated = True
                self._pending = None
        if self._pending is None and not self.finished:
            self.finished = True
            self._reader.stop()
            if self._declared_size is not None and self._declared_size != self._actual_size:
                self.truncated = True  # a .blf whose reader stopped quietly at the cut
            if self.truncated:
                d.codec.errors["decode_error"] += 1
        return d.end_read(self.clock_s)

    def _write(self, t_s: float, period_s: float, valve_command: float) -> None:
        self.last_command = float(valve_command)

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        """A recording's operating point is what it was; nothing to do."""

    def _on_close(self) -> None:
        if not self.finished:
            self._reader.stop()
            self.finished = True


def _why(exc: Exception) -> str:
    """An exception of a trace reader in one line: its type, and its text where it has one."""
    text = (getattr(exc, "strerror", None) or str(exc)).splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text and text[0] else type(exc).__name__
