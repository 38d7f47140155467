"""The `can` backend: the rig's DAQ on any python-can bus (`socketcan` on vcan0 or hardware,
`virtual`, `socketcand` for the rig node over 127.0.0.1, …), frames per drivers/vdlm_rig.dbc.

`read()` takes every frame that has arrived since the last call, without waiting, and returns the
latest value of each channel. Ages are on the frames' clock: the offset between the local clock and
the rig's frames' timestamps is estimated as its smallest value seen (the fastest delivery), allowed
to creep up by `CLOCK_DRIFT` so that a drifting interface clock is followed; so any interface's
timebase works. A rig frame out of step with that clock — stamped more than `CLOCK_STEP_S` after the
frames' present, or before its own id's previous frame by as much — is held back: a lone one is an
outlier, dropped and counted (`bad_timestamp`); `RESYNC_FRAMES` in a row that agree with each other
are the peer's clock stepping (forward, or back), and the estimate follows them at once (counted
`clock_jump`): the times already taken move onto the new clock, so ages go on unbroken and no
channel goes stale for it. A frame stamped inf or NaN is dropped and counted (`bad_timestamp`).
The first `RESYNC_FRAMES` rig frames are taken as they come, each tightening the estimate: a first read
that came late (a loaded machine) bounds the offset only loosely, and the next frame would look early.
Frames of other ids (foreign nodes, a flood) take no part in the clock. `write()` sends the valve command; it also sends the application's heartbeat and
repeats the last operating point at their DBC cycle times (no thread of its own).

With `trace_path` (or `start_trace(folder)`: `folder/bus.blf`) every frame received and sent is
recorded by python-can's own writer for the suffix (`.blf`, `.asc`, `.log`, …), in a child process
(`drivers.bus_trace`) so that neither the file's I/O nor its encoding holds the loop's interpreter lock.

Lifecycle (`drivers.daq`): `configure` opens the bus (a bus that cannot be opened: FAILURE, one line
naming interface, channel and what the OS said); `activate` is the readiness handshake on the wall
clock: the safe command once a period until the channels asked for have been fresh and the rig's
heartbeat seen for `Readiness.steady_s` in a row (the bus's backlog drained, the code paths warm);
`deactivate` sends the safe command; `close` tells the rig the application stops ("Stopping"
heartbeat), finishes the trace and releases the bus, also after the link or the trace failed. Frame
faults (`drivers.faults.FRAME_KINDS`) are applied to the frames as received (`FaultyBus`, side
"recv"), on the time passed to `read`.

A receive or send that fails is a `bus_error`; one whose cause says the link is gone for good (the
peer's socket closed or reset — the rig node killed —, the interface down or unplugged:
`LINK_GONE_ERRNOS`) is also the backend's `failure`, "link lost: socketcand can0 (127.0.0.1:29536):
send: Connection reset by peer". python-can's socketcand client reads a closed connection as no
data; the next valve command, a period later, meets the reset. A bus trace that cannot be written
(disk full) is the `failure` "log write failed: bus.blf: …"; the trace ends there.
"""

from __future__ import annotations

import errno
import logging
import math
import socket
import time
from pathlib import Path

import can

from drivers.bus_trace import TraceRecorder
from drivers.codec import HEARTBEAT_TIMEOUT_S, HIL_STATES, MeasurementDecoder
from drivers.daq import BEFORE_RUN_S, DaqBackend, DaqError, Measurement, Pacing, Readiness, RunSetup
from drivers.faults import FRAME_KINDS, FaultyBus
from drivers.socketcand_server import DEFAULT_PORT

CLOCK_DRIFT = 1e-4
"""How fast the clock-offset estimate may grow [s/s]: 100 ppm, beyond a crystal's drift."""
CLOCK_STEP_S = 5e-3
"""How far out of step with the frames' clock a rig frame may be before it is held back (5 periods:
beyond the sub-millisecond delivery jitter, inside the stale limit of 20)."""
RESYNC_FRAMES = 8
"""Out-of-step rig frames in a row, agreeing within `CLOCK_STEP_S`, that make a clock step (two
periods of the rig's four sensor frames); fewer are outliers."""


