"""What the run's terminal tells as it happens: alarm trips and clears, safe states and what the
policy made of them, operator actions; and, per step, what failed it.

`Console.poll` (from the progress thread, never the loop) prints one line per such event. Alarm
trips and clears are rate-limited to `MAX_LINES_PER_S` a second; beyond that they are counted and,
once the second is over, the count is said (summary.json lists them all; a stuck sensor tripping and
clearing at 1 kHz must not bury the terminal). Recoveries, policy decisions and operator actions,
a few per run at most, always print. Lines go through tqdm's `write`, so the progress bar stays below them.
"""

from __future__ import annotations

import math
import sys
import time

from vdlm_hil.run.loop import Outcome, StepResult
from vdlm_hil.run.samples import Event, EventLog
from vdlm_hil.text import printable

MAX_LINES_PER_S = 5
KINDS = ("alarm", "alarm_cleared", "recovery", "operator")
LIMITED = ("alarm", "alarm_cleared")


def event_line(e: Event) -> str:
    """One line for the terminal: loop time, what, and what was done (text from files and operators
    with its control characters escaped)."""
    return printable(_event_line(e))


def _event_line(e: Event) -> str:
    t = f"t = {e.t_s:8.3f} s"
    step = f" (step {e.step + 1})" if e.step >= 0 else ""
    if e.kind == "alarm":
        action = {"safe_state": "SAFE STATE", "abort": "ABORT", "indicate": "indicated"}.get(e.action, e.action)
        return f"{t}  ALARM {e.cause} -> {action}{step}"
    if e.kind == "alarm_cleared":
        return f"{t}  cleared: {e.cause}"
    if e.kind == "operator":
        return f"{t}  OPERATOR {e.cause} (from {e.channel or 'unknown'}){step}"
    return f"{t}  {e.cause}"


class Console:
    """Prints the run's events of `KINDS` as they come, rate-limited (see the module docstring)."""

    def __init__(self, events: EventLog, write=None, max_lines_per_s: int = MAX_LINES_PER_S, clock=time.monotonic):
        self.events = events
        self.cursor = events.cursor()
        self.write = write or _write
        self.max_lines_per_s = max_lines_per_s
        self.clock = clock
        self.suppressed = 0
        self._second = -math.inf
        self._lines = 0

    def poll(self) -> None:
        now = self.clock()
        if now - self._second >= 1.0:
            if self.suppressed:
                self.write(f"... {self.suppressed} more event(s) not shown (summary.json lists every one)")
                self.suppressed = 0
            self._second, self._lines = now, 0
        for e in self.events.drain(self.cursor):
            if e.kind not in KINDS:
                continue
            if e.kind not in LIMITED or self._lines < self.max_lines_per_s:
                self.write(event_line(e))
                self._lines += e.kind in LIMITED
            else:
                self.suppressed += 1

    def close(self) -> None:
        """The last events of the run (after the final poll, whatever the rate)."""
        self.poll()
        if self.suppressed:
            self.write(f"... {self.suppressed} more event(s) not shown (summary.json lists every one)")
            self.suppressed = 0


def _write(line: str) -> None:
    from tqdm import tqdm

    tqdm.write(line, file=sys.stderr)


def failed_by(outcome: StepResult, criteria: list[dict], safe_state: bool) -> str | None:
    """What failed a step, for its line and its summary row: how it ended if it did not complete
    (safe state and its cause, operator abort and the reason, SIGINT, an abort alarm), else each
    criterion over its limit; None for a step that passed."""
    if outcome.outcome is Outcome.STOPPED:
        return outcome.reason
    if outcome.outcome is not Outcome.COMPLETED:
        return str(outcome)
    over = [r["criterion"] for r in criteria if not r["passed"]]
    if over:
        return "over its limit: " + ", ".join(over)
    if safe_state:
        return "safe state during the step"
    return None
