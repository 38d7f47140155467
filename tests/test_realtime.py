"""Real-time scheduling (vdlm_hil.run.realtime) and the loop under load: where SCHED_FIFO is granted,
a real-time campaign on the sim backend and one across processes on the socketcand bus complete
beside the load generator (2 × cores busy processes) with the shipped overrun budget and the
campaigns' staleness limits, their step criteria passing; where it is refused, they skip with the
OS's reason, and where this machine cannot keep 1 kHz by itself, with its measured figure (the
`machine` fixture of tests/conftest.py: a bare SCHED_FIFO loop beside the runs, against which their
overruns are judged). A sink that fails in the logger process stops the run with the valve safe, exit 3.

The campaign is campaigns/default.toml's header, controller and [safety] as shipped, with its first
two steps (the hold at 100 % judged on its ±1 % and the model's force, the Eq 7 move to 50 % judged on
its settling time): 2.5 s of loop, so that the suite stays fast."""

from __future__ import annotations

import contextlib
import errno
import gc
import os
import threading
import time
from pathlib import Path

import pytest

from vdlm_hil.recording.mcap_log import McapSink, read_run
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.loadgen import Load
from vdlm_hil.run.realtime import CpuPlan, RealtimeRefused, RealtimeRequest, RealtimeSession, cpu_plan
from vdlm_hil.run.runner import EXIT_ABORTED, execute


def shipped_short(tmp_path):
    """default.toml as shipped, cut after its second step."""
    text = DEFAULT_CAMPAIGN.read_text()
    blocks = text.split("\n[[step]]\n")
    path = tmp_path / "short.toml"
    path.write_text("\n[[step]]\n".join(blocks[:3]))
    campaign = load_campaign(path)
    shipped = load_campaign(DEFAULT_CAMPAIGN)
    assert campaign.safety == shipped.safety and len(campaign.steps) == 2  # the shipped limits, unchanged
    return campaign


@contextlib.contextmanager
def load_from_the_recorders_start(out: Path):
    """The load generator from the moment the run's run.mcap appears (the logger process has opened its
    sinks: the preparation is over, the loop starts within a second) until the block ends: the loop runs
    under load from its first period, the model's preparation does not (it would only take 3× longer)."""
    box, stop = [], threading.Event()

    def watch():
        while not stop.is_set() and not list(out.glob("*/run.mcap")):
            time.sleep(0.01)
        if not stop.is_set():
            box.append(Load().start())

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        yield box
    finally:
        stop.set()
        watcher.join()
        assert box and box[0].running == box[0].processes, "the load did not last the whole run"
        box[0].stop()


def assert_passed(result):
    s = result.summary
    detail = [(st["name"], st.get("criteria"), st.get("alarms", [])[:3]) for st in s["steps"]]
    assert s["stop_reason"] == "completed" and result.exit_code == 0, (s["stop_reason"], detail, s["timing"])
    assert all(st["status"] == "pass" for st in s["steps"]), detail
    rt = s["realtime"]
    assert rt["scheduler"] == "SCHED_FIFO" and rt["memory_locked"] and rt["refused"] == []
    assert rt["cpus"] == list(cpu_plan().loop)
    print(f"{s['backend']}: timing {s['timing']}")


def test_cpu_plan_keeps_the_loop_alone_where_there_are_several_cpus():
    assert cpu_plan({0}) == CpuPlan((0,), (0,), (0,))
    two = cpu_plan({0, 1})
    assert not set(two.loop) & (set(two.rig) | set(two.logger))
    four = cpu_plan({0, 1, 2, 3})
    assert len({*four.loop} | {*four.rig} | {*four.logger}) == 4 and not set(four.loop) & set(four.rig)
    assert not (set(four.loop) | set(four.rig)) & set(four.logger)


def test_a_session_grants_fifo_and_leaves_the_thread_as_it_found_it(fifo_granted):
    before = (os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0), gc.isenabled())
    session = RealtimeSession(RealtimeRequest(priority=70), say=lambda line: None)
    with session as grant:
        assert os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 70 and grant.priority == 70
        assert os.sched_getaffinity(0) == set(cpu_plan().loop) and not gc.isenabled()
        assert grant.gc_frozen_objects > 0 and gc.get_freeze_count() > 0  # (frozen objects still die by reference count)
    assert (os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0), gc.isenabled()) == before
    assert gc.get_freeze_count() == 0