class _QuietPartialReads(logging.Filter):
    """python-can's socketcand client warns whenever a TCP read ends inside a frame, which is normal,
    and logs a traceback for a receive that failed, which the backend counts and, for a lost link,
    reports in one line (`failure`)."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        return "incomplete message" not in text and not text.startswith("Failed to receive")


logging.getLogger("can.interfaces.socketcand.socketcand").addFilter(_QuietPartialReads())


LINK_GONE_ERRNOS = frozenset((errno.EPIPE, errno.ECONNRESET, errno.ECONNABORTED, errno.ENOTCONN, errno.ESHUTDOWN,
                              errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF))
"""What the OS says of a link that is gone for good (the peer's socket closed, the interface down or
unplugged), unlike a full transmit queue (ENOBUFS), which passes."""


def link_gone(exc: BaseException | None) -> bool:
    """Whether a bus error (python-can's, or the OS's beneath it) means the link is gone for good."""
    while exc is not None:
        if isinstance(exc, ConnectionError):
            return True
        code = getattr(exc, "errno", None) or getattr(exc, "error_code", None)
        if code in LINK_GONE_ERRNOS:
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _os_words(exc: BaseException) -> str:
    """The OS's words for a bus error, one line."""
    while exc.__cause__ is not None and not getattr(exc, "strerror", None):
        exc = exc.__cause__
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return text.splitlines()[0]


def open_bus(interface: str, channel: str, **options) -> can.BusABC:
    """`can.Bus(interface=..., channel=..., **options)`, or one-line `DaqError` naming interface, channel and cause."""
    where = f"cannot open CAN bus (interface {interface!r}, channel {channel!r})"
    if interface == "socketcand":
        # python-can's client retries a refused connection for 10 s and then loses the OS's reason: ask first.
        host, port = options.get("host", "127.0.0.1"), options.get("port", DEFAULT_PORT)
        try:
            socket.create_connection((host, port), timeout=2.0).close()
        except OSError as exc:
            raise DaqError(f"{where}: {host}:{port}: {exc.strerror or exc}") from None
    try:
        return can.Bus(interface=interface, channel=channel, **options)
    except (can.CanError, OSError, ValueError, TypeError, ImportError, NotImplementedError) as exc:
        text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise DaqError(f"{where}: {text}".splitlines()[0]) from None


def bus_settings(config, options: dict) -> tuple[str, str, dict]:
    """Interface, channel and python-can options from a rig config's [bus] and the caller's options:
    without an `interface` in `options` the config's bus with its options, updated by `options`; with
    one, only what `options` give."""
    options = dict(options)
    bus = dict(config.bus_options) if options.get("interface") is None else {}
    interface = options.pop("interface", None) or config.bus["interface"]
    channel = options.pop("channel", None) or config.bus["channel"]
    bus.update(options)
    return interface, channel, bus


