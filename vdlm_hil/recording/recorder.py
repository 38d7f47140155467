"""The recorder: drains the loop's sample ring and event log every 50 ms and feeds the run's sinks.

A thread in the loop's process copies what is new from the ring and the event log every `period_s`.
The sinks' work (JSON, compression, Arrow) then runs either

- in that thread (`Recorder(ring, events, sinks)`), or
- in a child process (`Recorder(ring, events, factories, process=True)`): the thread only pickles
  the raw records down a pipe, ~30 µs per batch, and a child with its own interpreter builds the
  sinks from the factories and runs them. This is what a real-time `vdlm-hil run` uses: the sinks
  are mostly Python, and Python work in a thread holds the interpreter lock the loop needs when it
  wakes (for up to the switch interval: 5 ms by default, 0.1 ms in a real-time `vdlm-hil run`). The
  child, once its sinks are open, runs at `nice` (+19 by default, so on a busy machine a loop at normal priority gets the CPU
  first; beside a loop under SCHED_FIFO, `LOGGER_NICE_BESIDE_FIFO`) on `cpus` if given, from its
  start (`vdlm_hil.run.realtime`'s plan: not the loop's CPU); see bench/bench_logging.py.

In-thread, writes go in slices of at most `slice_samples` records with a `yield_s` sleep between.
The loop never waits for the recorder: if it falls more than the ring's capacity behind, the oldest
records are lost, counted (`lost`) and reported as a `log_lost` event. A sink that raises is dropped
from the run (the others go on, and get a `fault` event naming it); `stop` returns what failed, so
the caller decides whether a run without that log is worth keeping. A failure also sets `failed`
(a `StopFlag`, with the reason "log write failed: <sink>: <error>") as soon as the recorder's thread
learns of it: at once in-thread, within a drain period (50 ms) from the child, which reports each
sink failure down the pipe; a logger process that ended or stopped taking batches sets it too. The
loop checks the flag every period (`ControlLoop.stop_flag`) and stops with the valve safe. If the
loop's process dies, the child sees its pipe close and finishes the files with the stop reason "fail: …".

With a twin (`vdlm_hil.twin.TwinStage`), each batch goes through it first: the residuals to the
sinks that have `write_residuals`, the residual alarms' changes to `on_residual_alarm` (in the
recorder's thread; from the child, down the pipe and handed on at the next drain, within ~0.1 s).

Sinks are called from one thread: `open` when the recorder starts (start() waits for it and
re-raises its error), `write` per batch, `close` with the stop reason after the final drain.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vdlm_hil.run.samples import SAMPLE_DTYPE, Event, EventLog, SampleRing, SampleSink
from vdlm_hil.run.stops import LOG_WRITE_FAILED

DRAIN_PERIOD_S = 0.05
SLICE_SAMPLES = 50
YIELD_S = 2e-4
LOGGER_NICE = 19
"""Niceness the logger process adds to itself: on a busy machine the loop's process gets the CPU first
(the logger has ~50 ms of slack per batch and a ring of ~65 s behind it)."""
LOGGER_NICE_BESIDE_FIFO = -10
"""The logger's niceness when the loop runs under SCHED_FIFO (on its own CPU, out of the logger's
way): ahead of the machine's other work (2 busy processes at nice 0 leave it ~80 % of its CPU),
so that its files keep up with the loop under load and a power loss costs at most ~0.3 s, but
never ahead of a real-time task (the rig node). Refused (no CAP_SYS_NICE): it stays at 0."""
CHILD_START_TIMEOUT_S = 120.0
"""The child imports numpy, mcap, rerun and builds the kinematics (a few seconds; more on a busy machine)."""


@dataclass
class RecorderReport:
    """What the recorder did: records and events handed to the sinks, records lost, sink failures,
    the time spent inside each sink's `write` (throughput) and the longest single call."""

    samples: int = 0
    events: int = 0
    lost: int = 0
    batches: int = 0
    write_s: dict[str, float] = field(default_factory=dict)
    max_write_s: dict[str, float] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)


class RecorderError(Exception):
    """The logger process could not be started or did not answer: one line with the cause."""


class StopFlag(threading.Event):
    """An event with the reason it was set (the first one): what the loop checks each period."""

    reason = ""

    def trip(self, reason: str) -> None:
        if not self.is_set():
            self.reason = reason
            self.set()


def sink_names(sinks: list[SampleSink]) -> list[str]:
    """Report names: the class name, numbered where two sinks share it."""
    names = [type(s).__name__ for s in sinks]
    return [f"{n}#{names[:k].count(n) + 1}" if names.count(n) > 1 else n for k, n in enumerate(names)]


