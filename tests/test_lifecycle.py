"""The backend lifecycle (drivers.daq): transitions and their statuses on every backend, the
readiness handshake, the safe command on deactivation, the registry, and faults sorted into the
layers that can apply them."""

import math

import can
import pytest

from drivers import RUN_BACKENDS, backend_class, open_daq
from drivers.calibration import load_rig_config
from drivers.can_daq import CanDaq
from drivers.daq import CHANNEL_INDEX, BackendState, DaqError, Pacing, Readiness, RunSetup, Status
from drivers.faults import FaultError, FaultyBus, FaultyDaq, parse_fault, with_faults
from drivers.sim import SimDaq
from plant.rig import Rig
from vdlm_hil.run.backends import run_pacing
from vdlm_hil.run.safety import CONTROL_CHANNELS

T = 1e-3
READY = Readiness(CONTROL_CHANNELS, safe_command=0.25, steady_s=0.0, timeout_s=0.2)


@pytest.fixture()
def rig(proto, kin):
    return Rig(proto, 40.0, 5e6, proto.motor.l14_full_m, seed=0, kin=kin)


@pytest.mark.parametrize("name", ["sim", "virtual"])
def test_each_transition_returns_success_and_moves_the_state(name, rig):
    """UNCONFIGURED → INACTIVE → ACTIVE → INACTIVE → FINALIZED, each a SUCCESS; the simulated backends
    build their rig at configure when given a factory."""
    daq = open_daq(name, rig=lambda: rig)
    assert daq.state is BackendState.UNCONFIGURED
    assert daq.configure() is Status.SUCCESS and daq.state is BackendState.INACTIVE
    assert daq.activate(READY) is Status.SUCCESS and daq.state is BackendState.ACTIVE
    m = daq.read(0.0, T)
    assert m.rig_alive and all(m.age_s[k] < 5 * T for k in range(5))
    daq.write(0.0, T, 0.1)
    assert daq.deactivate() is Status.SUCCESS and daq.state is BackendState.INACTIVE
    assert daq.close() is Status.SUCCESS and daq.state is BackendState.FINALIZED
    assert daq.close() is Status.SUCCESS  # closing again: nothing


def test_a_transition_out_of_order_is_a_bug_not_a_failure(rig):
    daq = SimDaq(rig)
    with pytest.raises(RuntimeError, match=r"SimDaq.activate\(\) in state unconfigured, needs inactive"):
        daq.activate(READY)


def test_a_backend_that_raises_other_than_daqerror_is_not_turned_into_a_failure(rig):
    """Only DaqError (what the user or the rig got wrong) is a FAILURE with its line; anything else
    is a bug and comes out as it is."""
    class Broken(SimDaq):
        def _on_configure(self):
            raise ZeroDivisionError("a bug")

    with pytest.raises(ZeroDivisionError):
        Broken(rig).configure()


def test_the_can_handshake_fails_in_one_line_when_no_rig_answers():
    """An empty bus: activation waits `timeout_s` on the wall clock, then FAILURE naming what is
    missing; the backend stays inactive and closes cleanly."""
    daq = CanDaq("virtual", "test_lifecycle_empty")
    assert daq.configure() is Status.SUCCESS
    assert daq.activate(READY) is Status.FAILURE and daq.state is BackendState.INACTIVE
    assert daq.reason.startswith("no steady data from the rig within 0.2 s (rig heartbeat missing; stale: ")
    assert "actuator_stroke_m" in daq.reason and "\n" not in daq.reason
    daq.close()


def test_deactivation_sends_the_safe_command_to_the_rig(rig):
    """On the virtual bus: after the loop's last command (0.8), `deactivate` sends the safe command
    the activation was given (0.25), and the rig node applies it at its next tick."""
    daq = open_daq("virtual", rig=rig)
    with daq:
        assert daq.activate(READY) is Status.SUCCESS
        for k in range(3):
            daq.read(k * T, T)
            daq.write(k * T, T, 0.8)
        daq.read(3 * T, T)
        assert daq.node.valve_command == pytest.approx(0.8, abs=1e-4)
        assert daq.deactivate() is Status.SUCCESS
        daq.node.tick(4 * T)
        assert daq.node.valve_command == pytest.approx(0.25, abs=1e-4)


