"""The fixed-rate loop: read → estimate → safety → control → write, once per period, on absolute deadlines.

Pacing. Real time: period k's deadline is start + k·period on `time.perf_counter_ns`; the loop sleeps
until `spin_s` before it and spins the rest (plain `sleep` here wakes ~90 µs late at the median).
Simulated time: the deadline is k·period of simulated time and the loop does not wait (as fast as the
computer allows), except for its logs: with `logs_behind` set it stays at most `SIMULATED_LEAD_PERIODS`
ahead of the records the recorder has taken, so a fast computer neither outruns the ring (lost records)
nor ends a run before a failed log can stop it. Both run the same period function; only the clock differs.

Per period the record in the `SampleRing` holds lateness (wake-up − deadline) and work time
(read → write). Overrun policy: a period overruns when its work ends after the next period's
deadline. The loop counts it, logs an `overrun` event, and skips the deadlines already missed rather
than running them back to back (the record's `period` numbers jump, the schedule keeps its phase);
the safety's `loop_overruns` alarm aborts the run once the count exceeds its budget. Simulated time
never overruns.

The backend is driven through its period interface with the loop's clock passed in:
`daq.read(t_s, period_s)` and `daq.write(t_s, period_s, command)`, t_s the period's time on the
schedule (the deadline's, simulated or since `start`). Its lifecycle (configure, activate,
deactivate, close) is the runner's.

Hooks: `run_step` keeps the schedule (deadlines, overruns, the stop request) and calls
`run_period` once per period (read → estimate → safety → control → write → record); `wait` is how a
real-time period waits for its deadline (sleep, then spin); `stop_requested` set from anywhere stops
the loop after the current period.

Hot path: no file I/O and no array allocation; the record is written through column views made once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from drivers.daq import CHANNELS, DaqBackend
from vdlm_hil.run.controller import PiController
from vdlm_hil.run.estimator import Estimator
from vdlm_hil.run.safety import Safety
from vdlm_hil.run.samples import Event, EventKind, EventLog, SampleRing


SIMULATED_LEAD_PERIODS = 500
"""How far (0.5 s at 1 kHz) a loop in simulated time may run ahead of its recorder's drains (every 50 ms)."""


@dataclass(frozen=True)
class LoopConfig:
    """Loop rate and pacing: `realtime` False runs in simulated time."""

    period_s: float = 1e-3
    realtime: bool = False
    spin_s: float = 200e-6  # the last part of each wait is spent spinning

    def __post_init__(self):
        if not self.period_s > 0:
            raise ValueError(f"period_s must be > 0, got {self.period_s!r}")
        if not 0 <= self.spin_s <= self.period_s:
            raise ValueError(f"spin_s must lie in [0, period_s], got {self.spin_s!r}")


def wait_until(deadline_ns: int, spin_ns: int) -> int:
    """Sleep until spin_ns before the deadline, spin the rest; returns the wake-up time [ns]."""
    now = time.perf_counter_ns()
    if deadline_ns - now > spin_ns:
        time.sleep((deadline_ns - now - spin_ns) * 1e-9)
    now = time.perf_counter_ns()
    while now < deadline_ns:
        now = time.perf_counter_ns()
    return now


def bare_loop_ns(periods: int, period_ns: int, spin_ns: int, work=None) -> np.ndarray:
    """A loop that only waits for its deadlines and calls `work()` (the control loop's wait and
    overrun policy, a fixed job instead of its period) for `periods` of schedule: per period run,
    its number on the schedule (an overrun skips the deadlines it missed, as the loop does), its
    lateness and its work [ns] — what the machine alone gives the loop's pacing
    (`vdlm_hil.run.realtime.measure_machine`)."""
    out = np.zeros((periods, 3), np.int64)  # k, lateness, work; filled in place
    i = k = 0
    start = time.perf_counter_ns() + period_ns
    while k < periods:
        deadline = start + k * period_ns
        wake = wait_until(deadline, spin_ns)
        if work is not None:
            work()
        end = time.perf_counter_ns()
        out[i] = k, wake - deadline, end - wake
        i += 1
        k += 1
        if end > deadline + period_ns:  # an overrun: the deadlines already behind us are skipped
            k += (end - deadline) // period_ns
    return out[:i]