class SinkGroup:
    """The sinks of one run, called together; a sink that raises is dropped and the others are told."""

    def __init__(self, sinks: list[SampleSink], report: RecorderReport,
                 on_error: Callable[[str, str], None] | None = None, twin=None):
        self.sinks = list(sinks)
        self.twin = twin  # a `vdlm_hil.twin.TwinStage`, or None
        self.on_error = on_error  # called with (sink name, error) on each sink's failure
        self.names = sink_names(self.sinks)
        self.report = report
        report.write_s.update(dict.fromkeys(self.names, 0.0))
        report.max_write_s.update(dict.fromkeys(self.names, 0.0))
        self._faults: list[Event] = []  # for the sinks still working, with their next write
        self._last_t = 0.0

    def open(self, metadata: dict) -> None:
        """Open every sink; if one cannot, close those opened with that cause and re-raise."""
        if self.twin is not None:
            self.twin.open()
        for k, sink in enumerate(self.sinks):
            try:
                sink.open(metadata)
            except BaseException as exc:
                for opened in self.sinks[:k]:
                    try:
                        opened.close(f"fail: {self.names[k]} could not open: {exc}")
                    except Exception:
                        pass  # the error that matters is the one re-raised
                raise

    def write(self, samples: np.ndarray, events: list[Event]) -> None:
        if len(samples):
            self._last_t = float(samples["t_s"][-1])
        events, self._faults = self._faults + list(events), []
        residuals = self.twin.process(samples) if self.twin is not None and len(samples) else None
        for k, sink in enumerate(self.sinks):
            if residuals is not None and hasattr(sink, "write_residuals"):
                self._call(k, sink.write_residuals, residuals)
            t0 = time.perf_counter()
            self._call(k, sink.write, samples, events)
            spent, name = time.perf_counter() - t0, self.names[k]
            self.report.write_s[name] += spent
            self.report.max_write_s[name] = max(self.report.max_write_s[name], spent)
        self.report.samples += len(samples)

    def close(self, stop_reason: str) -> None:
        if self._faults:
            self.write(samples=np.zeros(0, SAMPLE_DTYPE), events=[])
        for k, sink in enumerate(self.sinks):
            error = self.report.errors.get(self.names[k])
            if error is None:
                self._call(k, sink.close, stop_reason)
            else:  # finish its file if it still can, with its own failure as the reason
                try:
                    sink.close(f"fail: {error}")
                except Exception:
                    pass

    def _call(self, k: int, method, *args) -> None:
        name = self.names[k]
        if name in self.report.errors:
            return
        try:
            method(*args)
        except Exception as exc:
            self.report.errors[name] = f"{type(exc).__name__}: {exc}"
            if self.on_error is not None:
                self.on_error(name, self.report.errors[name])
            self._faults.append(Event(self._last_t, "fault", f"{name} stopped logging: {type(exc).__name__}: {exc}",
                                      action="indicate"))


