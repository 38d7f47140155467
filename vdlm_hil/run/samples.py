"""The loop's sample stream: one record per period in a preallocated ring, plus an event list.

The producer (the loop) fills the next record in place (`ring.slot()`, or as the loop does, column
views of `ring.buffer` at `count % capacity`) and calls `ring.commit()`; consumers
(loggers, the live display) each hold a `Cursor` and `drain` what is new from their own thread.
A record is published only by `commit()` advancing the write count, so a consumer never sees a
half-written record: the slot being filled is also the slot of the record `capacity` periods
older, so a ring holds `capacity - 1` committed records that can be handed out, and a drain drops
whatever the producer reached while it was copying. A consumer that falls further behind loses the
oldest records and is told how many (`Cursor.lost`). Events (alarms, phase changes, faults, the stop) are
rare and go through a thread-safe list with the same cursor idea.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Protocol

import numpy as np

from drivers.daq import CHANNELS

@dataclass(frozen=True)
class SampleField:
    """One field of the sample record: its numpy type, SI unit ("1" for a fraction, "count"/"bits"/
    "bool" for the rest), what it means and, for measured channels, the sensor that produced it.
    The one description of each field: the run logs (MCAP schemas, rerun) take theirs from here."""

    name: str
    dtype: type
    unit: str
    description: str
    sensor: str = ""


_PX4201 = "Omega PX4201-3KGV strain-gauge transducer, 0-3000 psi gauge, ±0.25 % FS, 16-bit DAQ channel"
_MEASURED = {  # the measured channels (drivers.daq.CHANNELS): unit, description, sensor
    "actuator1_cap_pa": ("Pa", "actuator 1 cap-side pressure, absolute", _PX4201),
    "actuator1_rod_pa": ("Pa", "actuator 1 rod-side pressure, absolute", _PX4201),
    "actuator2_cap_pa": ("Pa", "actuator 2 cap-side pressure, absolute", _PX4201),
    "actuator2_rod_pa": ("Pa", "actuator 2 rod-side pressure, absolute", _PX4201),
    "cylinder_pa": ("Pa", "instrumented cylinder pressure, absolute",
                    "pressure transducer 0-10000 psi gauge, ±0.25 % FS, 16-bit DAQ channel"),
    "actuator_stroke_m": ("m", "actuator stroke from fully retracted",
                          "Active Sensors MHL1122 Hall-effect position sensor, 100 mm, 0.025 mm steps, ±1 mm"),
    "piston_travel_m": ("m", "instrumented piston travel s from the 100 % top dead centre",
                        "LVDT ±10 mm with signal conditioner, ±0.25 % FS, 16-bit DAQ channel"),
    "shaft_angle_rad": ("rad", "shaft (cam) angle, unwrapped",
                        "incremental encoder, 3600 counts/rev (900 lines, 4x quadrature), homed to its index"),
    "shaft_speed_rad_s": ("rad/s", "shaft speed from the encoder count over its speed window (null until the "
                          "window spans time)", "incremental encoder, speed from its count window"),
}
F = SampleField
SAMPLE_FIELDS: tuple[SampleField, ...] = (
    F("period", np.int64, "count", "period number from 0"),
    F("t_s", np.float64, "s", "loop time at the period's deadline (simulated, or monotonic since the start)"),
    F("daq_t_s", np.float64, "s", "time of the measurement on the DAQ's clock"),
    F("lateness_s", np.float64, "s", "wake-up time minus the period's deadline"),
    F("work_s", np.float64, "s", "read → write duration of the period"),
    F("step", np.int32, "count", "campaign step index, -1 outside steps"),
    *[F(name, np.float64, *_MEASURED[name]) for name in CHANNELS],
    F("fresh_mask", np.uint16, "bits", "bit k: measured channel k updated this period"),
    F("displacement", np.float64, "1", "fractional displacement from the stroke through the kinematic map (derived)"),
    F("setpoint", np.float64, "1", "fractional displacement setpoint"),
    F("force_n", np.float64, "N", "actuator force of both actuators, sum of p_cap·A_cap - p_rod·A_rod (derived)"),
    F("force1_n", np.float64, "N", "actuator 1 force (derived from its cap and rod pressures)"),
    F("force2_n", np.float64, "N", "actuator 2 force (derived from its cap and rod pressures)"),
    F("valve_command", np.float64, "1", "servo valve command sent this period, -1 (retract) … 1 (extend)"),
    F("pi_p", np.float64, "1", "proportional part of the controller output"),
    F("pi_i", np.float64, "1", "integral part of the controller output"),
    F("alarm_bits", np.uint32, "bits", "one bit per active alarm"),
    F("safe_state", np.bool_, "bool", "the valve is held at its safe value"),
)
"""The record of one period, in its order in memory (the measured channels contiguous, as `CHANNELS`)."""
SAMPLE_DTYPE = np.dtype([(f.name, f.dtype) for f in SAMPLE_FIELDS])
FIELDS: dict[str, SampleField] = {f.name: f for f in SAMPLE_FIELDS}


class EventKind(StrEnum):
    """What an `Event` is; the values are the kinds in the run logs."""

    ALARM = "alarm"
    ALARM_CLEARED = "alarm_cleared"
    PHASE = "phase"  # a campaign step begins
    FAULT = "fault"  # a fault planned, injected or cleared
    OVERRUN = "overrun"
    LOG_LOST = "log_lost"  # the recorder fell behind the ring
    RECOVERY = "recovery"  # the safe-state policy's decisions, the re-approach after a safe state
    OPERATOR = "operator"  # an operator's pause, resume, skip, abort or note
    STOP = "stop"


@dataclass(frozen=True)
class Event:
    """Something that happened at t_s [s, loop time]: an alarm, a phase change, a fault, the stop."""

    t_s: float
    kind: EventKind
    cause: str  # human-readable, one line
    channel: str = ""
    value: float = float("nan")
    action: str = ""  # "indicate", "safe_state", "abort", ...
    step: int = -1

    def __post_init__(self):
        object.__setattr__(self, "kind", EventKind(self.kind))

    def to_dict(self) -> dict:
        return asdict(self)


class Cursor:
    """A consumer's position in a `SampleRing` or `EventLog`."""

    def __init__(self, position: int = 0):
        self.position = position
        self.lost = 0


