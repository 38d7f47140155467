"""What the run's terminal tells: alarm trips and clears in the units an operator reads, safe
states and what the policy made of them, operator actions; a live status line; per step what ended
or failed it; and the closing block.

`Console.poll` (from the progress thread, never the loop) prints one line per such event. Alarm
trips and clears are rate-limited to `MAX_LINES_PER_S` a second; beyond that they are counted and,
once the second is over, the count is said (summary.json lists them all; a stuck sensor tripping and
clearing at 1 kHz must not bury the terminal). Recoveries, policy decisions and operator actions,
a few per run at most, always print. Lines go through tqdm's `write`, so the bars stay below them.
An alarm's value and limit are shown in its signal's operator unit (`vdlm_hil.operator.readings`):
`over_pressure:actuator1_cap_pa: 22.85 MPa, above its limit of 16.00 MPa`.

`StatusLine` is one terminal line under the progress bar with the latest record of the ring (step,
displacement and setpoint, force, cap and rod pressures, the active alarms), redrawn from the
progress thread a few times a second: it reads the record the loop committed last and does nothing
in the loop (`bench/bench_status_line.py` measures the loop with and without it).

`closing_block` is what the terminal says last: the verdict and the cause, what went wrong in words,
where report.html and summary.md are, and the command that compares the run with the model.
"""

from __future__ import annotations

import math
import shlex
import shutil
import sys
import time
from pathlib import Path

from vdlm_hil.operator.readings import alarm_text, reading, signal_unit
from vdlm_hil.run.loop import Outcome, StepResult
from vdlm_hil.run.samples import Event, EventLog
from vdlm_hil.text import printable

MAX_LINES_PER_S = 5
KINDS = ("alarm", "alarm_cleared", "recovery", "operator")
LIMITED = ("alarm", "alarm_cleared")


def event_line(e: Event, period_s: float | None = None) -> str:
    """One line for the terminal: loop time, what, and what was done (alarm values in operator
    units; text from files and operators with its control characters escaped)."""
    return printable(_event_line(e, period_s))


def _event_line(e: Event, period_s: float | None) -> str:
    t = f"t = {e.t_s:8.3f} s"
    step = f" (step {e.step + 1})" if e.step >= 0 else ""
    if e.kind == "alarm":
        action = {"safe_state": "SAFE STATE", "abort": "ABORT", "indicate": "indicated"}.get(e.action, e.action)
        return f"{t}  ALARM {alarm_text(e.cause, e.channel, period_s)} -> {action}{step}"
    if e.kind == "alarm_cleared":
        value = f" ({reading(e.value, signal_unit(e.channel), period_s)})" if e.channel else ""
        return f"{t}  cleared: {e.cause}{value}"
    if e.kind == "operator":
        return f"{t}  OPERATOR {e.cause} (from {e.channel or 'unknown'}){step}"
    return f"{t}  {e.cause}"


class Console:
    """Prints the run's events of `KINDS` as they come, rate-limited (see the module docstring);
    `period_s` shows a signal counted in periods as time."""

    def __init__(self, events: EventLog, write=None, max_lines_per_s: int = MAX_LINES_PER_S, clock=time.monotonic,
                 period_s: float | None = None):
        self.events = events
        self.cursor = events.cursor()
        self.write = write or _write
        self.max_lines_per_s = max_lines_per_s
        self.clock = clock
        self.period_s = period_s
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
                self.write(event_line(e, self.period_s))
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
    over = [r["criterion"] for r in criteria if r["passed"] is False]
    if over:
        return "over its limit: " + ", ".join(over)
    if safe_state:
        return "safe state during the step"
    return None