def test_the_registry_finds_each_backend_by_name():
    assert {name: backend_class(name).name for name in ("sim", "can", "virtual", "replay")} == {
        "sim": "sim", "can": "can", "virtual": "virtual", "replay": "replay"}
    assert set(RUN_BACKENDS) <= {"sim", "can", "virtual"}
    with pytest.raises(ValueError, match=r"unknown DAQ backend 'serial' \(expected one of sim, can, virtual, replay\)"):
        backend_class("serial")


def test_pacing_and_setup_a_backend_cannot_take_are_one_line():
    assert run_pacing("sim", None) is Pacing.SIMULATED and run_pacing("can", None) is Pacing.REALTIME
    assert run_pacing("virtual", "realtime") is Pacing.REALTIME
    with pytest.raises(ValueError, match="--pacing simulated: the can backend runs realtime only") as err:
        run_pacing("can", "simulated")
    assert "\n" not in str(err.value)
    setup = RunSetup(load_rig_config(), T, None, {"channel": "can0"})
    for name in ("sim", "virtual"):
        with pytest.raises(DaqError, match=f"--channel: the {name} backend"):
            backend_class(name).for_run(setup)


def test_faults_go_to_the_layer_that_can_apply_them(rig):
    """sim: value faults on a FaultyDaq around it, frame faults refused; virtual: frame faults and
    stop_rig in its own frame path, nan on the measurement; can: frame faults on the frames it
    receives, stop_rig and nan on the measurement."""
    drop, nan, stop, crc = (parse_fault(s) for s in ("drop:actuator_stroke_m@0.1", "nan:cylinder_pa@0.1",
                                                     "stop_rig@0.1", "bad_checksum:actuator_stroke_m@0.1"))
    sim = with_faults(SimDaq(rig), [drop, nan, stop])
    assert isinstance(sim, FaultyDaq) and isinstance(sim.inner, SimDaq)
    with pytest.raises(FaultError, match="fault bad_checksum:actuator_stroke_m: works on frames; the sim backend has no"):
        with_faults(SimDaq(rig), [crc])
    virtual = open_daq("virtual", rig=rig)
    wrapped = with_faults(virtual, [drop, stop, crc, nan])
    assert isinstance(wrapped, FaultyDaq) and [f.kind for f in wrapped.windows.faults] == ["nan"]
    assert list(virtual._faults) == [drop, stop, crc]
    assert with_faults(open_daq("virtual", rig=rig), [drop]).__class__.__name__ == "VirtualRigDaq"
    bus = CanDaq("virtual", "test_lifecycle_faults")
    wrapped = with_faults(bus, [crc, stop])
    assert [f.kind for f in wrapped.windows.faults] == ["stop_rig"]
    with wrapped:
        assert isinstance(bus.bus, FaultyBus) and isinstance(bus.bus, can.BusABC)  # a real bus around the bus


def test_no_fault_window_is_open_during_the_handshake(rig):
    """A fault from t = 0 on: the activation (before the run's clock) sees clean data and succeeds;
    the loop's first read at t = 0 has the fault."""
    stroke = CHANNEL_INDEX["actuator_stroke_m"]
    daq = with_faults(SimDaq(rig), [parse_fault("drop:actuator_stroke_m@0")])
    with daq:
        assert daq.activate(Readiness(CONTROL_CHANNELS)) is Status.SUCCESS
        m = daq.read(0.0, T)
        assert not m.fresh[stroke] and math.isfinite(m.values[stroke])


@pytest.mark.slow
def test_a_run_whose_rig_never_answers_leaves_no_folder(tmp_path):
    """`can` on a bus where no rig answers: configure succeeds (the bus opens), activation fails after
    its 5 s on the wall clock; the run stops with that one line (DaqError: exit 2 on the command line),
    the recorder's files and the run folder made for them removed."""
    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.runner import execute

    path = tmp_path / "c.toml"
    path.write_text('[campaign]\nname = "c"\n[controller]\nkp_per_m = 49.29\nki_per_m_s = 1446.0\n[[step]]\n'
                    'name = "hold"\nspeed_rpm = 40.0\ndelta_p_pa = 5e6\ndisplacement = 1.0\nduration_s = 0.1\n')
    out = tmp_path / "logs"
    with pytest.raises(DaqError, match=r"no steady data from the rig within 5 s \(rig heartbeat missing") as err:
        execute(load_campaign(path), backend="can", out=out, bus_options={"interface": "virtual", "channel": "nobody"})
    assert "\n" not in str(err.value) and list(out.iterdir()) == []