class SampleRing:
    """Preallocated ring of `SAMPLE_DTYPE` records; one producer, any number of consumers."""

    def __init__(self, capacity: int = 1 << 16):
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity!r}")
        self.capacity = capacity
        self.buffer = np.zeros(capacity, dtype=SAMPLE_DTYPE)
        self.count = 0  # records committed so far; written only by the producer

    def slot(self) -> np.void:
        """The record to fill for the next commit (a view into the buffer)."""
        return self.buffer[self.count % self.capacity]

    def commit(self) -> None:
        self.count += 1

    @property
    def held(self) -> int:
        """Committed records a drain can hand out: all but the slot the producer may be filling."""
        return self.capacity - 1

    def cursor(self) -> Cursor:
        """A cursor at the oldest record still held."""
        return Cursor(max(0, self.count - self.held))

    def drain(self, cursor: Cursor, limit: int | None = None) -> np.ndarray:
        """Copy of the records committed since the cursor (oldest first, at most `limit`); advances it."""
        end = self.count
        start = cursor.position
        if end - start > self.held:
            cursor.lost += end - self.held - start
            start = end - self.held
        if limit is not None:
            end = min(end, start + limit)
        if end <= start:
            return self.buffer[:0].copy()
        idx = np.arange(start, end) % self.capacity
        out = self.buffer[idx]  # fancy indexing copies
        # Records whose slots the producer reached during the copy, of those copied: a producer that laps
        # past `end` meanwhile leaves the rest for the next drain to count, which starts there.
        overwritten = min(self.count - self.held - start, end - start)
        if overwritten > 0:
            cursor.lost += overwritten
            out = out[overwritten:]
        cursor.position = end
        return out


class EventLog:
    """Append-only, thread-safe list of `Event`s with cursors for consumers."""

    def __init__(self):
        self._events: list[Event] = []
        self._lock = threading.Lock()

    def append(self, event: Event) -> None:
        with self._lock:
            self._events.append(event)

    def all(self) -> list[Event]:
        with self._lock:
            return list(self._events)

    def cursor(self) -> Cursor:
        return Cursor(0)

    def drain(self, cursor: Cursor) -> list[Event]:
        with self._lock:
            new = self._events[cursor.position:]
        cursor.position += len(new)
        return new


class SampleSink(Protocol):
    """A consumer of the stream (MCAP file, rerun recording, live display), called from one thread:
    `open` once with the run's metadata, `write` with each batch of new records and events, `close`
    once with the stop reason ("completed", "aborted: …", "SIGTERM", …)."""

    def open(self, metadata: dict) -> None: ...

    def write(self, samples: np.ndarray, events: list[Event]) -> None: ...

    def close(self, stop_reason: str) -> None: ...
