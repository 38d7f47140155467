"""The campaign's steps on an active backend: for each step the operating point, the release of a
safe state whose cause has gone, a phase event, then the loop's periods; the run stops at the first
step that does not complete.

Hooks: `StepSequence.before_step` runs before each step's periods (an operator's pause or hold goes
there); `stop(reason)` ends the run after the current period, from any thread or a signal handler.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drivers.daq import DaqError
from vdlm_hil.run.loop import ControlLoop, Outcome, StepResult
from vdlm_hil.run.samples import Event, EventKind


@dataclass
class StepRun:
    """One step that ran: its records are `ring.buffer[first:end]`."""

    step: object  # vdlm_hil.run.campaign.Step
    first: int
    end: int
    result: StepResult


@dataclass
class StepSequence:
    """Runs a campaign's steps through a `ControlLoop` (module docstring)."""

    campaign: object
    plan: object  # vdlm_hil.run.plan.Plan
    loop: ControlLoop
    ran: list[StepRun] = field(default_factory=list)
    stop_reason: str = "completed"
    current_step: int = -1
    on_step: object = None  # called with each step before its periods (a progress bar's label)

    def stop(self, reason: str) -> None:
        """Stop after the current period (a signal, a failed log write, an operator)."""
        if not self.loop.stop_requested:
            self.loop.stop_requested = reason

    def before_step(self, step) -> None:
        """The step's operating point; a safe state released if its cause has gone (the controller
        restarts bumplessly)."""
        loop = self.loop
        loop.daq.set_operating_point(step.speed_rpm, step.delta_p_pa)
        if loop.safety.safe_state and loop.safety.release():
            loop.request_reset()

    def run(self) -> str:
        """Every step in order until one does not complete; the run's stop reason."""
        loop, period = self.loop, self.campaign.period_s
        try:
            for step, ref in zip(self.campaign.steps, self.plan.references_m):
                self.current_step = step.index
                if self.on_step is not None:
                    self.on_step(step)
                self.before_step(step)
                loop.events.append(Event(loop.k * period, EventKind.PHASE, f"step {step.index + 1}: {step.name}",
                                         step=step.index))
                first = loop.ring.count
                result = loop.run_step(ref, step.index)
                self.ran.append(StepRun(step, first, loop.ring.count, result))
                if result.outcome is not Outcome.COMPLETED:
                    self.stop_reason = result.reason if result.outcome is Outcome.STOPPED else str(result)
                    break
        except DaqError as exc:
            self.stop_reason = f"fail: {exc}"
        return self.stop_reason