class CanDaq(DaqBackend):
    """The rig's DAQ on a python-can bus; see the module docstring.

    `bus_options` go to `can.Bus` (bitrate, host, port, …); `calibration` is the rig config's
    (`drivers.calibration.Calibration`), applied on top of the DBC's conversion; `clock` is the local
    clock the frames' ages are on (the wall clock, or the virtual bus's simulated one).
    """

    name = "can"
    pacings = frozenset((Pacing.REALTIME,))
    default_pacing = Pacing.REALTIME
    fault_kinds = FRAME_KINDS

    def __init__(self, interface: str, channel: str, *, period_s: float = 1e-3, calibration=None,
                 trace_path: str | Path | None = None, heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S, clock=time.time,
                 **bus_options):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = period_s
        self.interface, self.channel = interface, channel
        self.bus_options = bus_options
        self.clock = clock
        self.decoder = MeasurementDecoder(calibration, heartbeat_timeout_s)
        self.codec = self.decoder.codec
        self.trace_path = None if trace_path is None else Path(trace_path)
        self.bus: can.BusABC | None = None
        self.recorder: TraceRecorder | None = None
        self._faults, self._on_fault = (), None
        self._t_s = BEFORE_RUN_S  # the time of the current read, that the frame faults' windows are on
        self._offset_s = math.inf  # local clock minus the frames' clock
        self._taken = 0  # rig frames applied: the estimate is young for the first RESYNC_FRAMES of them
        self._local_s = clock()
        self._last_stamp: dict[int, float] = {}  # per rig frame id: the stamp of its last frame taken
        self._held: list[tuple[can.Message, float]] = []  # out-of-step rig frames: (frame, local - stamp)
        self._heartbeat_due_s = -math.inf
        self._operating_point: dict | None = None
        self._operating_point_due_s = math.inf

    @classmethod
    def from_options(cls, config, period_s: float, *, trace_path=None, **options) -> CanDaq:
        interface, channel, bus = bus_settings(config, options)
        return cls(interface, channel, period_s=period_s, calibration=config.calibration, trace_path=trace_path, **bus)

    @classmethod
    def for_run(cls, setup: RunSetup) -> CanDaq:
        interface, channel, options = bus_settings(setup.config, setup.bus_options)
        return cls(interface, channel, period_s=setup.period_s, calibration=setup.config.calibration, **options)

    @property
    def measurement(self) -> Measurement:
        return self.decoder.measurement

    @property
    def rig_state(self) -> str | None:
        """The state the rig's last heartbeat gave (Running, SafeValve, …), None before one."""
        return self.decoder.rig_state

    @property
    def bus_info(self) -> dict:
        return {**self.bus_options, "interface": self.interface, "channel": self.channel}

    def apply_faults(self, faults, on_event) -> None:
        self._faults, self._on_fault = tuple(faults), on_event

    def start_trace(self, folder: Path) -> Path:
        self.recorder = TraceRecorder(Path(folder) / "bus.blf", self.channel)
        return self.recorder.path

    # ------------------------------------------------------------------ the lifecycle
    def _on_configure(self) -> None:
        bus = open_bus(self.interface, self.channel, **self.bus_options)
        self.bus = FaultyBus(bus, self._faults, lambda: self._t_s, side="recv", on_event=self._on_fault) \
            if self._faults else bus
        if self.trace_path is not None:
            try:
                self.recorder = TraceRecorder(self.trace_path, self.channel)
            except DaqError:
                self.bus.shutdown()
                raise

    def _on_activate(self, readiness: Readiness) -> None:
        """The handshake on the wall clock (module docstring); DaqError naming what is missing."""
        period = self.period_s
        end = time.monotonic() + readiness.timeout_s
        ready_since, longest = None, 0.0
        while True:
            why = readiness.unready(self._read(BEFORE_RUN_S, period), period)
            if self.failure:
                raise DaqError(self.failure)
            now = time.monotonic()
            if not why:
                ready_since = ready_since or now
                longest = max(longest, now - ready_since)
                if now - ready_since >= readiness.steady_s:
                    return
            else:
                ready_since = None
            if now > end:
                detail = why or (f"ready for {longest:.2f} s at most in a row, {readiness.steady_s:g} s needed: "
                                 "the data keep stalling")
                raise DaqError(f"no steady data from the rig within {readiness.timeout_s:g} s ({detail})")
            self._write(BEFORE_RUN_S, period, readiness.safe_command)
            time.sleep(period)

    def _on_deactivate(self) -> None:
        self._write(self._t_s, self.period_s, self.readiness.safe_command)

    def _on_close(self) -> None:
        """Tell the rig the application stops, finish the trace, release the bus (also when the
        link or the trace failed)."""
        try:
            self._send("HilHeartbeat", {"HilState": HIL_STATES["Stopping"]}, self.clock())
            if self.recorder is not None:
                self.recorder.close()
                self._check_trace()
        finally:
            self.bus.shutdown()

    # ------------------------------------------------------------------ the period
    def _read(self, t_s: float, period_s: float) -> Measurement:
        self._t_s = t_s
        d = self.decoder
        d.begin_read()
        newest = -math.inf
        recorder = self.recorder
        rig_ids = self.codec.receives
        clock = self.clock
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self._bus_error("receive", exc)
                break
            if msg is None:
                break
            if recorder is not None:
                recorder.put(msg)
            if msg.arbitration_id in rig_ids and not msg.is_extended_id and math.isfinite(msg.timestamp):
                newest = max(newest, self._take(msg, clock()))  # the clock when it was taken: it bounds the stamp
            else:  # foreign frames, and stamps of inf or NaN (counted by the decoder): no part in the clock
                d.apply(msg)
        if recorder is not None and recorder.error:
            self._check_trace()
        # Every frame taken was received by now: local - newest bounds the offset from above.
        local = self.clock()
        offset = min(self._offset_s + CLOCK_DRIFT * (local - self._local_s), local - newest)
        self._offset_s, self._local_s = offset, local
        return d.end_read(local - offset if math.isfinite(offset) else local)

    def _take(self, msg: can.Message, local: float) -> float:
        """Apply a rig frame in step with the frames' clock, or hold it back (module docstring); the
        newest stamp applied (-inf: none). `local`: the local clock as the frame was taken."""
        t, last = msg.timestamp, self._last_stamp.get(msg.arbitration_id, -math.inf)
        offset = self._offset_s
        if self._taken < RESYNC_FRAMES:  # young: a late first read bounds the offset loosely, the next frames tighten it
            self._offset_s = min(offset, local - t)
        elif not (t - (local - offset) <= CLOCK_STEP_S and t >= last - CLOCK_STEP_S):
            return self._hold(msg, local - t)
        if self._held:  # the frames held back were outliers: this one is in step with the clock
            self.codec.errors["bad_timestamp"] += len(self._held)
            self._held.clear()
        return self._apply(msg)

    def _hold(self, msg: can.Message, delay: float) -> float:
        """Hold back a frame out of step with the clock; follow the frames held once they make a step."""
        held = self._held
        held.append((msg, delay))
        if len(held) < RESYNC_FRAMES:
            return -math.inf
        delays = [delay for _, delay in held]
        if max(delays) - min(delays) > CLOCK_STEP_S:  # they disagree: the oldest one was an outlier
            held.pop(0)
            self.codec.errors["bad_timestamp"] += 1
            return -math.inf
        shift = self._offset_s - min(delays)  # the frames' clock moved by this: what was taken moves with it
        self._offset_s -= shift
        self.decoder.shift_clock(shift)
        for k in self._last_stamp:
            self._last_stamp[k] += shift
        self.codec.errors["clock_jump"] += 1
        frames = [m for m, _ in held]
        held.clear()
        return max(self._apply(m) for m in frames)

    def _bus_error(self, what: str, exc: BaseException) -> None:
        """A receive or send failed: counted; a link gone for good (module docstring) is the failure."""
        self.codec.errors["bus_error"] += 1
        if not self.failure and link_gone(exc):
            where = self.bus_options.get("host")
            where = f" ({where}:{self.bus_options.get('port', DEFAULT_PORT)})" if where else ""
            self.failure = f"link lost: {self.interface} {self.channel}{where}: {what}: {_os_words(exc)}"

    def _check_trace(self) -> None:
        if self.recorder.error and not self.failure:
            self.failure = f"log write failed: {self.recorder.error}"

    def _apply(self, msg: can.Message) -> float:
        self._last_stamp[msg.arbitration_id] = msg.timestamp
        self._taken += 1
        self.decoder.apply(msg)
        return msg.timestamp

    def _write(self, t_s: float, period_s: float, valve_command: float) -> None:
        command = float(valve_command)
        command = 0.0 if math.isnan(command) else min(max(command, -1.0), 1.0)  # NaN: the valve's null
        now = self.clock()
        self._send("HilValveCommand", {"ValveCommand": command}, now)
        if now >= self._heartbeat_due_s:
            self._send("HilHeartbeat", {"HilState": HIL_STATES["Running"]}, now)
            self._heartbeat_due_s = now + self.codec.message("HilHeartbeat").cycle_time / 1000
        if now >= self._operating_point_due_s:
            self._send_operating_point(now)

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        message = self.codec.message("HilOperatingPoint")
        speed, dp = message.get_signal_by_name("SpeedSetpoint"), message.get_signal_by_name("DeltaPressureSetpoint")
        if not (speed.minimum <= speed_rpm <= speed.maximum and dp.minimum <= delta_p_pa <= dp.maximum):
            raise ValueError(f"operating point outside the DBC's range: speed_rpm {speed_rpm!r} "
                             f"[{speed.minimum:g}, {speed.maximum:g}], delta_p_pa {delta_p_pa!r} [{dp.minimum:g}, {dp.maximum:g}]")
        self._operating_point = {"SpeedSetpoint": float(speed_rpm), "DeltaPressureSetpoint": float(delta_p_pa)}
        self._send_operating_point(self.clock())

    def _send_operating_point(self, now: float) -> None:
        self._send("HilOperatingPoint", self._operating_point, now)
        self._operating_point_due_s = now + self.codec.message("HilOperatingPoint").cycle_time / 1000

    def _send(self, name: str, values: dict, now: float) -> None:
        msg = self.codec.encode(name, values, timestamp=now)
        msg.is_rx = False
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self._bus_error("send", exc)
            return
        if self.recorder is not None:
            self.recorder.put(msg)
