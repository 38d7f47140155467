"""The console's event lines: one per event, alarm trips and clears at most 5 a second (the rest
counted and said), recoveries and operator actions always; what failed a step."""

from vdlm_hil.operator.console import Console, failed_by
from vdlm_hil.operator.control import OperatorControl
from vdlm_hil.run.loop import Outcome, StepResult
from vdlm_hil.run.samples import Event, EventLog


def test_alarm_lines_are_rate_limited_but_operator_lines_are_not():
    events, lines, now = EventLog(), [], [0.0]
    console = Console(events, write=lines.append, clock=lambda: now[0])
    for k in range(50):  # a sensor flapping at 1 kHz
        events.append(Event(k * 1e-3, "alarm", f"frozen:x {k}", action="safe_state", step=0))
        events.append(Event(k * 1e-3, "alarm_cleared", "frozen:x back within limits", step=0))
    events.append(Event(0.05, "operator", "pause", "keyboard", action="pause", step=0))
    events.append(Event(0.05, "phase", "step 2: not for the console"))
    console.poll()
    assert len(lines) == 6 and "ALARM frozen:x 0 -> SAFE STATE (step 1)" in lines[0]
    assert "OPERATOR pause (from keyboard)" in lines[-1]
    now[0] = 1.0
    console.poll()
    assert lines[-1].startswith("... 95 more event(s) not shown")


def test_failed_by_names_the_outcome_or_the_criteria():
    over = [{"criterion": "hold within ±", "passed": False}, {"criterion": "mean force within", "passed": True}]
    done = StepResult(Outcome.COMPLETED)
    assert failed_by(done, over, False) == "over its limit: hold within ±"
    assert failed_by(StepResult(Outcome.STOPPED, "SIGINT"), over, False) == "SIGINT"  # not the criteria: the run was cut
    assert failed_by(StepResult(Outcome.STOPPED, "operator abort: leak"), [], False) == "operator abort: leak"
    assert failed_by(StepResult(Outcome.SAFE_STATE, "stale:x"), [], True) == "safe state: stale:x"
    assert failed_by(done, [{"criterion": "c", "passed": True}], False) is None


class FakeLoop:
    k, interrupt, stop_requested = 1500, "", ""


def test_control_refuses_what_makes_no_sense():
    events = EventLog()
    control = OperatorControl(events, 1e-3)
    assert not control.submit("pause").ok  # no loop yet
    loop = FakeLoop()
    control.attach(loop)
    assert not control.submit("resume").ok
    assert control.submit("pause", source="keyboard").ok and loop.interrupt == "pause"
    assert not control.submit("pause").ok
    assert not control.submit("abort").ok and not loop.stop_requested  # a reason is required
    assert control.submit("abort", "  oil\nleak ", "ctl").ok and loop.stop_requested == "operator abort: oil leak"
    assert not control.paused
    assert [(e.action, e.t_s, e.channel) for e in events.all()] == [("pause", 1.5, "keyboard"), ("abort", 1.5, "ctl")]
    assert not control.submit("explode").ok
