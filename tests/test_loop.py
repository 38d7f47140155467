"""The fixed-rate loop: one record per period, the same periods in simulated and real time, the
overrun policy, a stop request, and no allocation on the hot path."""

import copy
import time
import tracemalloc

import numpy as np
import pytest

from drivers.daq import DaqBackend, Measurement
from drivers.sim import SimDaq
from plant.rig import Rig
from vdlm_hil.run.controller import PiController, PiGains, eq7_reference, hold_reference
from vdlm_hil.run.estimator import DisplacementMap, Estimator
from vdlm_hil.run.loop import ControlLoop, LoopConfig, Outcome
from vdlm_hil.run.safety import Safety, SafetyConfig
from vdlm_hil.run.samples import EventLog, SampleRing

T = 1e-3
TIMING_FIELDS = ("period", "t_s", "lateness_s", "work_s")


class RecordingDaq(DaqBackend):
    """A DAQ around another that keeps every command and the times it was given, and can be slow or
    ask to stop at given periods (the period number from the loop's time)."""

    name = "recording"

    def __init__(self, inner, slow_from=None, delay_s=0.0, stop_at=None, loop=None):
        self.inner, self.period_s = inner, inner.period_s
        self.slow_from, self.delay_s, self.stop_at, self.loop = slow_from, delay_s, stop_at, loop
        self.written, self.read_at, self.written_at = [], [], []

    def _read(self, t_s, period_s):
        self.read_at.append((t_s, period_s))
        return self.inner.read(t_s, period_s)

    def _write(self, t_s, period_s, valve_command):
        self.inner.write(t_s, period_s, valve_command)
        self.written.append(valve_command)
        self.written_at.append((t_s, period_s))
        k = round(t_s / period_s)
        if self.slow_from is not None and k >= self.slow_from:
            self.slow_from = None  # once: the first period run from there on
            time.sleep(self.delay_s)
        if k == self.stop_at:
            self.loop.stop_requested = "SIGTERM"

    def set_operating_point(self, speed_rpm, delta_p_pa):
        self.inner.set_operating_point(speed_rpm, delta_p_pa)


@pytest.fixture(scope="module")
def parts(proto, kin):
    return Rig(proto, 40.0, 5e6, proto.motor.l14_full_m, seed=2, kin=kin), DisplacementMap(kin)


def make(parts, kin, realtime=False, **daq_options):
    rig, dmap = parts
    daq = RecordingDaq(SimDaq(copy.deepcopy(rig)), **daq_options)
    est = Estimator(kin, dmap)
    events, ring = EventLog(), SampleRing(4096)
    safety = Safety(SafetyConfig(), est, events, T)  # the shipped limits; the real-time tests run under SCHED_FIFO
    loop = ControlLoop(daq, est, safety, PiController(PiGains(49.3, 1446.0), T), ring, events,
                       LoopConfig(T, realtime=realtime))
    daq.loop = loop
    return loop, daq, ring, events


def test_simulated_time_records_every_period(parts, kin):
    loop, daq, ring, events = make(parts, kin)
    ref = eq7_reference(0.121, 0.130, 0.05, 150, T)
    assert loop.run_step(ref[:50], 0).outcome is Outcome.COMPLETED
    assert str(loop.run_step(ref[50:], 1)) == "completed"
    rec = ring.buffer[:ring.count]
    assert ring.count == 150 and np.array_equal(rec["period"], np.arange(150))
    assert np.allclose(rec["t_s"], np.arange(150) * T) and np.all(rec["lateness_s"] == 0)
    assert np.all(rec["work_s"] > 0)
    assert np.array_equal(rec["step"], np.r_[np.zeros(50), np.ones(100)])
    assert np.array_equal(rec["valve_command"], daq.written)  # the record holds what the rig got
    assert np.allclose(rec["setpoint"], [loop.est.map.fraction_at(x) for x in ref])
    assert np.allclose(rec["pi_p"] + rec["pi_i"], rec["valve_command"])  # unsaturated throughout
    assert np.all(rec["fresh_mask"][1:] == (1 << 9) - 1)  # the sim backend refreshes every channel
    assert np.allclose(rec["daq_t_s"], np.arange(150) * T)  # the rig's clock, one period per write
    # The backend is given the loop's clock: each period's time and length, the same for read and write.
    assert daq.read_at == daq.written_at == [(k * T, T) for k in range(150)]
    assert events.all() == []


