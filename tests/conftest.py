"""Shared fixtures: the prototype and its kinematic model, built once per test session."""

import pytest

from plant.kinematics import MotorKinematics
from plant.parameters import load_prototype


@pytest.fixture(scope="session")
def proto():
    return load_prototype()


@pytest.fixture(scope="session")
def kin(proto):
    return MotorKinematics(proto)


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