class Recorder:
    """Feeds the run's sinks from `ring` and `events`; see the module docstring.

    `sinks`: `SampleSink`s (in-thread), or with `process=True` picklable callables that build them
    in the child: `functools.partial(McapSink, run_dir / "run.mcap")`,
    `functools.partial(RerunSink.from_parameters, run_dir / "run.rrd", params_file)`.
    """

    def __init__(self, ring: SampleRing, events: EventLog, sinks: list, *, process: bool = False,
                 period_s: float = DRAIN_PERIOD_S, slice_samples: int = SLICE_SAMPLES, yield_s: float = YIELD_S,
                 cpus: tuple[int, ...] | None = None, nice: int = LOGGER_NICE, twin=None, on_residual_alarm=None):
        if not period_s > 0 or slice_samples < 1:
            raise ValueError(f"period_s must be > 0 and slice_samples >= 1, got {period_s!r}, {slice_samples!r}")
        self.ring, self.events = ring, events
        self.process = process
        self.period_s, self.slice_samples, self.yield_s = period_s, slice_samples, yield_s
        self.report = RecorderReport()
        self.failed = StopFlag()
        self.cpus, self.nice = cpus, nice  # the logger process's
        self._sinks = list(sinks)
        self.twin, self.on_residual_alarm = twin, on_residual_alarm
        self._target: SinkGroup | _ChildLink | None = None
        self._cursor = ring.cursor()
        self._written = 0  # the ring's position up to which the sinks and the twin are through
        self._event_cursor = events.cursor()
        self._stop = threading.Event()
        self._stop_reason = ""
        self._last_t = 0.0  # loop time of the newest record drained: the time of the recorder's own events
        self._thread: threading.Thread | None = None

    @property
    def behind(self) -> int:
        """Records committed to the ring that the recorder has not written yet (those taken and still
        in its sinks' and the twin's hands count too: a twin's alarm comes once its batch is through)."""
        return self.ring.count - self._written

    @property
    def lost(self) -> int:
        """Records the recorder never saw (it fell more than the ring's capacity behind)."""
        return self._cursor.lost

    def start(self, metadata: dict) -> None:
        """Open every sink with the run's metadata (in the thread or the child) and start draining."""
        if self._thread is not None:
            raise RuntimeError("recorder already started")
        if self.process:
            self._target = _ChildLink(self._sinks, metadata, self.cpus, self.nice, self.twin,
                                      self.on_residual_alarm)  # raises if the child cannot open its sinks
        else:
            if self.twin is not None:
                self.twin.on_alarm = self.on_residual_alarm
            self._target = SinkGroup(self._sinks, self.report, self._sink_failed, self.twin)
        opened = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, args=(metadata, opened, failure), name="vdlm-hil recorder",
                                        daemon=True)
        self._thread.start()
        opened.wait()
        if failure:
            self._thread.join()
            raise failure[0]

    def stop(self, stop_reason: str) -> RecorderReport:
        """Drain what is left, close every sink with `stop_reason`, end the thread (and child); the report."""
        if self._thread is None:
            raise RuntimeError("recorder not started")
        self._stop_reason = stop_reason
        self._stop.set()
        self._thread.join()
        if isinstance(self._target, _ChildLink):  # the sinks' timings and failures; the counts are ours
            child = self._target.report
            self.report.write_s, self.report.max_write_s, self.report.errors = child.write_s, child.max_write_s, child.errors
        return self.report

    def _sink_failed(self, name: str, error: str) -> None:
        self.failed.trip(f"{LOG_WRITE_FAILED}: {name}: {error}")

    # ------------------------------------------------------------------ the thread
    def _run(self, metadata: dict, opened: threading.Event, failure: list) -> None:
        target = self._target
        if isinstance(target, SinkGroup):
            try:
                target.open(metadata)
            except BaseException as exc:  # re-raised by start() in the caller's thread
                failure.append(exc)
                opened.set()
                return
        opened.set()
        while not self._stop.wait(self.period_s):
            self._drain()
        while self._drain():
            pass
        target.close(self._stop_reason)

    def _drain(self) -> bool:
        """Hand everything new to the sinks; whether there was anything."""
        if isinstance(self._target, _ChildLink):  # a failure reported while there was nothing to send
            self._target.poll_failures(self._sink_failed)
        lost_before = self._cursor.lost
        new_events = self.events.drain(self._event_cursor)
        samples = self.ring.drain(self._cursor)
        if self._cursor.lost > lost_before:
            gap = self._cursor.lost - lost_before
            t = float(samples["t_s"][0]) if len(samples) else self._last_t
            self.events.append(Event(t, "log_lost", f"recorder fell behind the ring (capacity {self.ring.capacity}): "
                                                    f"{gap} records lost before this time", action="indicate"))
        if not len(samples) and not new_events:
            return False
        if len(samples):
            self._last_t = float(samples["t_s"][-1])
        self.report.batches += 1
        self.report.lost = self._cursor.lost
        self.report.events += len(new_events)
        if isinstance(self._target, _ChildLink):
            self._target.write(samples, new_events)
            self._written = self._cursor.position
            self.report.samples += len(samples)
            self._target.poll_failures(self._sink_failed)
            return True
        start = self._cursor.position - len(samples)
        for k in range(0, max(len(samples), 1), self.slice_samples):
            self._target.write(samples[k:k + self.slice_samples], new_events if k == 0 else [])
            self._written = start + min(k + self.slice_samples, len(samples))
            if self.yield_s:
                time.sleep(self.yield_s)
        return True


# ---------------------------------------------------------------------- the logger process
def _start_on(proc, cpus) -> None:
    """Start `proc` with `cpus` as its affinity from its first instruction (None: the caller's): the
    calling thread moves there for the fork and back. Pinning the child from inside pinned only its
    own thread; the threads its imports start (rerun's, numpy's) stayed on the loop's CPU."""
    own, moved = os.sched_getaffinity(0), False
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            moved = True
        except OSError:  # a CPU not allowed: the child starts where the caller runs
            pass
    try:
        proc.start()
    finally:
        if moved:
            os.sched_setaffinity(0, own)