def ended_by(outcome: StepResult, events: list[Event] = (), period_s: float | None = None) -> tuple[str, str] | None:
    """How a step that did not run to its end ended, in words: (the whole, with an alarm's value
    and limit in operator units; the short form a criterion's "not judged (the step ended by …)"
    names). None for a step that completed. `events`: the run's, where the alarm is found."""
    o, reason = outcome.outcome, outcome.reason
    if o is Outcome.COMPLETED:
        return None
    if o in (Outcome.SAFE_STATE, Outcome.ABORTED):
        what = "a safe state" if o is Outcome.SAFE_STATE else "an abort"
        alarm = next((e for e in events if e.kind == "alarm" and e.cause == reason), None)
        if alarm is None:
            return f"{what}: {reason}", f"{what}: {reason}"
        return f"{what}: {alarm_text(reason, alarm.channel, period_s)}", f"{what}: {reason.split(': ', 1)[0]}"
    if o is Outcome.SKIPPED:
        return (f"a skip: {reason}", "a skip") if reason else ("a skip", "a skip")
    return (reason, reason) if reason else (str(o), str(o))


class StatusLine:
    """One line of live values under the progress bar (module docstring): `update()` from the
    progress thread redraws it from the ring's latest record. `specs`: the alarms in the order of
    their bits; `step_names`: the campaign's steps."""

    def __init__(self, ring, specs, step_names: list[str], file=None):
        from tqdm import tqdm

        self.ring, self.names = ring, [s.name for s in specs]
        self.steps = step_names
        self.line = tqdm(total=0, bar_format="{desc}", file=file or sys.stderr, leave=False, position=1)

    def text(self, record) -> str:
        """The line for one record (a row of `SAMPLE_DTYPE`)."""
        k = int(record["step"])
        step = f"step {k + 1}/{len(self.steps)} {self.steps[k]}" if 0 <= k < len(self.steps) else "held between steps"
        bits = int(record["alarm_bits"])
        active = [n for b, n in enumerate(self.names) if bits >> b & 1]
        alarms = ", ".join(active) if active else "none"
        safe = " | SAFE STATE" if record["safe_state"] else ""
        return printable(
            f"{step} | displacement {reading(record['displacement'], '1')} (setpoint {reading(record['setpoint'], '1')})"
            f" | force {reading(record['force_n'], 'N')} | cap {_mpa(record['actuator1_cap_pa'])}/"
            f"{reading(record['actuator2_cap_pa'], 'Pa')} | rod {_mpa(record['actuator1_rod_pa'])}/"
            f"{reading(record['actuator2_rod_pa'], 'Pa')}{safe} | alarms: {alarms}")

    def update(self) -> None:
        n = self.ring.count
        if not n:
            return
        record = self.ring.buffer[(n - 1) % self.ring.capacity].copy()  # committed: the loop fills the next slot
        width = shutil.get_terminal_size((120, 24)).columns - 1
        self.line.set_description_str(self.text(record)[:width])

    def close(self) -> None:
        self.line.close()


def _mpa(value: float) -> str:
    """A pressure's number in MPa, without its unit (the second of a pair carries it)."""
    return reading(value, "Pa").removesuffix(" MPa")


def closing_block(summary: dict, run_dir: Path, folder: Path | None) -> list[str]:
    """The run's last lines on the terminal: the verdict with its cause, what went wrong in words,
    the paths of report.html and summary.md (in `folder`, where the summary files went; None:
    nowhere), the command that compares the run with the model (when it left run.mcap), and last
    the run folder."""
    from vdlm_hil.run.summary import explain, verdict_words

    lines = [verdict_words(summary)]
    lines += [f"  - {line}" for line in explain(summary) if summary["status"] != "passed"]
    if folder is None:
        lines.append("report.html, summary.md: not written (the lines above say why)")
    else:
        lines += [f"report:  {Path(folder) / 'report.html'}", f"summary: {Path(folder) / 'summary.md'}"]
    if (Path(run_dir) / "run.mcap").is_file():
        lines.append(f"compare with the model: vdlm-hil compare {shlex.quote(str(run_dir))}")
    else:
        lines.append("compare with the model: no run.mcap in the run folder (--no-logs), nothing to compare")
    lines.append(f"run folder: {run_dir}")  # the last line, for scripts that take the folder from it
    return [printable(line) for line in lines]
