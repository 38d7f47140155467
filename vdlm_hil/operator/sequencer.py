"""The campaign's steps as the operator and the campaign's safe-state policy make them run.

`Sequencer.run` runs the planned steps through the `ControlLoop`, one `Attempt` each (more with
`retry`):

- A safe state ends the step in the period it begins (`ControlLoop.end_on_safe_state`); then the
  campaign's `[safe_state] policy` decides: `abort` stops the run; `continue` goes on with the next
  step; `retry` runs the step again, `retries` times at most, then aborts.
- Before the step that follows a safe state the run recovers: the valve stays safe until no
  safe-state alarm has been active for `clear_for_s` (within `recovery_timeout_s` of the safe
  state's start, else the run aborts), then the setpoint
  goes from the measured actuator length to where that step's reference begins along Eq 7
  (`controller.reapproach_reference`, `reapproach_settling_time_s`): never a step.
- Pause (`OperatorControl`) stops the step's clock: the loop holds the measured length under
  control (or the valve safe, `on_pause = "safe_state"`) in pieces of `HOLD_CHUNK_PERIODS` until
  resume, skip or abort; resume runs the rest of the step from the measured length along Eq 7
  (`controller.resume_reference`, with the step's settling time, else the re-approach's).
  In simulated pacing a pause is held at the wall clock's rate (loop time must not race ahead
  while the run waits for a person).

Periods outside a step's clock (pause, recovery) carry step -1 in the records; `step_clock` gives
a step's own records and their time on its clock, which is what the step is judged on. Every
policy decision and every recovery is an `Event` of kind "recovery".
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vdlm_hil.run.controller import hold_reference, reapproach_reference, resume_reference
from vdlm_hil.run.loop import Outcome, StepResult
from vdlm_hil.run.samples import Event, EventKind, EventLog

if TYPE_CHECKING:
    from drivers.daq import DaqBackend
    from vdlm_hil.operator.control import OperatorControl
    from vdlm_hil.run.campaign import Campaign, Step
    from vdlm_hil.run.loop import ControlLoop
    from vdlm_hil.run.plan import Plan

HOLD_CHUNK_PERIODS = 20
"""A pause or a recovery runs the loop in pieces of this many periods; a command acts within one."""
MAX_HELD_S = 600.0
"""Pauses and recoveries of one run together may last this long (the ring holds them beyond the
plan; np.zeros takes the memory only as records come); then the run aborts, the valve safe."""


@dataclass(frozen=True)
class Attempt:
    """One run of a step: its records are ring.buffer[first:last]."""

    step: Step
    first: int
    last: int
    outcome: StepResult  # completed, skipped, safe state, aborted or stopped, with its cause
    attempt: int = 1


def ring_capacity(campaign: Campaign, plan: Plan) -> int:
    """Records a run may need: the plan (again per retry), pauses and recoveries, a margin."""
    planned = sum(len(r) for r in plan.references_m)
    policy = campaign.safe_state
    retried = policy.retries * max(len(r) for r in plan.references_m) if policy.policy == "retry" else 0
    return planned + retried + int(round(MAX_HELD_S / campaign.period_s)) + 4096


def step_clock(records: np.ndarray, step_index: int) -> tuple[np.ndarray, np.ndarray]:
    """A step's own records (not its paused periods) and their time [s] on the step's clock: loop
    time since the step began, less the time spent paused before each record."""
    if not len(records):
        return records, np.zeros(0)
    own = records["step"] == step_index
    dt = np.diff(records["t_s"], prepend=records["t_s"][0])
    clock = np.cumsum(np.where(own, dt, 0.0))
    return records[own], clock[own] - (clock[own][0] if np.any(own) else 0.0)


class Sequencer:
    """Runs a planned campaign through a loop (see the module docstring)."""

    def __init__(self, campaign: Campaign, plan: Plan, loop: ControlLoop, daq: DaqBackend, events: EventLog,
                 control: OperatorControl | None = None, *, tolerance_fraction: float = 0.02,
                 on_step: Callable[[Step, str], None] | None = None):
        self.campaign, self.plan, self.loop, self.daq, self.events = campaign, plan, loop, daq, events
        self.control = control
        self.tolerance = tolerance_fraction
        self.on_step = on_step or (lambda step, state: None)
        self.period_s = campaign.period_s
        self.held_periods = 0
        self.attempts: list[Attempt] = []  # filled as the steps run
        self.current_step = -1  # the step running (its index), for events from other layers (faults)
        self._pending_skip = False

    # ------------------------------------------------------------------ helpers
    def _now(self) -> float:
        return self.loop.k * self.period_s

    def _event(self, cause: str, action: str, step: int) -> None:
        self.events.append(Event(self._now(), EventKind.RECOVERY, cause, action=action, step=step))

    def _percent(self, l14_m: float) -> str:
        return f"{100 * self.loop.est.map.fraction_at(l14_m):.1f} %"

    def _hold_chunk(self, l14_m: float, step, paced: bool = False) -> StepResult:
        """One piece of a hold outside the step's clock (`paced`: at the wall clock's rate also in
        simulated pacing, for a pause); aborted once `MAX_HELD_S` is spent."""
        if self.held_periods * self.period_s >= MAX_HELD_S:
            return StepResult(Outcome.ABORTED, f"held (paused or recovering) for {MAX_HELD_S:g} s, the most one run may")
        self.held_periods += HOLD_CHUNK_PERIODS
        t0 = time.perf_counter()
        outcome = self.loop.run_step(hold_reference(l14_m, HOLD_CHUNK_PERIODS), step.index, record_step=-1)
        if paced and not self.loop.config.realtime:  # a person's pause in wall time, also on the simulated clock
            time.sleep(max(0.0, HOLD_CHUNK_PERIODS * self.period_s - (time.perf_counter() - t0)))
        return outcome

    def _take_interrupt(self) -> str:
        what, self.loop.interrupt = self.loop.interrupt, ""
        return what

    # ------------------------------------------------------------------ the campaign
    def run(self) -> tuple[list[Attempt], str]:
        """Every step as the policy and the operator make it run; the attempts and the stop reason
        ("completed", or what stopped the run: an abort alarm, a signal, the operator, the policy)."""
        policy = self.campaign.safe_state
        loop, steps = self.loop, self.campaign.steps
        attempts = self.attempts
        retried = [0] * len(steps)
        recover = False
        i = 0
        loop.end_on_safe_state = True
        while i < len(steps):
            step, ref = steps[i], self.plan.references_m[i]
            self.current_step = step.index
            if self.control is not None:
                self.control.step = step.index
            self.on_step(step, "")
            self.daq.set_operating_point(step.speed_rpm, step.delta_p_pa)
            if recover:
                outcome = self._recover(step, float(ref[0]))
                recover = False
                if outcome.outcome is not Outcome.COMPLETED:
                    return attempts, _stop_reason(outcome)
            n = retried[i] + 1
            self.events.append(Event(self._now(), EventKind.PHASE, f"step {step.index + 1}: {step.name}"
                                     + (f" (attempt {n})" if n > 1 else ""), step=step.index))
            first = loop.ring.count
            outcome = self._skipped() if self._pending_skip else self._run_step(step, ref)
            attempts.append(Attempt(step, first, loop.ring.count, outcome, n))
            if outcome.outcome in (Outcome.COMPLETED, Outcome.SKIPPED):
                i += 1
                continue
            if outcome.outcome is not Outcome.SAFE_STATE:
                return attempts, _stop_reason(outcome)
            where = f"step {step.index + 1} ({step.name!r})"
            if policy.policy == "abort":
                self._event(f"{outcome} in {where}; policy abort: the run stops", "abort", step.index)
                return attempts, f"aborted: {outcome} (policy abort)"
            if policy.policy == "retry":
                if retried[i] >= policy.retries:
                    self._event(f"{outcome} in {where}; policy retry: {policy.retries} retries spent, the run stops",
                                "abort", step.index)
                    return attempts, f"aborted: {outcome} ({policy.retries} retries spent)"
                retried[i] += 1
                self._event(f"{outcome} in {where}; policy retry: attempt {retried[i] + 1} of "
                            f"{policy.retries + 1} after the recovery", "retry", step.index)
            else:
                nxt = f"step {i + 2}" if i + 1 < len(steps) else "the end of the campaign"
                self._event(f"{outcome} in {where}; policy continue: {nxt} follows after the recovery", "continue",
                            step.index)
                i += 1
            recover = True
        return attempts, "completed"

    def _skipped(self) -> StepResult:
        self._pending_skip = False
        return StepResult(Outcome.SKIPPED, self.control.skip_text)

    # ------------------------------------------------------------------ one step
    def _run_step(self, step, ref: np.ndarray) -> StepResult:
        """The step's periods, with the operator's pauses and skips (see the module docstring)."""
        loop = self.loop
        reference, j = ref, 0
        if self.control is not None and self.control.paused:  # paused during the recovery: the step starts paused
            loop.interrupt = "pause"
        while True:
            k0 = loop.k
            outcome = loop.run_step(reference[j:], step.index)
            j = min(len(reference), j + loop.k - k0)
            if outcome.outcome is not Outcome.INTERRUPTED:
                return outcome
            what = self._take_interrupt()
            if what == "skip":
                return self._skipped()
            outcome = self._pause(step)
            if outcome.outcome is not Outcome.RESUMED:
                return outcome
            if j >= len(reference):
                return StepResult(Outcome.COMPLETED)
            settle = step.settling_time_s or self.campaign.safe_state.reapproach_settling_time_s
            rest = resume_reference(loop.est.l14_m, reference[j:], settle, self.period_s, self.tolerance)
            reference, j = np.concatenate([reference[:j], rest]), j
            self._event(f"resumed: the rest of step {step.index + 1} from {self._percent(loop.est.l14_m)} "
                        f"to {self._percent(float(rest[-1]))} along Eq 7 (T_s {settle:g} s)", "resume", step.index)

    def _pause(self, step) -> StepResult:
        """Hold until resume (RESUMED), skip (SKIPPED) or what else ends the run or the step."""
        loop, safety, control = self.loop, self.loop.safety, self.control
        held = loop.est.l14_m
        safe = self.campaign.safe_state.on_pause == "safe_state"
        self.on_step(step, "PAUSED")
        if safe:
            safety.enter_safe_state("operator pause")
        loop.end_on_safe_state = False
        try:
            while control.paused:
                outcome = self._hold_chunk(held, step, paced=True)
                if outcome.outcome is Outcome.INTERRUPTED:
                    if self._take_interrupt() == "skip":
                        return self._skipped()
                    continue
                if outcome.outcome is not Outcome.COMPLETED:
                    return outcome
                if not safe and safety.safe_state:  # an alarm took the safe state while paused
                    return StepResult(Outcome.SAFE_STATE, safety.safe_cause)
        finally:
            loop.end_on_safe_state = True
            self.on_step(step, "")
        if loop.stop_requested:
            return StepResult(Outcome.STOPPED, loop.stop_requested)
        if loop.interrupt == "skip":
            self._take_interrupt()
            return self._skipped()
        if safe and not safety.release():
            return StepResult(Outcome.SAFE_STATE, f"{', '.join(safety.active_safe_alarms())} active at the resume")
        loop.request_reset()  # bumpless: the PI takes over from the command held
        return StepResult(Outcome.RESUMED)

    # ------------------------------------------------------------------ recovery
    def _recover(self, step, target_m: float) -> StepResult:
        """After a safe state: wait for the alarms to clear, then re-approach target_m along Eq 7."""
        loop, safety = self.loop, self.loop.safety
        policy = self.campaign.safe_state
        start = self._now()
        while True:
            loop.end_on_safe_state = False
            while True:
                now = self._now()
                active = safety.active_safe_alarms()
                if not active and now - safety.last_safe_alarm_s >= policy.clear_for_s - 1e-9 and safety.release():
                    break
                if now - start > policy.recovery_timeout_s:
                    loop.end_on_safe_state = True
                    what = f"{', '.join(active)} active" if active else f"not clear for {policy.clear_for_s:g} s"
                    return StepResult(Outcome.ABORTED, f"safe state did not clear within {policy.recovery_timeout_s:g} s ({what})")
                outcome = self._hold_chunk(loop.est.l14_m, step)
                if outcome.outcome is Outcome.INTERRUPTED:
                    self._pending_skip |= self._take_interrupt() == "skip"
                    continue
                if outcome.outcome is not Outcome.COMPLETED:
                    loop.end_on_safe_state = True
                    return outcome
            loop.end_on_safe_state = True
            loop.request_reset()
            ts = policy.reapproach_settling_time_s
            ref = reapproach_reference(loop.est.l14_m, target_m, ts, self.period_s, self.tolerance)
            self._event(f"safe state left after {self._now() - start:.3f} s: re-approach from "
                        f"{self._percent(loop.est.l14_m)} to {self._percent(target_m)} along Eq 7 (T_s {ts:g} s) "
                        f"before step {step.index + 1}", "reapproach", step.index)
            outcome = loop.run_step(ref, step.index, record_step=-1)
            if outcome.outcome is Outcome.INTERRUPTED:  # the re-approach starts again from where it stands
                if self._take_interrupt() == "skip":
                    self._pending_skip = True
                    continue
                outcome = self._pause(step)
                if outcome.outcome is Outcome.SKIPPED:  # the step to come is skipped after the re-approach
                    self._pending_skip = True
                if outcome.outcome in (Outcome.RESUMED, Outcome.SKIPPED):
                    continue
            if outcome.outcome is not Outcome.SAFE_STATE:
                return outcome
            self._event(f"{outcome} during the re-approach; recovering again", "recover", step.index)


def _stop_reason(outcome: StepResult) -> str:
    """The run's stop reason from the outcome that ended it (stopped by SIGINT → "SIGINT")."""
    return outcome.reason if outcome.outcome is Outcome.STOPPED else str(outcome)
