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
from typing import Protocol

import numpy as np

from drivers.daq import CHANNELS

SAMPLE_FIELDS = [
    ("period", np.int64),  # period number from 0
    ("t_s", np.float64),  # the loop's time at the period's deadline (simulated or monotonic since start)
    ("daq_t_s", np.float64),  # time of the measurement on the DAQ's clock
    ("lateness_s", np.float64),  # wake-up time minus deadline
    ("work_s", np.float64),  # read → write duration
    ("step", np.int32),  # campaign step index, -1 outside steps
    *[(name, np.float64) for name in CHANNELS],  # measured channels, SI, pressures absolute
    ("fresh_mask", np.uint16),  # bit k: channel k updated this period
    ("displacement", np.float64),  # fractional displacement from the Hall position (0 … 1)
    ("setpoint", np.float64),  # fractional displacement setpoint
    ("force_n", np.float64),  # actuator force, both actuators: sum of p_cap·A_cap - p_rod·A_rod
    ("force1_n", np.float64),  # actuator 1 alone
    ("force2_n", np.float64),  # actuator 2 alone
    ("valve_command", np.float64),  # sent this period, -1 … 1
    ("pi_p", np.float64),  # proportional part of the controller output
    ("pi_i", np.float64),  # integral part
    ("alarm_bits", np.uint32),  # bit per alarm that is active
    ("safe_state", np.bool_),  # the valve is held at its safe value
]
SAMPLE_DTYPE = np.dtype(SAMPLE_FIELDS)


@dataclass(frozen=True)
class Event:
    """Something that happened at t_s [s, loop time]: an alarm, a phase change, a fault, the stop."""

    t_s: float
    kind: str  # "alarm", "alarm_cleared", "phase", "fault", "overrun", "stop", ...
    cause: str  # human-readable, one line
    channel: str = ""
    value: float = float("nan")
    action: str = ""  # "indicate", "safe_state", "abort", ...
    step: int = -1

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
        overwritten = self.count - self.held - start  # records whose slots the producer reached during the copy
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
