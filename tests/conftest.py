"""Shared fixtures: the prototype and its kinematic model, built once per test session; the
machine's own timing for the real-time tests (`Machine`)."""

import os

import numpy as np
import pytest

from plant.kinematics import MotorKinematics
from plant.parameters import load_prototype


@pytest.fixture(scope="session")
def proto():
    return load_prototype()


@pytest.fixture(scope="session")
def kin(proto):
    return MotorKinematics(proto)


@pytest.fixture(scope="session", autouse=True)
def private_catalog(tmp_path_factory):
    """Every test's runs go to a catalog of runs in a temporary folder, never the user's own."""
    path = tmp_path_factory.mktemp("catalog") / "runs.sqlite"
    old = os.environ.get("VDLM_HIL_CATALOG")
    os.environ["VDLM_HIL_CATALOG"] = str(path)
    yield path
    if old is None:
        os.environ.pop("VDLM_HIL_CATALOG", None)
    else:
        os.environ["VDLM_HIL_CATALOG"] = old


@pytest.fixture(scope="session")
def default_run(tmp_path_factory):
    """The default campaign run once by `vdlm-hil run` on the sim backend (its run folder)."""
    from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
    from vdlm_hil.run.runner import execute

    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=tmp_path_factory.mktemp("logs"))
    assert result.exit_code == 0, result.summary["stop_reason"]
    return result.run_dir


@pytest.fixture
def fifo_granted():
    """Skips, with the OS's reason, where SCHED_FIFO at the shipped priority is refused."""
    from vdlm_hil.run.realtime import DEFAULT_PRIORITY, probe_fifo

    reason = probe_fifo(DEFAULT_PRIORITY)
    if reason:
        pytest.skip(f"real-time scheduling refused here: {reason}")


@pytest.fixture
def realtime_thread(fifo_granted):
    """The test's thread under SCHED_FIFO, pinned, memory locked, as a real-time run's loop thread."""
    from vdlm_hil.run.realtime import RealtimeRequest, RealtimeSession

    with RealtimeSession(RealtimeRequest(), say=lambda line: None) as grant:
        yield grant


