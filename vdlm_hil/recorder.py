"""The logger thread: drains the loop's sample ring and event log in batches and feeds the sinks.

Every `period_s` (50 ms) the thread copies what is new from the ring and the event log and hands it
to each sink's `write`, in slices of at most `slice_samples` records; between slices it sleeps for
`yield_s`, so the loop thread, which shares the interpreter lock, waits at most one slice's work when
it wakes (a slice of 50 records costs both sinks ~2 ms; see bench/bench_logging.py). The loop never
waits for the thread: if the thread falls more than the ring's capacity behind, the oldest records
are lost, counted (`lost`) and reported as a `log_lost` event. A sink that raises is dropped from
the run (the others go on) and reported as a `fault` event naming it; `stop` returns what failed,
so the caller decides whether a run without that log is worth keeping.

Sinks are called from the thread only: `open` when the recorder starts (start() waits for it and
re-raises its error), `write` per slice, `close` with the stop reason after the final drain.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from vdlm_hil.samples import Event, EventLog, SampleRing, SampleSink

DRAIN_PERIOD_S = 0.05
SLICE_SAMPLES = 50
YIELD_S = 2e-4


@dataclass
class RecorderReport:
    """What the recorder did: records and events handed to the sinks, records lost, sink failures,
    and the time spent inside each sink's `write` (for throughput)."""

    samples: int = 0
    events: int = 0
    lost: int = 0
    batches: int = 0
    write_s: dict[str, float] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)


def sink_names(sinks: list[SampleSink]) -> list[str]:
    """Report names: the class name, numbered where two sinks share it."""
    names = [type(s).__name__ for s in sinks]
    return [f"{n}#{names[:k].count(n) + 1}" if names.count(n) > 1 else n for k, n in enumerate(names)]


class Recorder:
    """Feeds `sinks` from `ring` and `events` in a background thread; see the module docstring."""

    def __init__(self, ring: SampleRing, events: EventLog, sinks: list[SampleSink], *, period_s: float = DRAIN_PERIOD_S,
                 slice_samples: int = SLICE_SAMPLES, yield_s: float = YIELD_S):
        if not period_s > 0 or slice_samples < 1:
            raise ValueError(f"period_s must be > 0 and slice_samples >= 1, got {period_s!r}, {slice_samples!r}")
        self.ring, self.events = ring, events
        self.sinks = list(sinks)
        self.period_s, self.slice_samples, self.yield_s = period_s, slice_samples, yield_s
        self._names = {id(s): name for s, name in zip(self.sinks, sink_names(self.sinks))}
        self.report = RecorderReport(write_s=dict.fromkeys(self._names.values(), 0.0))
        self._cursor = ring.cursor()
        self._event_cursor = events.cursor()
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._open_error: BaseException | None = None
        self._stop_reason = ""
        self._last_t = 0.0  # loop time of the newest record drained: the time of the recorder's own events
        self._thread: threading.Thread | None = None

    @property
    def lost(self) -> int:
        """Records the recorder never saw (it fell more than the ring's capacity behind)."""
        return self._cursor.lost

    def start(self, metadata: dict) -> None:
        """Open every sink with the run's metadata (in the thread) and start draining."""
        if self._thread is not None:
            raise RuntimeError("recorder already started")
        self._thread = threading.Thread(target=self._run, args=(metadata,), name="vdlm-hil recorder", daemon=True)
        self._thread.start()
        self._opened.wait()
        if self._open_error is not None:
            self._thread.join()
            raise self._open_error

    def stop(self, stop_reason: str) -> RecorderReport:
        """Drain what is left, close every sink with `stop_reason`, end the thread; the report."""
        if self._thread is None:
            raise RuntimeError("recorder not started")
        self._stop_reason = stop_reason
        self._stop.set()
        self._thread.join()
        return self.report

    # ------------------------------------------------------------------ the thread
    def _run(self, metadata: dict) -> None:
        opened = []
        try:
            for sink in self.sinks:
                sink.open(metadata)
                opened.append(sink)
        except BaseException as exc:  # re-raised by start() in the caller's thread
            failed = self._names[id(self.sinks[len(opened)])]
            for sink in opened:
                self._call(sink, sink.close, f"fail: {failed} could not open: {exc}")
            self._open_error = exc
            self._opened.set()
            return
        self._opened.set()
        while not self._stop.wait(self.period_s):
            self._drain()
        while self._drain():
            pass
        for sink in self.sinks:
            error = self.report.errors.get(self._names[id(sink)])
            if error is None:
                self._call(sink, sink.close, self._stop_reason)
            else:  # finish its file if it still can, with its own failure as the reason
                try:
                    sink.close(f"fail: {error}")
                except Exception:
                    pass

    def _drain(self) -> bool:
        """Hand everything new to the sinks; whether there was anything."""
        lost_before = self._cursor.lost
        new_events = self.events.drain(self._event_cursor)
        samples = self.ring.drain(self._cursor)
        if self._cursor.lost > lost_before:
            gap = self._cursor.lost - lost_before
            t = float(samples["t_s"][0]) if len(samples) else self._last_t
            event = Event(t, "log_lost", f"recorder fell behind the ring (capacity {self.ring.capacity}): "
                                         f"{gap} records lost before this time", action="indicate")
            self.events.append(event)
        if not len(samples) and not new_events:
            return False
        if len(samples):
            self._last_t = float(samples["t_s"][-1])
        self.report.batches += 1
        self.report.lost = self._cursor.lost
        self.report.events += len(new_events)
        for k in range(0, max(len(samples), 1), self.slice_samples):
            part = samples[k:k + self.slice_samples]
            for sink in self.sinks:
                t0 = time.perf_counter()
                self._call(sink, sink.write, part, new_events if k == 0 else [])
                self.report.write_s[self._names[id(sink)]] += time.perf_counter() - t0
            self.report.samples += len(part)
            if self.yield_s:
                time.sleep(self.yield_s)
        return True

    def _call(self, sink, method, *args) -> None:
        """Call a sink; one that raises is dropped and reported (other sinks go on)."""
        if self._names[id(sink)] in self.report.errors:
            return
        try:
            method(*args)
        except Exception as exc:
            name = self._names[id(sink)]
            self.report.errors[name] = f"{type(exc).__name__}: {exc}"
            self.events.append(Event(self._last_t, "fault", f"{name} stopped logging: {type(exc).__name__}: {exc}",
                                     action="indicate"))