class Outcome(StrEnum):
    """How a step's periods ended."""

    COMPLETED = "completed"
    ABORTED = "aborted"  # an abort alarm
    STOPPED = "stopped"  # `stop_requested` (a signal, a failed log write, an operator's abort)
    INTERRUPTED = "interrupted"  # `interrupt`: the operator's pause or skip
    SAFE_STATE = "safe state"  # with `end_on_safe_state`: the period a safe state began
    SKIPPED = "skipped"  # the operator skipped the step (the sequencer's, not the loop's)
    RESUMED = "resumed"  # a pause ended by resume (the sequencer's, inside a step)


@dataclass(frozen=True)
class StepResult:
    """A step's outcome and its cause ("" when completed); `str()` gives "completed",
    "aborted: <cause>", "stopped: <reason>", "interrupted: <what>", "safe state: <cause>" or
    "skipped: <why>", the form in the summary."""

    outcome: Outcome
    reason: str = ""

    def __str__(self) -> str:
        return f"{self.outcome}: {self.reason}" if self.reason else str(self.outcome)


class ControlLoop:
    """One run's loop; `run_step` runs the periods of one campaign step (see the module docstring)."""

    def __init__(self, daq: DaqBackend, estimator: Estimator, safety: Safety, controller: PiController,
                 ring: SampleRing, events: EventLog, config: LoopConfig):
        self.daq, self.est, self.safety, self.ctrl = daq, estimator, safety, controller
        self.ring, self.events, self.config = ring, events, config
        self.period_ns = int(round(config.period_s * 1e9))
        self.spin_ns = int(round(config.spin_s * 1e9))
        self.k = 0  # the next period's number
        self.start_ns = 0
        self.applied = 0.0  # the valve command written last
        self.overruns = 0
        self.skipped = 0
        self.logs_behind = None  # in simulated time: records committed and not yet taken by the recorder
        self.lead_periods = SIMULATED_LEAD_PERIODS  # how far ahead of them (less where the recorder's twin decides alarms)
        self.stop_requested = ""  # set from a signal handler: the loop stops after the current period
        self.stop_flag = None  # an Event with a `reason` (the recorder's `failed`): checked every period, stops likewise
        self.interrupt = ""  # set by the operator's control (pause, skip): the step ends after the current period
        self.end_on_safe_state = False  # the step ends in the period a safe state begins (the campaign's policy)
        self._started = False
        self._reset_pending = True
        buf = ring.buffer
        self._record_columns = tuple(buf[n] for n in (
            "period", "t_s", "daq_t_s", "lateness_s", "work_s", "step", "fresh_mask", "displacement", "setpoint",
            "force_n", "force1_n", "force2_n", "valve_command", "pi_p", "pi_i", "alarm_bits", "safe_state"))
        first = buf.dtype.fields[CHANNELS[0]][1]
        assert all(buf.dtype.fields[c][1] == first + 8 * k for k, c in enumerate(CHANNELS))
        self._channels = np.ndarray((ring.capacity, len(CHANNELS)), np.float64, buf, first, (buf.itemsize, 8))

    def start(self) -> None:
        """Fix the schedule's origin (call once, just before the first step)."""
        self.start_ns = time.perf_counter_ns()
        self._started = True

    def request_reset(self) -> None:
        """Bumpless restart of the controller at the next period (after a safe state)."""
        self._reset_pending = True

    def wait(self, deadline_ns: int) -> int:
        """Wait for a real-time period's deadline; the wake-up time [ns] (sleep, then spin)."""
        return wait_until(deadline_ns, self.spin_ns)

    def run_step(self, reference_m: np.ndarray, step: int, record_step: int | None = None) -> StepResult:
        """Run the step's periods, `reference_m` holding the actuator length [m] for each (a skipped
        deadline skips its entry, so the step lasts its duration on the schedule). `record_step`: the
        records' step number if not `step` (-1: periods outside the step's clock, e.g. a pause)."""
        if not self._started:
            self.start()
        realtime = self.config.realtime
        period_ns, period_s = self.period_ns, self.config.period_s
        safety = self.safety
        stop_flag = self.stop_flag
        k0, n = self.k, len(reference_m)
        record = step if record_step is None else record_step
        while self.k - k0 < n:
            k = self.k
            deadline_ns = self.start_ns + k * period_ns
            if realtime:
                wake_ns = self.wait(deadline_ns)
                t_s = (deadline_ns - self.start_ns) * 1e-9
            else:
                if self.logs_behind is not None and k % 10 == 0:
                    self._wait_for_logs(stop_flag)
                wake_ns = deadline_ns = time.perf_counter_ns()  # simulated time is never late
                t_s = k * period_s
            end_ns = self.run_period(k, t_s, wake_ns, deadline_ns, float(reference_m[k - k0]), step, record)
            self.k = k + 1
            if realtime and end_ns > deadline_ns + period_ns:
                missed = (end_ns - deadline_ns) // period_ns  # deadlines already behind us
                self.overruns += 1
                self.skipped += missed
                self.k = k + missed + 1
                safety.overruns = self.overruns
                self.events.append(Event(t_s, EventKind.OVERRUN, f"period {k} ended {(end_ns - deadline_ns) * 1e-6:.3f} ms "
                                         f"after its deadline; {missed} deadline(s) skipped",
                                         value=(end_ns - deadline_ns) * 1e-9, action="indicate", step=step))
            if safety.abort:
                return StepResult(Outcome.ABORTED, safety.abort_cause)
            if self.stop_requested:
                return StepResult(Outcome.STOPPED, self.stop_requested)
            if stop_flag is not None and stop_flag.is_set():
                return StepResult(Outcome.STOPPED, stop_flag.reason)
            if self.interrupt:
                return StepResult(Outcome.INTERRUPTED, self.interrupt)
            if self.end_on_safe_state and safety.safe_state:
                return StepResult(Outcome.SAFE_STATE, safety.safe_cause)
        return StepResult(Outcome.COMPLETED)

    def _wait_for_logs(self, stop_flag) -> None:
        """Simulated time: sleep while the recorder is more than `SIMULATED_LEAD_PERIODS` behind."""
        while self.logs_behind() > self.lead_periods and not (stop_flag is not None and stop_flag.is_set()):
            time.sleep(1e-3)

    def run_period(self, k: int, t_s: float, wake_ns: int, deadline_ns: int, reference_m: float, step: int,
                   record_step: int | None = None) -> int:
        """One period at t_s [s] (read → estimate → safety → control → write), its record committed
        to the ring under `record_step` (default `step`); the time its work ended [ns]."""
        period_s = self.config.period_s
        daq, est, safety, ctrl, ring = self.daq, self.est, self.safety, self.ctrl, self.ring
        m = daq.read(t_s, period_s)
        est.update(m)
        safe = safety.check(t_s, step, m)
        if safe is not None:
            u = safe
            self._reset_pending = True
        else:
            if self._reset_pending:
                ctrl.reset(reference_m, est.l14_m, self.applied)
                self._reset_pending = False
            u = ctrl.update(reference_m, est.l14_m)
        daq.write(t_s, period_s, u)
        self.applied = u
        end_ns = time.perf_counter_ns()
        i = ring.count % ring.capacity
        (c_period, c_t, c_daq_t, c_late, c_work, c_step, c_fresh, c_disp, c_set, c_f, c_f1, c_f2, c_u, c_p, c_i,
         c_bits, c_safe) = self._record_columns
        c_period[i] = k
        c_t[i] = t_s
        c_daq_t[i] = m.t_s
        c_late[i] = (wake_ns - deadline_ns) * 1e-9
        c_work[i] = (end_ns - wake_ns) * 1e-9
        c_step[i] = step if record_step is None else record_step
        self._channels[i] = m.values
        fresh = m.fresh
        mask = 0
        for b in range(len(fresh)):
            if fresh[b]:
                mask |= 1 << b
        c_fresh[i] = mask
        c_disp[i] = est.displacement
        c_set[i] = est.map.fraction_at(reference_m)
        c_f[i] = est.force_n
        c_f1[i] = est.force1_n
        c_f2[i] = est.force2_n
        c_u[i] = u
        c_p[i] = ctrl.p
        c_i[i] = ctrl.i
        c_bits[i] = safety.alarm_bits
        c_safe[i] = safe is not None
        ring.commit()
        return end_ns