class Machine:
    """This machine's own timing, the reference of every test that needs it to keep 1 kHz.

    The bare loop (`vdlm_hil.run.realtime.measure_machine`: `SECONDS` of a SCHED_FIFO 1 kHz loop on
    the loop's CPU with the control loop's wait and overrun policy and a fixed job as long as the can
    loop's work) is measured once per session at first use, and again right after a run that first
    figure does not account for: this host's stalls change within minutes (20 to 1191 overruns in
    6 s of the bare loop within an hour), so a run is judged against the machine as it was beside it.
    The run stands; only the machine is measured again. Beside each run the hypervisor's steal time
    on the loop's CPU (/proc/stat) is read too: the bare loop's stalls of more than 1 ms add up to it
    (measured here: 3.6-168 ms of stalls against 10-110 ms of steal in 5 s).

    `with machine.beside() as run:` first skips, naming the figure, where the machine cannot keep 1 kHz
    at the shipped budget (`K` × the bare loop's worst second + `MARGIN_PER_S` exceeds `[safety]
    overrun_budget` within `overrun_window_s`, or SCHED_FIFO not granted); after the run:

    - `run.judge_overruns(summary)`: the run's overruns per second of loop time within `K` × the bare
      loop's + `MARGIN_PER_S`, and no abort for overruns; else skip where the run's grant names other
      processes' real-time tasks on the loop's CPU (other sessions' runs on this shared machine), or
      where the hypervisor's steal on the loop's CPU during the run covers every overrun (each
      needs a stall of the period less the work's median), or the machine is measured again: skip
      with that figure where it can no longer keep time, fail with both figures where it can;
    - `run.judge_stalls(result, limit_s, node=None, no_alarm=False)`: where a step did not pass (or,
      for a test that asks for `no_alarm`, a channel went stale) and the loop stalled for at least
      `limit_s` (a channel's staleness limit: no loop holds its criteria through that), skip if the
      hypervisor took at least as much of the loop's CPU during the run as the loop spent past its
      deadlines in all; with the stopped rig node (`RigProcess`), skip where the data's longest gap
      reached `limit_s` only by the node's own longest lag behind its schedule (the stand-in for the
      rig's hardware stalled, not the application); else leave it to the test's own assertions.

    K and MARGIN_PER_S, from 16 runs of the cross-process campaign with its logs, each beside the
    bare loop measured just before it (bench/bench_cross.py: quiet and with a co-running SCHED_FIFO
    loop on the loop's CPU, this tree and the one before it): the loop overran 0.9-5.9 times a
    second where the bare loop overran 0.7-5.0, at most 3 × the bare loop's + 3; in 9 runs of an
    earlier harness once 40 against 9 (3 × + 13), another session's real-time loop on the same CPU
    as well. The bare loop's few seconds miss bursts the run's seconds catch, hence a margin per
    second beside the factor. K = 3 and 10 per second leave room for those and still fail a loop
    that overruns every few periods (one that cannot keep up overruns every other or third period:
    333-500 per second).
    """

    SECONDS = 3.0
    K = 3.0
    MARGIN_PER_S = 10.0

    def __init__(self):
        self.measurements = []

    def measure(self, load: bool = False):
        """A new measurement (under the load generator if `load`), kept as the latest."""
        import contextlib

        from vdlm_hil.run.loadgen import Load
        from vdlm_hil.run.realtime import measure_machine

        with Load() if load else contextlib.nullcontext():
            timing = measure_machine(self.SECONDS)
        self.measurements.append(timing)
        return timing

    @property
    def latest(self):
        return self.measurements[-1] if self.measurements else self.measure()

    @staticmethod
    def steal_tick_s() -> float:
        """The resolution of `steal_s`: /proc/stat counts whole ticks, so the steal over a run lies
        within one tick of the difference of two readings."""
        return 1.0 / os.sysconf("SC_CLK_TCK")

    @staticmethod
    def steal_s() -> float:
        """The hypervisor's steal time so far on the loop's CPU [s] (/proc/stat, in whole `steal_tick_s`)."""
        from vdlm_hil.run.realtime import cpu_plan

        cpu = f"cpu{cpu_plan().loop[0]} "
        with open("/proc/stat") as f:
            line = next(line for line in f if line.startswith(cpu))
        return int(line.split()[8]) * Machine.steal_tick_s()

    def cannot_keep_time(self, timing) -> str:
        """Why the machine itself cannot keep 1 kHz at the shipped budget ("" where it can)."""
        from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign

        safety = load_campaign(DEFAULT_CAMPAIGN).safety
        worst = (self.K * timing.max_per_window / timing.window_s + self.MARGIN_PER_S) * safety.overrun_window_s
        if timing.scheduler != "SCHED_FIFO" or worst > safety.overrun_budget:
            return (f"this machine cannot keep 1 kHz: {timing.describe()}; {self.K:g} x its worst second + "
                    f"{self.MARGIN_PER_S:g} exceeds [safety] overrun_budget = {safety.overrun_budget} "
                    f"within {safety.overrun_window_s:g} s")
        return ""

    def allowed_per_s(self, timing) -> float:
        """The overruns per second a loop may have where the bare loop had `timing`'s."""
        return self.K * timing.overruns_per_s + self.MARGIN_PER_S

    def beside(self) -> "Beside":
        """A run judged against this machine (class docstring)."""
        reason = self.cannot_keep_time(self.latest)
        if reason:
            pytest.skip(reason)
        return Beside(self)