def test_real_time_runs_the_same_periods_on_the_wall_clock(parts, kin, realtime_thread):
    """Simulated and real-time pacing run the same period function: from the same rig the records are
    identical but for the timing fields (the sim backend steps the rig once per write, so even a
    skipped deadline leaves the sequence alone); in real time the deadlines are 1 ms apart on the wall clock."""
    sim = make(parts, kin)
    real = make(parts, kin, realtime=True)
    ref = hold_reference(0.121, 200)
    t0 = time.perf_counter()
    real[0].run_step(ref, 0)
    wall = time.perf_counter() - t0
    sim[0].run_step(ref, 0)
    a, b = sim[2].buffer[:sim[2].count], real[2].buffer[:real[2].count]
    assert len(a) == 200 and b["period"][-1] < 200  # the shared machine may make real time skip a few
    for name in a.dtype.names:
        if name not in TIMING_FIELDS:
            assert np.array_equal(a[name][:len(b)], b[name], equal_nan=True), name
    assert wall >= b["period"][-1] * T  # no deadline is run early
    assert np.all(b["lateness_s"] >= 0) and np.allclose(b["t_s"], b["period"] * T)


def test_overrun_skips_the_missed_deadlines(parts, kin, realtime_thread):
    """A period whose work ends 2.5 ms late: counted, an `overrun` event, and the deadlines it overran
    are skipped (the next record is period k + 3 or later), not run back to back."""
    loop, daq, ring, events = make(parts, kin, realtime=True, slow_from=20, delay_s=2.5e-3)
    loop.run_step(hold_reference(0.121, 150), 0)  # room for the machine's own stalls before and after
    rec = ring.buffer[:ring.count]
    k = int(np.flatnonzero((rec["period"] >= 20) & (rec["work_s"] >= 2.5e-3))[0])
    slow = int(rec["period"][k])
    assert rec["period"][k + 1] - slow >= 3
    assert any(e.kind == "overrun" and e.t_s == pytest.approx(slow * T) for e in events.all())
    assert loop.overruns >= 1 and loop.skipped >= 2
    skipped = np.sum(np.diff(rec["period"]) - 1) + (loop.k - 1 - rec["period"][-1])  # also after the last record
    assert loop.skipped == skipped  # every skipped deadline is counted


def test_stop_request_ends_after_the_current_period(parts, kin):
    loop, daq, ring, events = make(parts, kin, stop_at=5)
    result = loop.run_step(hold_reference(0.121, 100), 0)  # simulated time: no skips
    assert (result.outcome, result.reason, str(result)) == (Outcome.STOPPED, "SIGTERM", "stopped: SIGTERM")
    assert ring.count == 6


class StillDaq(DaqBackend):
    """A DAQ that never changes: isolates the loop's own work."""

    name = "still"
    period_s = T

    def __init__(self):
        self.m = Measurement(t_s=0.0, rig_alive=True)
        self.m.values[:] = [5e6, 5e6, 5e6, 5e6, 2e6, 0.006, 0.001, 0.0, -4.2]
        self.m.age_s[:] = 0.0
        self.m.fresh[:] = True

    def _read(self, t_s, period_s):
        return self.m

    def _write(self, t_s, period_s, valve_command):
        pass

    def set_operating_point(self, speed_rpm, delta_p_pa):
        pass


def test_no_allocation_per_period(parts, kin):
    """2000 periods of the loop itself (estimate, alarms, controller, record) leave no memory behind
    and never hold more than a few kilobytes at once: nothing grows per sample."""
    est = Estimator(kin, parts[1])
    events, ring = EventLog(), SampleRing(4096)
    still = SafetyConfig(frozen_periods=10**9)  # a DAQ that never changes is a frozen sensor: that alarm off here
    loop = ControlLoop(StillDaq(), est, Safety(still, est, events, T), PiController(PiGains(49.3, 1446.0), T),
                       ring, events, LoopConfig(T))
    ref = hold_reference(0.121, 2000)
    loop.run_step(ref[:200], 0)  # warm up
    tracemalloc.start()
    before, _ = tracemalloc.get_traced_memory()
    loop.run_step(ref, 0)
    after, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert after - before < 2048 and peak - before < 16384
    assert ring.count == 2200 and events.all() == []
