"""Every alarm trips and takes its action within one period: faults are injected into the simulated
rig's measurement at a known period, and that period's record already shows the alarm, the safe
valve command and the event (time, channel, value, cause, action)."""

import copy
import math
import time

import numpy as np
import pytest

from drivers.daq import CHANNEL_INDEX, DaqBackend
from drivers.sim import SimDaq
from plant.rig import Rig
from vdlm_hil.run.controller import PiController, PiGains, hold_reference
from vdlm_hil.run.estimator import DisplacementMap, Estimator
from vdlm_hil.run.loop import ControlLoop, LoopConfig
from vdlm_hil.run.safety import AlarmSpec, Safety, SafetyConfig
from vdlm_hil.run.samples import EventLog, SampleRing

T = 1e-3
FAULT_AT = 10
SAFE = -0.05  # not the controller's output near rest, so the override is visible


class FaultyDaq(DaqBackend):
    """SimDaq with a fault applied to the measurement from period `start` on (and a slow write, for
    overruns); `k` the number of periods written."""

    name = "faulty"

    def __init__(self, inner, fault=None, start=FAULT_AT, write_delay_s=0.0):
        self.inner, self.fault, self.start, self.write_delay_s = inner, fault, start, write_delay_s
        self.period_s = inner.period_s
        self.k = 0
        self.written = []

    def _read(self, t_s, period_s):
        m = self.inner.read(t_s, period_s)
        if self.fault is not None and self.k >= self.start:
            self.fault(m)
        return m

    def _write(self, t_s, period_s, valve_command):
        self.written.append(valve_command)
        self.inner.write(t_s, period_s, valve_command)
        if self.write_delay_s and self.k >= self.start:
            end = time.perf_counter() + self.write_delay_s
            while time.perf_counter() < end:
                pass
        self.k += 1

    def set_operating_point(self, speed_rpm, delta_p_pa):
        self.inner.set_operating_point(speed_rpm, delta_p_pa)


@pytest.fixture(scope="module")
def base(proto, kin):
    return Rig(proto, 40.0, 5e6, proto.motor.l14_full_m, seed=1, kin=kin), DisplacementMap(kin)


def make_loop(base, kin, fault=None, config=None, realtime=False, write_delay_s=0.0):
    rig, dmap = base
    daq = FaultyDaq(SimDaq(copy.deepcopy(rig)), fault, write_delay_s=write_delay_s)
    est = Estimator(kin, dmap)
    events, ring = EventLog(), SampleRing(1024)
    safety = Safety(config or SafetyConfig(safe_valve_command=SAFE), est, events, T)
    loop = ControlLoop(daq, est, safety, PiController(PiGains(150.0, 1500.0), T), ring, events,
                       LoopConfig(T, realtime=realtime))
    return loop, daq, ring, events


def setter(channel, value):
    k = CHANNEL_INDEX[channel]

    def fault(m):
        m.values[k] = value
    return fault


CASES = [
    *[(f"over_pressure:{c}", setter(c, 17e6), c, 17e6, "safe_state") for c in
      ("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa")],
    ("displacement_range", setter("actuator_stroke_m", 0.045), "l14_m", 0.160, "abort"),  # 8 mm past the 50 % end stop
    ("displacement_range", setter("actuator_stroke_m", math.nan), "l14_m", math.nan, "abort"),  # a NaN reading
    ("rig_heartbeat", lambda m: setattr(m, "rig_alive", False), "rig_alive", 0.0, "safe_state"),
]


@pytest.mark.parametrize("name, fault, signal, value, action", CASES, ids=[f"{c[0]}-{c[3]}" for c in CASES])
def test_alarm_trips_in_the_period_of_the_fault(base, kin, name, fault, signal, value, action):
    loop, daq, ring, events = make_loop(base, kin, fault)
    outcome = str(loop.run_step(hold_reference(kin.proto.motor.l14_full_m, 30), 0))
    rec = ring.buffer[:ring.count]
    bit = next(k for k, s in enumerate(loop.safety.specs) if s.name == name)
    tripped = np.flatnonzero(rec["alarm_bits"] & (1 << bit))
    assert tripped[0] == FAULT_AT  # not one period later
    assert not np.any(rec["safe_state"][:FAULT_AT]) and not np.any(rec["valve_command"][:FAULT_AT] == SAFE)
    assert rec["safe_state"][FAULT_AT] and rec["valve_command"][FAULT_AT] == SAFE
    assert daq.written[FAULT_AT] == SAFE  # the rig got the safe command in that same period
    alarm = next(e for e in events.all() if e.kind == "alarm" and e.cause.startswith(name))
    assert alarm.t_s == pytest.approx(FAULT_AT * T) and alarm.channel == signal and alarm.action == action
    assert alarm.value == pytest.approx(value, nan_ok=True) and alarm.step == 0
    if action == "abort":
        assert outcome.startswith("aborted: displacement_range") and ring.count == FAULT_AT + 1
    else:
        assert outcome == "completed" and np.all(rec["valve_command"][FAULT_AT:] == SAFE)  # latched