def test_a_session_names_the_other_real_time_tasks_on_its_cpu(fifo_granted):
    """Another process's SCHED_FIFO task that may run on the loop's CPU is named in the grant and its
    line (two loops on one CPU overrun each other by the hundred): here a sleeping one, pinned there."""
    import subprocess
    import sys

    cpu = cpu_plan().loop[0]
    code = (f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\n"
            "os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))\nprint(flush=True)\ntime.sleep(60)\n")
    other = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        other.stdout.readline()  # pinned and under SCHED_FIFO from here
        with RealtimeSession(RealtimeRequest(), say=lambda line: None) as grant:
            pass
    finally:
        other.kill()
        other.wait()
    named = [t for t in grant.shared_with if t.startswith(f"pid {other.pid} (")]
    assert named == [named[0]] and named[0].endswith("SCHED_FIFO 80"), grant.shared_with
    assert "CPU shared with " in grant.describe() and named[0] in grant.describe()


def refuse_fifo(monkeypatch):
    """The OS's answer to an unprivileged caller, EPERM, for every SCHED_FIFO request."""
    real = os.sched_setscheduler

    def setscheduler(pid, policy, param):
        if policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO:
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))
        return real(pid, policy, param)

    monkeypatch.setattr(os, "sched_setscheduler", setscheduler)