class Beside:
    """One run beside the machine's measurement (`Machine.beside`)."""

    def __init__(self, machine: Machine):
        self.machine, self.before = machine, machine.latest
        self.steal_s = 0.0

    def start(self) -> None:
        """The run begins: the steal time from here."""
        self._steal0 = self.machine.steal_s()

    def stop(self) -> None:
        """The run is over: the steal time it saw."""
        self.steal_s = self.machine.steal_s() - self._steal0

    def __enter__(self) -> "Beside":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def judge_overruns(self, summary: dict, load: bool = False) -> None:
        m = self.machine
        overruns, loop_s = summary["timing"]["overruns"], max(summary["loop_time_s"], 1e-3)
        aborted = str(summary["stop_reason"]).startswith("aborted: loop_overruns")
        if overruns / loop_s <= m.allowed_per_s(self.before) and not aborted:
            return
        shared = (summary.get("realtime") or {}).get("shared_with")
        if shared:
            pytest.skip(f"other real-time tasks shared the loop's CPU during the run ({', '.join(shared)}): the loop "
                        f"overran {overruns} times in {loop_s:.2f} s ({summary['stop_reason']})")
        stall_s = overruns * (summary["period_s"] - summary["timing"]["work_us"]["p50"] * 1e-6)
        if self.steal_s >= stall_s:
            pytest.skip(f"the hypervisor took {self.steal_s * 1e3:.0f} ms of the loop's CPU during the run, enough to "
                        f"stall each of its {overruns} overruns in {loop_s:.2f} s past its period "
                        f"({stall_s * 1e3:.0f} ms in all; {summary['stop_reason']})")
        after = m.measure(load)
        reason = m.cannot_keep_time(after)
        if reason:
            pytest.skip(f"{reason} (measured after a run that overran {overruns} times in {loop_s:.2f} s)")
        if overruns / loop_s <= m.allowed_per_s(after) and not aborted:
            return
        pytest.fail(f"the loop overran {overruns} times in {loop_s:.2f} s ({summary['stop_reason']}), more than "
                    f"{m.K:g} x the bare loop's + {m.MARGIN_PER_S:g} per second; the machine before the run: "
                    f"{self.before.describe()}; after it: {after.describe()}")

    def judge_stalls(self, result, limit_s: float, node=None, no_alarm: bool = False) -> None:
        summary, rec = result.summary, result.records
        stale = no_alarm and any(e.kind == "alarm" and e.cause.startswith("stale:") for e in result.events)
        if summary["stop_reason"] == "completed" and all(st["status"] == "pass" for st in summary["steps"]) and not stale:
            return
        stall_s = float((rec["lateness_s"] + rec["work_s"]).max()) if len(rec) else 0.0
        behind_s = float(np.clip(rec["lateness_s"] + rec["work_s"] - summary["period_s"], 0.0, None).sum())
        if stall_s >= limit_s and self.steal_s >= behind_s:
            pytest.skip(f"the hypervisor took {self.steal_s * 1e3:.0f} ms of the loop's CPU during the run, at least "
                        f"the {behind_s * 1e3:.0f} ms the loop spent past its deadlines; its longest stall, "
                        f"{stall_s * 1e3:.1f} ms, is past the {limit_s * 1e3:g} ms no loop holds its criteria through")
        lag_s = node.max_lag_s if node is not None else None
        fresh_t = rec["t_s"][rec["fresh_mask"] != 0]
        gap_s = float(np.diff(fresh_t).max()) if len(fresh_t) > 1 else 0.0
        if lag_s is not None and gap_s >= limit_s and gap_s - lag_s < limit_s:
            pytest.skip(f"the rig node itself woke {lag_s * 1e3:.1f} ms past a deadline (the emulator standing in for "
                        f"the rig's own hardware; the application cannot hasten it): without that stall the data's "
                        f"longest gap, {gap_s * 1e3:.1f} ms, would be inside the {limit_s * 1e3:g} ms staleness limit")


@pytest.fixture(scope="session")
def machine():
    """This machine's timing for the real-time tests (`Machine`), shared by the session."""
    return Machine()


@pytest.fixture
def beside(machine, fifo_granted):
    """A run judged against the machine (`Machine.beside`): skips first where it cannot keep time.
    Asked for before `realtime_thread`, so that the machine is measured outside the test's session."""
    return machine.beside()


class Started:
    """A `vdlm-hil run` child's own control-socket folder (`env`: XDG_RUNTIME_DIR, short enough for
    a Unix socket's 107 bytes), and `wait`, until the run's steps are under way."""

    def __init__(self, runtime):
        self.runtime = runtime
        self.env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime)}

    def wait(self, proc, out, timeout_s: float = 120.0):
        """Until the run's control socket listens (made just before its steps, whose signal handlers
        go in at once): its run folder and the monotonic time the socket appeared. run.mcap alone
        appears seconds earlier on a loaded machine, when a SIGTERM still ends the process unhandled."""
        import time

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            if list((self.runtime / "vdlm-hil").glob("*.sock")):
                return next(out.iterdir()), time.monotonic()
            time.sleep(0.02)
        proc.kill()
        raise AssertionError(f"the run did not start: {proc.communicate()[1][-500:]}")


@pytest.fixture
def started():
    """`Started` in a private folder under /tmp, removed after the test."""
    import shutil
    import tempfile
    from pathlib import Path

    runtime = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))
    try:
        yield Started(runtime)
    finally:
        shutil.rmtree(runtime, ignore_errors=True)
