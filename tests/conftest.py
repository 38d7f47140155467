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


@pytest.fixture(scope="session", autouse=True)
def private_catalog(tmp_path_factory):
    """Every test's runs go to a catalog of runs in a temporary folder, never the user's own."""
    import os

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