def test_stale_channel(base, kin):
    """A channel not updated for more than `stale_periods` periods: the stroke (needed for control)
    takes the safe state, the instrumented cylinder's pressure (not needed) only indicates."""
    def stale(m):
        m.age_s[CHANNEL_INDEX["actuator_stroke_m"]] = 6 * T
        m.age_s[CHANNEL_INDEX["cylinder_pa"]] = 6 * T
    loop, daq, ring, events = make_loop(base, kin, stale)
    loop.run_step(hold_reference(kin.proto.motor.l14_full_m, 20), 0)
    rec = ring.buffer[:ring.count]
    assert rec["safe_state"][FAULT_AT] and not rec["safe_state"][FAULT_AT - 1]
    alarms = {e.channel: e for e in events.all() if e.kind == "alarm"}
    assert alarms["age_periods:actuator_stroke_m"].action == "safe_state"
    assert alarms["age_periods:cylinder_pa"].action == "indicate"
    assert alarms["age_periods:actuator_stroke_m"].value == pytest.approx(6.0)
    assert len(alarms) == 2


def test_overrun_budget_aborts(base, kin):
    """Real-time pacing with a write that takes 2.5 ms from period 10 on: every such period overruns
    (its work ends after the next deadline; the shared machine may add one of its own earlier). With
    a budget of 2, the period after the third overrun — the first check once the count passed the
    budget — aborts with the safe valve command."""
    loop, daq, ring, events = make_loop(base, kin, config=SafetyConfig(safe_valve_command=SAFE, overrun_budget=2),
                                        realtime=True, write_delay_s=2.5e-3)
    outcome = str(loop.run_step(hold_reference(kin.proto.motor.l14_full_m, 60), 0))
    assert outcome.startswith("aborted: loop_overruns")
    overruns = [e for e in events.all() if e.kind == "overrun"]
    assert len(overruns) >= 3 and loop.overruns == len(overruns)
    rec = ring.buffer[:ring.count]
    assert rec["period"][-2] == round(overruns[2].t_s / T)  # the third overrun, then the aborting period
    assert rec["safe_state"][-1] and rec["valve_command"][-1] == SAFE and not rec["safe_state"][-2]
    assert rec["period"][-1] - rec["period"][-2] >= 2  # the overrun skipped the deadline it missed


def test_persistence_and_hysteresis(base, kin):
    """An extra alarm with 3 ms persistence on the cap pressure: a 2-period excursion does not trip it,
    a longer one trips on its third period; it clears only once the value is below high − hysteresis."""
    cap = CHANNEL_INDEX["actuator1_cap_pa"]
    pattern = {k: v for k, v in [(12, 9e6), (13, 9e6), (20, 9e6), (21, 9e6), (22, 9e6), (23, 9e6),
                                 (24, 7.9e6), (25, 7.9e6), (26, 7.5e6)]}

    class Pattern(FaultyDaq):
        def _read(self, t_s, period_s):
            m = self.inner.read(t_s, period_s)
            if self.k in pattern:
                m.values[cap] = pattern[self.k]
            else:
                m.values[cap] = 5e6
            return m

    extra = AlarmSpec("cap_high", "actuator1_cap_pa", high=8e6, hysteresis=0.3e6, persistence_s=3e-3,
                      action="indicate")
    loop, daq, ring, events = make_loop(base, kin, config=SafetyConfig(extra=(extra,)))
    loop.daq = Pattern(daq.inner)
    loop.run_step(hold_reference(kin.proto.motor.l14_full_m, 30), 0)
    bit = len(loop.safety.specs) - 1
    active = np.flatnonzero(ring.buffer[:ring.count]["alarm_bits"] & (1 << bit))
    assert list(active) == [22, 23, 24, 25]  # tripped on the 3rd period above; 7.9 MPa is not below 7.7
    assert not np.any(ring.buffer[:ring.count]["safe_state"])  # indicate only
    kinds = [(e.kind, round(e.t_s / T)) for e in events.all() if e.channel == "actuator1_cap_pa"]
    assert kinds == [("alarm", 22), ("alarm_cleared", 26)]


def test_release_after_the_fault_is_gone(base, kin):
    """The safe state holds after the over-pressure clears, until `release`; the controller then
    restarts bumplessly from the safe command."""
    loop, daq, ring, events = make_loop(base, kin)
    daq.fault, daq.start = setter("actuator1_cap_pa", 17e6), FAULT_AT
    ref = hold_reference(kin.proto.motor.l14_full_m, 15)
    loop.run_step(ref, 0)
    daq.fault = None
    loop.run_step(ref, 0)
    assert loop.safety.safe_state and ring.buffer[ring.count - 1]["valve_command"] == SAFE
    assert loop.safety.release()
    loop.request_reset()
    loop.run_step(ref[:1], 1)
    last = ring.buffer[ring.count - 1]
    assert not last["safe_state"]
    assert last["valve_command"] == pytest.approx(SAFE + loop.ctrl.gains.ki_per_m_s * T *
                                                  (ref[0] - (last["actuator_stroke_m"] + kin.proto.servo.actuator_retracted_l14_m)))


def test_alarm_specs_are_checked():
    with pytest.raises(ValueError, match="unknown signal"):
        AlarmSpec("x", "no_such_signal")
    with pytest.raises(ValueError, match="action must be one of"):
        AlarmSpec("x", "force_n", high=1.0, action="panic")
    with pytest.raises(ValueError, match="low must be < high"):
        AlarmSpec("x", "force_n", low=2.0, high=1.0)