class _ChildLink:
    """The parent's end of the logger process: starts it, forwards batches, collects its report."""

    def __init__(self, factories: list[Callable[[], SampleSink]], metadata: dict, cpus: tuple[int, ...] | None = None,
                 nice: int = LOGGER_NICE, twin=None, on_residual_alarm=None):
        ctx = multiprocessing.get_context("spawn")  # no fork of a threaded, numba-laden process
        self._conn, child_conn = ctx.Pipe()
        self.on_residual_alarm = on_residual_alarm
        self._proc = ctx.Process(target=_child_main, args=(child_conn, factories, metadata, nice, twin),
                                 name="vdlm-hil logger", daemon=True)
        _start_on(self._proc, cpus)
        child_conn.close()
        self.report = RecorderReport()
        answer = self._receive(CHILD_START_TIMEOUT_S)
        if answer[0] != "opened":
            self._proc.join(timeout=10)
            raise answer[1]

    def _receive(self, timeout_s: float):
        if not self._conn.poll(timeout_s):
            self._proc.kill()
            raise RecorderError(f"the logger process did not answer within {timeout_s:g} s")
        try:
            return self._conn.recv()
        except EOFError:
            raise RecorderError(f"the logger process ended (exit code {self._proc.exitcode})") from None

    def poll_failures(self, on_failure: Callable[[str, str], None]) -> None:
        """Hand on each sink failure the child reported, and the child's own end (it exited)."""
        try:
            while self._conn.poll():
                message = self._conn.recv()
                if message[0] == "failed":
                    on_failure(*message[1:])
                elif message[0] == "residual" and self.on_residual_alarm is not None:
                    self.on_residual_alarm(message[1])
        except (EOFError, OSError):
            pass
        if not self._proc.is_alive():
            self._note_end()
        if "logger process" in self.report.errors:
            on_failure("logger process", self.report.errors["logger process"])

    def write(self, samples: np.ndarray, events: list[Event]) -> None:
        try:
            self._conn.send(("write", samples.tobytes(), events))
        except (BrokenPipeError, ConnectionError, OSError) as exc:
            self._note_end(exc)

    def _note_end(self, exc: OSError | None = None) -> None:
        """The child's end as the reason: its exit code (waited for up to 1 s after a failed send, as
        it may still be exiting), else what the pipe said."""
        if "logger process" in self.report.errors:
            return
        if exc is not None:
            self._proc.join(timeout=1.0)
        code = self._proc.exitcode
        what = f"ended (exit code {code})" if code is not None else f"stopped taking batches ({exc})"
        self.report.errors["logger process"] = f"{what}; records since lost"

    def close(self, stop_reason: str) -> None:
        try:
            self._conn.send(("stop", stop_reason))
            while True:  # sink failures it reported meanwhile come first
                message = self._receive(CHILD_START_TIMEOUT_S)
                if message[0] == "report":
                    self.report = message[1]
                    break
        except (BrokenPipeError, ConnectionError, OSError, RecorderError) as exc:
            self.report.errors.setdefault("logger process", f"no report: {exc}")  # its end, if known, says more
        self._proc.join(timeout=30)
        self._conn.close()


def _exit_on_sigterm(signum, frame):
    raise SystemExit("SIGTERM")


def _child_main(conn, factories, metadata, nice=LOGGER_NICE, twin=None) -> None:
    """The logger process: build and open the sinks, write what arrives, report each sink failure at
    once, close on "stop" or when the parent's end of the pipe closes (the loop's process died)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the loop's to handle; it then stops us
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    report = RecorderReport()

    def failed(name: str, error: str) -> None:
        try:
            conn.send(("failed", name, error))
        except (BrokenPipeError, OSError):
            pass

    def residual(change) -> None:
        try:
            conn.send(("residual", change))
        except (BrokenPipeError, OSError):
            pass

    if twin is not None:
        twin.on_alarm = residual
    try:
        group = SinkGroup([make() for make in factories], report, failed, twin)
        group.open(metadata)
    except BaseException as exc:
        try:
            conn.send(("error", exc))
        except Exception:  # an exception that does not pickle
            conn.send(("error", RecorderError(f"{type(exc).__name__}: {exc}")))
        return
    try:  # once its sinks are open (start-up at the caller's priority, or a busy machine starves it for minutes),
        if nice:  # the logger yields the CPU to the loop when they compete; its threads follow (Linux: per thread)
            for tid in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ("0",):
                os.setpriority(os.PRIO_PROCESS, int(tid), os.getpriority(os.PRIO_PROCESS, int(tid)) + nice)
    except OSError:
        pass
    conn.send(("opened", None))
    reason = "fail: the loop's process ended without stopping the recorder"
    try:
        while True:
            try:
                message = conn.recv()
            except EOFError:
                break
            if message[0] == "stop":
                reason = message[1]
                break
            _, raw, events = message
            group.write(np.frombuffer(raw, dtype=SAMPLE_DTYPE), events)
    except SystemExit as exc:
        reason = f"fail: logger process {exc}"
    finally:
        group.close(reason)
        try:
            conn.send(("report", report))
        except (BrokenPipeError, OSError):
            pass