def test_a_priority_out_of_range_is_one_line_and_exit_2(tmp_path, capsys):
    """`--rt-priority 500` is the user's mistake, named in one line before anything runs."""
    from vdlm_hil.cli import main

    assert main(["run", "--pacing", "realtime", "--rt-priority", "500", "--out", str(tmp_path / "logs"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vdlm-hil: --rt-priority: must lie in 1 ... 99 (SCHED_FIFO), got 500"]
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


def test_required_real_time_refused_stops_before_anything_runs(tmp_path, monkeypatch):
    refuse_fifo(monkeypatch)
    out = tmp_path / "logs"
    with pytest.raises(RealtimeRefused) as info:
        execute(shipped_short(tmp_path), out=out, pacing="realtime", logs=False,
                realtime=RealtimeRequest(required=True))
    message = str(info.value)
    assert "\n" not in message and "SCHED_FIFO priority 80" in message and "Operation not permitted" in message
    assert not out.exists()


def test_refused_real_time_is_one_line_and_the_run_goes_on(tmp_path, monkeypatch, capsys):
    refuse_fifo(monkeypatch)
    result = execute(load_campaign(tmp_path_campaign(tmp_path)), out=tmp_path, pacing="realtime", logs=False)
    lines = [line for line in capsys.readouterr().err.splitlines() if "real time" in line]
    assert len(lines) == 1 and "SCHED_FIFO priority 80: Operation not permitted" in lines[0] and "goes on" in lines[0]
    rt = result.summary["realtime"]
    assert rt["scheduler"] == "SCHED_OTHER" and rt["refused"] and result.summary["stop_reason"] == "completed"
    assert "refused: SCHED_FIFO" in (result.run_dir / "summary.md").read_text()


def tmp_path_campaign(tmp_path):
    """A 0.2 s hold without criteria: only that the run goes on is checked."""
    path = tmp_path / "hold.toml"
    path.write_text('[campaign]\nname = "hold"\n[controller]\nkp_per_m = 49.29\nki_per_m_s = 1446.0\n'
                    '[[step]]\nname = "hold"\nspeed_rpm = 40.0\ndelta_p_pa = 5e6\ndisplacement = 1.0\nduration_s = 0.2\n')
    return path


@pytest.mark.slow
def test_real_time_campaign_on_sim_passes_under_load(tmp_path, beside):
    campaign = shipped_short(tmp_path)
    with beside, load_from_the_recorders_start(tmp_path / "logs"):
        result = execute(campaign, out=tmp_path / "logs", pacing="realtime")
    beside.judge_overruns(result.summary, load=True)  # (the sim rig steps once a period: a stall fails nothing)
    assert_passed(result)
    assert result.summary["recorder"]["errors"] == {} and result.summary["recorder"]["lost"] == 0
    _, _, meta = read_run(result.run_dir / "run.mcap")  # the start document says what was granted
    assert meta["complete"] and meta["realtime"]["scheduler"] == "SCHED_FIFO" and meta["realtime"]["memory_locked"]


@pytest.mark.slow
def test_real_time_campaign_across_processes_on_socketcand_passes_under_load(tmp_path, beside):
    from vdlm_hil.run.rig_command import start_rig_process

    campaign = shipped_short(tmp_path)
    with start_rig_process() as node, beside, load_from_the_recorders_start(tmp_path / "logs"):
        result = execute(campaign, backend="can", out=tmp_path / "logs", bus_options=node.daq_options)
    beside.judge_overruns(result.summary, load=True)
    beside.judge_stalls(result, campaign.safety.stale_periods * campaign.period_s, node)  # the rig's data go stale
    assert_passed(result)
    assert result.summary["bus"]["interface"] == "socketcand"
    rig_cpu = ",".join(map(str, cpu_plan().rig))
    assert f"real time: SCHED_FIFO priority 80, CPU {rig_cpu}, memory locked" in node.banner, node.banner


def test_the_rig_link_runs_just_below_the_loop_while_the_logger_starts(fifo_granted):
    """The thread that keeps the rig's link while the logger process starts runs on the loop's CPU
    just below the loop from its first period (at normal priority, on a loaded machine, it fell
    behind, the rig node dropped the link at its backlog limit and the handshake found no data)."""
    from vdlm_hil.run.runner import _KeepRigLink

    seen = []

    class Link:  # the link's reads and writes record the thread's scheduling
        def read(self, t_s, period_s):
            seen.append((os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK, os.sched_getparam(0).sched_priority,
                         frozenset(os.sched_getaffinity(0))))

        def write(self, t_s, period_s, command):
            pass

    session = RealtimeSession(RealtimeRequest(), say=lambda line: None)
    with session:
        with _KeepRigLink(Link(), 0.0, 1e-3, session):
            time.sleep(0.1)
    assert len(seen) > 10 and set(seen[5:]) == {(os.SCHED_FIFO, session.request.priority - 1, frozenset(cpu_plan().loop))}


class FullDiskMcap(McapSink):
    """run.mcap on a disk that fills up after a few batches (ENOSPC from its write)."""

    writes = 0

    def write(self, samples, events):
        FullDiskMcap.writes += 1
        if FullDiskMcap.writes > 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        super().write(samples, events)


def test_a_sink_failing_in_the_logger_process_stops_the_run_with_the_valve_safe(tmp_path, monkeypatch):
    """In real time the sinks run in the logger process: its MCAP sink's disk fills up; the failure
    comes back down the pipe, the loop sees the flag within its period and stops: the valve's safe
    command written last, exit 3, the stop reason naming the sink, the rerun file finished."""
    import subprocess

    from drivers.sim import SimDaq
    from vdlm_hil.recording import mcap_log
    from vdlm_hil.recording.recover import rerun_cli

    written = []
    real_write = SimDaq._write  # every command out, the loop's and the deactivation's safe one
    monkeypatch.setattr(SimDaq, "_write", lambda self, t_s, period_s, u: (written.append(u), real_write(self, t_s, period_s, u))[1])
    monkeypatch.setattr(mcap_log, "McapSink", FullDiskMcap)  # the factory the child unpickles names this class
    campaign = load_campaign(tmp_path_campaign(tmp_path).parent / "hold.toml")
    long = tmp_path / "long.toml"
    long.write_text(campaign.text.replace("duration_s = 0.2", "duration_s = 30.0"))
    result = execute(load_campaign(long), out=tmp_path / "logs", pacing="realtime")
    s = result.summary
    assert s["stop_reason"].startswith("log write failed: FullDiskMcap: OSError: [Errno 28]"), s["stop_reason"]
    assert result.exit_code == EXIT_ABORTED and s["loop_time_s"] < 2.0  # 4 batches of 50 ms, then at most ~0.1 s
    assert written[-1] == campaign.safety.safe_valve_command
    done = subprocess.run([rerun_cli(), "rrd", "verify", str(result.run_dir / "run.rrd")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-300:]


def test_the_overrun_budget_counts_within_its_window(kin):
    """A stall every 0.55 s (eleven in 6 s, never three within a second) does not end a run with a
    budget of 2 per 1 s window, though a count over the whole run would have; three within 0.3 s do,
    and the cause names the setting."""
    from drivers.daq import Measurement
    from vdlm_hil.run.estimator import DisplacementMap, Estimator
    from vdlm_hil.run.safety import Safety, SafetyConfig
    from vdlm_hil.run.samples import EventLog

    m = Measurement(t_s=0.0, rig_alive=True)
    m.values[:] = [5e6, 5e6, 5e6, 5e6, 2e6, 0.006, 0.001, 0.0, -4.2]
    m.age_s[:] = 0.0
    m.fresh[:] = True
    est = Estimator(kin, DisplacementMap(kin))
    est.update(m)
    period = 1e-3
    safety = Safety(SafetyConfig(overrun_budget=2, overrun_window_s=1.0, frozen_periods=10**9), est, EventLog(), period)
    for k in range(6500):
        if k and k % 550 == 0:
            safety.overruns += 1
        safety.check(k * period, 0, m)
    assert safety.overruns == 11 and not safety.abort
    for k in range(6500, 7500):
        if k in (7100, 7200, 7300):  # the last of the eleven was at 6.05 s
            safety.overruns += 1
        safety.check(k * period, 0, m)
        if safety.abort:
            break
    assert safety.abort and k == 7300
    assert "[safety] overrun_budget = 2 overruns within overrun_window_s = 1 s" in safety.abort_cause


def test_a_loop_that_cannot_keep_up_stops_safely_at_the_shipped_budget(proto, kin, beside, realtime_thread):
    """Under SCHED_FIFO, from period 100 on every write ends 2.5 ms after its period's deadline (the
    loop cannot keep its 1 ms): each such period overruns and skips the two deadlines it missed, 3 ms
    per overrun whatever the machine's speed, and the shipped budget (within its 1 s window) aborts
    the run at the first check past it, with the safe valve command in that same period and a cause
    naming the setting: 200 overruns after the slowdown (a few fewer where the machine overran by
    itself before it), 3 ms each, plus what the hypervisor took of the loop's CPU meanwhile
    (its steal, read in 10 ms ticks: up to one tick more than the reading; the loaded suite took 0.616 s
    against 0.614 s with one tick of steal read)."""
    from drivers.daq import Status
    from drivers.sim import SimDaq
    from plant.rig import Rig
    from vdlm_hil.run.controller import PiController, PiGains, hold_reference
    from vdlm_hil.run.estimator import DisplacementMap, Estimator
    from vdlm_hil.run.loop import ControlLoop, LoopConfig
    from vdlm_hil.run.safety import Safety, SafetyConfig
    from vdlm_hil.run.samples import EventLog, SampleRing

    late_ns = 2_500_000

    class SlowDaq(SimDaq):
        def _write(self, t_s, period_s, valve_command):
            super()._write(t_s, period_s, valve_command)
            self.k = getattr(self, "k", 0) + 1
            if self.k > 100:
                self.slow_from_s = getattr(self, "slow_from_s", t_s)
                end = self.loop.start_ns + round(t_s * 1e9) + late_ns  # the period's deadline + 2.5 ms
                while time.perf_counter_ns() < end:
                    pass

    period = 1e-3
    config = SafetyConfig(safe_valve_command=-0.05)  # not the controller's output at rest: the override shows
    budget = config.overrun_budget
    shipped = load_campaign(DEFAULT_CAMPAIGN).safety  # the default and the shipped campaign's agree
    assert (budget, config.overrun_window_s) == (shipped.overrun_budget, shipped.overrun_window_s)
    daq = SlowDaq(Rig(proto, 40.0, 5e6, proto.motor.l14_full_m, seed=1, kin=kin), period)
    est, events, ring = Estimator(kin, DisplacementMap(kin)), EventLog(), SampleRing(4096)
    loop = ControlLoop(daq, est, Safety(config, est, events, period), PiController(PiGains(49.29, 1446.0), period),
                       ring, events, LoopConfig(period, realtime=True))
    daq.loop = loop
    assert daq.configure() is Status.SUCCESS
    with beside:
        outcome = str(loop.run_step(hold_reference(proto.motor.l14_full_m, 3000), 0))
    assert outcome.startswith(f"aborted: loop_overruns: {budget + 1} above {budget + 0.5:g} "
                              f"([safety] overrun_budget = {budget} "), outcome
    rec = ring.buffer[:ring.count]
    assert rec["safe_state"][-1] and rec["valve_command"][-1] == -0.05
    assert loop.overruns == budget + 2  # within one window: the abort at the first check past the budget, whose
    # own write (the safe command) was slow too
    # The steal is read in whole ticks: what the hypervisor took lies within one tick above the reading.
    steal_s = beside.steal_s + beside.machine.steal_tick_s()
    took_s, bound_s = rec["t_s"][-1] - daq.slow_from_s, (budget + 1) * 3 * period + steal_s + period
    assert took_s <= bound_s, (took_s, bound_s, beside.steal_s)
