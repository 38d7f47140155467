"""The operator's commands to a running campaign: pause, resume, abort, skip, note.

They come from threads (the key reader of the run's terminal, the control socket of `vdlm-hil ctl`)
and take effect between two periods of the loop: `submit` only sets the loop's flags
(`ControlLoop.interrupt` for pause and skip, `stop_requested` for abort) and `paused`; the
`Sequencer` does the rest. Every accepted command is an `Event` of kind "operator" at the loop's
time, with its source (`channel`: "keyboard", "ctl pid 1234 (user)"), the action and the text (the
abort's reason, the note), so it lands in run.mcap, run.rrd and the summary like any event.

Decisions: abort needs a reason (the summary's stop reason is "operator abort: <reason>", exit 3);
skip ends the current step as "skipped" (a skipped step is not a pass: the run then exits 1); skip or
abort while paused ends the pause; resume when not paused and pause when paused are refused, so a
second terminal learns the state it acts on.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from vdlm_hil.run.samples import Event, EventKind, EventLog

ACTIONS = ("pause", "resume", "abort", "skip", "note")


@dataclass(frozen=True)
class Reply:
    """What a command did: accepted or not, and a line for whoever sent it."""

    ok: bool
    message: str


class OperatorControl:
    """Commands to one run; `attach` the loop before the steps start."""

    def __init__(self, events: EventLog, period_s: float):
        self.events = events
        self.period_s = period_s
        self.loop = None
        self.paused = False
        self.step = -1  # the step running (the sequencer sets it)
        self.skip_text = ""
        self._lock = threading.Lock()

    def attach(self, loop) -> None:
        self.loop = loop

    def now_s(self) -> float:
        """The loop's time: the period about to run."""
        return (self.loop.k if self.loop is not None else 0) * self.period_s

    def stop(self, reason: str) -> None:
        """Stop the run after the current period, the valve safe, as an abort does (a pause ends);
        the caller records why (the session, when the control socket is lost)."""
        with self._lock:
            if self.loop is not None:
                self.loop.stop_requested = reason
            self.paused = False

    def submit(self, action: str, text: str = "", source: str = "") -> Reply:
        """Apply one command (see the module docstring); thread-safe, never waits for the loop."""
        text = " ".join(text.split())  # one line in every log
        with self._lock:
            if action not in ACTIONS:
                return Reply(False, f"unknown action {action!r} (expected one of {', '.join(ACTIONS)})")
            if self.loop is None:
                return Reply(False, "the run has not started its steps yet")
            if action == "pause":
                if self.paused:
                    return Reply(False, "already paused")
                self.paused = True
                self.loop.interrupt = "pause"
            elif action == "resume":
                if not self.paused:
                    return Reply(False, "not paused")
                self.paused = False
            elif action == "abort":
                if not text:
                    return Reply(False, "abort needs a reason (--reason TEXT)")
                self.loop.stop_requested = f"operator abort: {text}"
                self.paused = False
            elif action == "skip":
                self.skip_text = text or f"skipped by {source or 'the operator'}"
                self.loop.interrupt = "skip"
                self.paused = False
            elif not text:
                return Reply(False, "a note needs its text")
            t = self.now_s()
            self.events.append(Event(t, EventKind.OPERATOR, f"{action}: {text}" if text else action, source, action=action,
                                     step=self.step))
            step = f" in step {self.step + 1}" if self.step >= 0 else ""
            return Reply(True, f"{action} at t = {t:.3f} s{step}")
