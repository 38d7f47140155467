"""The `can` backend: the rig's DAQ on any python-can bus (`socketcan` on vcan0 or hardware,
`virtual`, `socketcand` for the rig node over 127.0.0.1, …), frames per drivers/vdlm_rig.dbc.

`read()` takes every frame that has arrived since the last call, without waiting, and returns the
latest value of each channel. Ages are on the frames' clock: the offset between the local clock and
the frames' timestamps is estimated as its smallest value seen (the fastest delivery), allowed to
creep up by `CLOCK_DRIFT` so that a drifting interface clock is followed; so any interface's
timebase works. `write()` sends the valve command; it also sends the application's heartbeat and
repeats the last operating point at their DBC cycle times (no thread of its own).

With `trace_path` (or `start_trace(folder)`: `folder/bus.blf`) every frame received and sent is
recorded by python-can's own writer for the suffix (`.blf`, `.asc`, `.log`, …), in a child process
(`drivers.bus_trace`) so that neither the file's I/O nor its encoding holds the loop's interpreter lock.

Lifecycle (`drivers.daq`): `configure` opens the bus (a bus that cannot be opened: FAILURE, one line
naming interface, channel and what the OS said); `activate` is the readiness handshake on the wall
clock: the safe command once a period until the channels asked for have been fresh and the rig's
heartbeat seen for `Readiness.steady_s` in a row (the bus's backlog drained, the code paths warm);
`deactivate` sends the safe command; `close` tells the rig the application stops ("Stopping"
heartbeat), finishes the trace and releases the bus. Frame faults (`drivers.faults.FRAME_KINDS`) are
applied to the frames as received (`FaultyBus`, side "recv"), on the time passed to `read`.
"""

from __future__ import annotations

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


class _QuietPartialReads(logging.Filter):
    """python-can's socketcand client warns whenever a TCP read ends inside a frame, which is normal."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "incomplete message" not in record.getMessage()


logging.getLogger("can.interfaces.socketcand.socketcand").addFilter(_QuietPartialReads())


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
        self._local_s = clock()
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
        """Tell the rig the application stops, finish the trace, release the bus."""
        self._send("HilHeartbeat", {"HilState": HIL_STATES["Stopping"]}, self.clock())
        try:
            if self.recorder is not None:
                self.recorder.close()
        finally:
            self.bus.shutdown()

    # ------------------------------------------------------------------ the period
    def _read(self, t_s: float, period_s: float) -> Measurement:
        self._t_s = t_s
        d = self.decoder
        d.begin_read()
        newest = -math.inf
        recorder = self.recorder
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError):
                self.codec.errors["bus_error"] += 1
                break
            if msg is None:
                break
            newest = max(newest, msg.timestamp)
            d.apply(msg)
            if recorder is not None:
                recorder.put(msg)
        # Every frame taken was received by now: local - newest bounds the offset from above.
        local = self.clock()
        offset = min(self._offset_s + CLOCK_DRIFT * (local - self._local_s), local - newest)
        self._offset_s, self._local_s = offset, local
        return d.end_read(local - offset if math.isfinite(offset) else local)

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
        except (can.CanError, OSError):
            self.codec.errors["bus_error"] += 1
            return
        if self.recorder is not None:
            self.recorder.put(msg)
