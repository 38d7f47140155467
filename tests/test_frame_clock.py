"""The can backend's estimate of the frames' clock against outliers and steps: a frame stamped in
the future, the peer's clock stepping back or forward 0.5 s, stamps of inf and NaN. Each is
dropped or followed, and counted (`bad_timestamp`, `clock_jump`); no channel goes stale for it,
`Measurement.t_s` stays finite, and a run on the virtual backend through all of them passes."""

import itertools
import math

import can
import numpy as np
import pytest

from drivers.calibration import NodeSettings
from drivers.can_daq import CanDaq
from drivers.daq import Readiness
from drivers.rig_node import RigNode
from plant.rig import Rig

PERIOD_S = 1e-3
STALE_S = 20 * PERIOD_S  # the shipped campaigns' [safety] stale_periods
_channels = itertools.count()


class StampedBus:
    """The rig node's side of a virtual bus whose frames leave stamped by `stamp(k, t)` (k the
    frame's number): the peer's clock as a test wants it."""

    def __init__(self, bus, stamp):
        self.bus, self.stamp, self.sent = bus, stamp, 0

    def send(self, msg, timeout=None):
        msg.timestamp = self.stamp(self.sent, msg.timestamp)
        self.sent += 1
        self.bus.send(msg, timeout)

    def recv(self, timeout=None):
        return self.bus.recv(timeout)


@pytest.fixture(scope="module")
def rig(proto):
    from plant.kinematics import MotorKinematics

    return lambda: Rig(proto, seed=1, kin=MotorKinematics(proto))


def run_periods(rig, stamp, periods=400):
    """The node and the backend in step on a local clock of 1 ms periods, the node's frames stamped
    by `stamp`; per period the measurement's largest age of a control channel and its t_s, and the
    backend's error counts at the end."""
    channel = f"test_frame_clock_{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    now = [100.0]
    node = RigNode(StampedBus(node_bus, stamp), rig(), NodeSettings())
    ages, t = [], []
    try:
        with CanDaq("virtual", channel, clock=lambda: now[0], preserve_timestamps=True) as daq:
            for k in range(periods):
                now[0] = 100.0 + k * PERIOD_S
                node.tick(now[0])
                m = daq.read(now[0], PERIOD_S)
                daq.write(now[0], PERIOD_S, 0.0)
                if k > 5:
                    ages.append(float(np.max(m.age_s[:6])))
                    t.append(m.t_s)
                    assert not Readiness(channels=("actuator_stroke_m",)).unready(m, PERIOD_S), (k, m.age_s)
            errors = dict(m.errors)
    finally:
        node_bus.shutdown()
    return np.array(ages), np.array(t), errors


def test_a_clean_clock_counts_nothing(rig):
    ages, t, errors = run_periods(rig, lambda k, ts: ts)
    assert errors["bad_timestamp"] == errors["clock_jump"] == 0 and np.all(ages <= PERIOD_S + 1e-9)


def test_one_frame_stamped_in_the_future_is_dropped_and_counted(rig):
    """Before: the estimate took it as the fastest delivery ever, every age became 1000 s, for good."""
    ages, t, errors = run_periods(rig, lambda k, ts: ts + 1000.0 if k == 800 else ts)
    assert errors["bad_timestamp"] == 1 and errors["clock_jump"] == 0
    assert np.all(ages < STALE_S) and np.all(t < 100.5)


@pytest.mark.parametrize("step_s", [-0.5, 0.5])
def test_the_peer_clock_stepping_is_followed_and_counted(rig, step_s):
    """From frame 800 (period ~160) every stamp is 0.5 s off: two periods held back, then the
    estimate follows, ages go on unbroken (before: back 0.5 s, every channel stale with nothing counted)."""
    ages, t, errors = run_periods(rig, lambda k, ts: ts + step_s if k >= 800 else ts)
    assert errors["clock_jump"] == 1 and errors["bad_timestamp"] == 0
    assert np.all(ages < 4 * PERIOD_S), ages.max()
    jumps = np.diff(t)
    assert np.count_nonzero(np.abs(jumps) > 0.01) == 1  # t_s on the frames' clock: it steps once with it
    assert np.count_nonzero(jumps == 0) <= 2  # and moves on: the two periods held back at most


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_a_stamp_of_inf_or_nan_is_dropped_and_counted(rig, bad):
    """Before: inf stuck Measurement.t_s at inf and every age at -inf."""
    ages, t, errors = run_periods(rig, lambda k, ts: bad if k in (801, 1203) else ts)
    assert errors["bad_timestamp"] == 2 and errors["clock_jump"] == 0
    assert np.all(np.isfinite(t)) and np.all(ages < STALE_S) and t[-1] == pytest.approx(100.399)


def test_a_run_through_every_clock_trouble_passes(tmp_path, monkeypatch):
    """The default campaign on the virtual backend, the rig's frames stamped: one 1000 s in the future
    at 1 s, inf at 2 s, 0.5 s back from 3 s on, NaN at 4 s. Every step passes, no alarm; the backend
    counted 3 bad stamps and 1 clock jump (before: stale from 1 s on, the run aborted)."""
    import drivers.virtual_rig as virtual_rig
    from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
    from vdlm_hil.run.runner import execute

    class Restamped(virtual_rig.FaultyBus):
        def send_batch(self, msgs):  # one tick's frames, stamped with the tick's time
            tick = round(msgs[0].timestamp, 6) if msgs else None
            for m in msgs:
                m.timestamp -= 0.5 if m.timestamp >= 3.0 else 0.0
            odd = {1.0: msgs[0].timestamp + 1000.0, 2.0: math.inf, 4.0: math.nan} if msgs else {}
            if tick in odd:
                msgs[0].timestamp = odd[tick]
            super().send_batch(msgs)

    backends = []
    configure = virtual_rig.VirtualRigDaq._on_configure
    monkeypatch.setattr(virtual_rig, "FaultyBus", Restamped)
    monkeypatch.setattr(virtual_rig.VirtualRigDaq, "_on_configure", lambda self: (backends.append(self), configure(self))[1])
    r = execute(load_campaign(DEFAULT_CAMPAIGN), backend="virtual", out=tmp_path, logs=False)
    assert r.exit_code == 0, r.summary["stop_reason"]
    assert not [e for e in r.events if e.kind == "alarm"]
    errors = backends[0].measurement.errors
    assert errors["bad_timestamp"] == 3 and errors["clock_jump"] == 1, errors


def test_a_first_read_that_comes_late_does_not_hold_back_the_next_frames(rig):
    """The first frames wait 20 ms for their read (a loaded machine): the estimate that read gives is
    20 ms loose, and the next frames, read at once, looked 20 ms early: held back as a clock step
    (before: `clock_jump` 1, the stroke stale for two periods; in a test reading one frame, never read)."""
    channel = f"test_frame_clock_{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    now = [100.0]
    node = RigNode(node_bus, rig(), NodeSettings())
    try:
        with CanDaq("virtual", channel, clock=lambda: now[0], preserve_timestamps=True) as daq:
            node.tick(now[0])
            now[0] += 0.02
            daq.read(now[0], PERIOD_S)
            for k in range(1, 50):
                now[0] += PERIOD_S
                node.tick(now[0])
                m = daq.read(now[0], PERIOD_S)
                daq.write(now[0], PERIOD_S, 0.0)
                assert m.fresh[:6].all() and np.max(m.age_s[:6]) <= PERIOD_S + 1e-9, (k, m.age_s)
            assert m.errors["clock_jump"] == m.errors["bad_timestamp"] == 0, m.errors
    finally:
        node_bus.shutdown()
