"""The console: event lines (one per event, alarm trips and clears at most 5 a second, the rest
counted and said; recoveries and operator actions always), alarm values in the operator's units,
how a step ended and what failed it, the abort key's confirmation, the compile line and bar."""

import sys

import pytest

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


def test_alarm_line_speaks_in_the_operators_units():
    """The alarm of the issue: a cap pressure of 22.854 MPa over its 16 MPa limit reads in MPa, a
    stale count of periods in ms at the run's period, a force residual in kN by its name's suffix."""
    events, lines = EventLog(), []
    console = Console(events, write=lines.append, period_s=1e-3)
    events.append(Event(1.5, "alarm", "over_pressure:actuator1_cap_pa: 2.2854e+07 above 1.6e+07",
                        "actuator1_cap_pa", 2.2854e7, "safe_state", 1))
    events.append(Event(1.6, "alarm", "stale:cylinder_pa: 20 above 20", "age_periods:cylinder_pa", 20.0,
                        "abort", 1))
    events.append(Event(1.7, "alarm", "residual:force_n: 1234.5 above 1000", "residual:force_n", 1234.5,
                        "indicate", 1))
    events.append(Event(1.8, "alarm_cleared", "over_pressure:actuator1_cap_pa back within limits",
                        "actuator1_cap_pa", 1.55e7, step=1))
    console.poll()
    assert lines[0].endswith("ALARM over_pressure:actuator1_cap_pa: 22.85 MPa, above its limit of 16.00 MPa "
                             "-> SAFE STATE (step 2)")
    assert "stale:cylinder_pa: 20.0 ms, at its limit of 20.0 ms -> ABORT" in lines[1]
    assert "residual:force_n: 1.23 kN, above its limit of 1.00 kN -> indicated" in lines[2]
    assert lines[3].endswith("cleared: over_pressure:actuator1_cap_pa back within limits (15.50 MPa)")
    assert "e+07" not in "".join(lines)


def test_readings_in_operator_units():
    from vdlm_hil.operator.readings import reading

    assert reading(0.01234, "m") == "12.34 mm"
    assert reading(0.75, "1") == "75.00 %"
    assert reading(-52_400.0, "N") == "-52.40 kN"
    assert reading(0.0125, "s") == "12.5 ms"
    assert reading(float("nan"), "Pa") == "not a number"
    assert reading(3.0, "frames") == "3 frames"


def test_ended_by_names_the_alarm_in_units():
    from vdlm_hil.operator.console import ended_by

    alarm = Event(1.5, "alarm", "over_pressure:actuator1_cap_pa: 2.2854e+07 above 1.6e+07", "actuator1_cap_pa",
                  2.2854e7, "safe_state", 0)
    whole, short = ended_by(StepResult(Outcome.SAFE_STATE, alarm.cause), [alarm], 1e-3)
    assert whole == "a safe state: over_pressure:actuator1_cap_pa: 22.85 MPa, above its limit of 16.00 MPa"
    assert short == "a safe state: over_pressure:actuator1_cap_pa"
    assert ended_by(StepResult(Outcome.COMPLETED), [alarm]) is None
    assert ended_by(StepResult(Outcome.STOPPED, "SIGINT"))[0] == "SIGINT"


def test_the_abort_key_asks_for_a_second_one():
    """`a` alone only asks; `a` then `a` within 3 s aborts; any other key answers no and does
    nothing else; a second `a` after 3 s asks again."""
    import io

    from vdlm_hil.operator.keys import CONFIRM_LINE, NOT_CONFIRMED, KeyReader

    events, said = EventLog(), []
    control = OperatorControl(events, 1e-3)
    loop = FakeLoop()
    control.attach(loop)
    keys = KeyReader(control, stream=io.StringIO(), notify=said.append)
    assert not keys.active  # no terminal: no thread, no cbreak; the keys are fed by hand here
    keys.key("a", 10.0)
    assert said == [CONFIRM_LINE] and not loop.stop_requested
    keys.key("p", 11.0)  # the answer: no; not a pause
    assert said[-1] == NOT_CONFIRMED and not loop.stop_requested and not control.paused
    keys.key("a", 20.0)
    keys.key("a", 23.5)  # too late: asks again
    assert said[-1] == CONFIRM_LINE and not loop.stop_requested
    keys.key("a", 24.0)
    assert loop.stop_requested == "operator abort: abort key in the run's terminal"
    assert [e.action for e in events.all()] == ["abort"]


def test_the_compile_line_comes_with_the_first_compilation_only():
    """numba's compile events drive the line and the bar: nothing while nothing compiles (a warm
    cache); the line once at the first compilation; the bar over the model's kernels ticks once per
    kernel (a kernel compiled twice, for two signatures, counts once; a function not of the model
    not at all)."""
    import io

    from numba import njit

    from vdlm_hil.operator.compiling import COMPILE_LINE, KernelCompileProgress, model_kernels

    kernels = model_kernels()
    assert "plant.dam.dyad_solve" in kernels and len(kernels) > 10
    assert not {k for k in kernels if k.startswith("plant.linkage_solver.")} & {  # inline="always": no compile of its own
        f"plant.linkage_solver.{n}" for n in _inlined("plant/linkage_solver.py")}
    lines, err = [], io.StringIO()
    with KernelCompileProgress(file=err, write=lines.append) as progress:
        assert lines == [] and progress.bar is None
        njit(lambda v: v + 1.0)(1.0)  # a fresh function: compiled now, not of the model
        assert lines == [COMPILE_LINE] and progress.bar.total == len(kernels) and progress.bar.n == 0
        name = sorted(kernels)[0]
        progress.started(name)
        progress.ended(name)
        progress.ended(name)
        assert progress.bar.n == 1
        njit(lambda v: v * 2.0)(1.0)
        assert lines == [COMPILE_LINE]  # said once
    assert progress.bar is None
    njit(lambda v: v - 1.0)(1.0)  # closed: no longer listening
    assert lines == [COMPILE_LINE]


def _inlined(path: str) -> list[str]:
    """The functions a plant module decorates with inline="always" (read as text)."""
    import re
    from pathlib import Path

    text = (Path(__file__).parents[1] / path).read_text()
    return re.findall(r'inline="always"[^\n]*\)\ndef (\w+)', text)


@pytest.mark.slow
def test_a_first_run_says_it_compiles_and_shows_the_bar(tmp_path):
    """`vdlm-hil run` on a terminal (a pty of 200 columns) with an empty numba cache: the compile
    line comes first, then the bar runs to every model kernel, then the steps; the status line
    shows the live values in their units."""
    import fcntl
    import os
    import pty
    import struct
    import subprocess
    import termios

    from vdlm_hil.operator.compiling import COMPILE_LINE, model_kernels

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 200, 0, 0))
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "VDLM_HIL_CATALOG": str(tmp_path / "c.sqlite")}
    proc = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "run", "--no-logs", "--out", str(tmp_path / "logs")],
                            stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, env=env)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # the other end closed: the run is over
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=600) == 0
    text = b"".join(chunks).decode(errors="replace").replace("\r", "\n")
    total = len(model_kernels())
    assert text.index(COMPILE_LINE) < text.index("compiling:   0%") < text.index(f"{total}/{total}") < text.index("step 1 ")
    assert "| force " in text and " kN | cap " in text and " MPa | rod " in text
