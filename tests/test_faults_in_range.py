"""Faults inside the ranges: the sensor faults offset, drift and gain on the measurement, the plant
faults leak, stick and valve_null on the simulated rig (what each changes, checked against physics
or against the same run without it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.calibration import ATMOSPHERE_PA
from drivers.faults import FaultError, PlantFaults, fault_from_table, parse_fault, with_faults
from drivers.sim import SimDaq
from plant.cylinder_pressure import fluid_state
from plant.parameters import DEFAULT_PARAMETER_FILE, load_prototype
from plant.rig import Rig

PERIOD_S = 1e-3


@pytest.fixture(scope="module")
def proto():
    return load_prototype(DEFAULT_PARAMETER_FILE)


def _readings(proto, faults, channel, n=400):
    daq = with_faults(SimDaq(Rig(proto, seed=3), PERIOD_S), faults)
    daq.configure()
    out = []
    for k in range(n):
        t = k * PERIOD_S
        out.append(daq.read(t, PERIOD_S)[channel])
        daq.write(t, PERIOD_S, 0.0)
    return np.array(out)


@pytest.mark.parametrize("spec, channel", [("offset:actuator1_cap_pa@0.1+0.2,value=2e5", "actuator1_cap_pa"),
                                           ("drift:actuator_stroke_m@0.1+0.2,value=0.004", "actuator_stroke_m"),
                                           ("gain:cylinder_pa@0.1+0.2,value=0.93", "cylinder_pa")])
def test_sensor_fault_changes_the_reading_by_its_value_in_its_window_only(proto, spec, channel):
    fault = parse_fault(spec)
    clean, faulty = _readings(proto, [], channel), _readings(proto, [fault], channel)
    t = np.arange(clean.size) * PERIOD_S
    inside = (t - 0.1 >= 0) & (t - 0.1 < 0.2)  # [start, start + duration) in the loop's float arithmetic
    assert np.array_equal(clean[~inside], faulty[~inside])  # the same seed: the same readings outside
    if fault.kind == "offset":
        expected = clean + 2e5
    elif fault.kind == "drift":
        expected = clean + 0.004 * (t - 0.1)
    else:  # a gauge transducer's span: about the atmosphere
        expected = ATMOSPHERE_PA + 0.93 * (clean - ATMOSPHERE_PA)
    assert np.allclose(faulty[inside], expected[inside], rtol=0, atol=1e-9 * max(1.0, np.abs(clean).max()))


def test_sensor_and_plant_faults_from_a_campaign_table_and_bad_ones_in_one_line():
    f = fault_from_table("[[step]] 2 fault", {"kind": "gain", "channel": "actuator2_rod_pa", "start_s": 1, "value": 0.93})
    assert (f.kind, f.value, f.start_s) == ("gain", 0.93, 1.0)
    assert fault_from_table("[[step]] 1 fault", {"kind": "leak", "value": 3.3e-12}).kind == "leak"
    for spec, words in (("offset:actuator1_cap_pa", "needs value"), ("stick,value=-1", ">= 0"),
                        ("valve_null,value=2", "[-1, 1]"), ("leak:actuator1_cap_pa,value=1e-12", "takes no channel")):
        with pytest.raises(FaultError, match=None) as err:
            parse_fault(spec)
        assert words in str(err.value) and "\n" not in str(err.value)


def test_a_plant_fault_on_the_can_backend_is_refused_naming_the_rig_node():
    from drivers.can_daq import CanDaq

    with pytest.raises(FaultError, match="vdlm-hil rig --fault"):
        with_faults(CanDaq("virtual", "i23-refuse"), [parse_fault("stick,value=3")])


def test_leak_across_the_pistons_conserves_the_oil_and_relaxes_at_its_rate(proto):
    """DAM locked, valve centred: the chambers exchange oil only through the valve's own land leakage
    and the piston leak. The leak's part: the volume leaving the cap chamber enters the rod chamber
    (beta/V·Δp per side) and the pressure difference relaxes at C·(beta_c/V_c + beta_r/V_r)."""
    rig = Rig(proto, seed=1)
    rig.locked = True
    c = rig.circuit
    state = np.array([0.0, 0.0, 9e6, 2e6])
    before = state.copy()
    leak, dt = 3.3e-12, 1e-3
    c.leak_across_pistons(state, rig.l14, leak, dt)
    v_cap, v_rod = c.volumes_m3(rig.l14)
    k_cap = 1 / (fluid_state(before[2], *c.fluid)[1] * v_cap)
    k_rod = 1 / (fluid_state(before[3], *c.fluid)[1] * v_rod)
    out_of_cap = (before[2] - state[2]) / k_cap
    into_rod = (state[3] - before[3]) / k_rod
    assert out_of_cap > 0 and math.isclose(out_of_cap, into_rod, rel_tol=1e-12)
    # The first-order flow over a short step: Q = C·Δp (exact relaxation within (k·C·dt)/2 of it).
    assert math.isclose(out_of_cap / dt, leak * 7e6, rel_tol=0.5 * leak * (k_cap + k_rod) * dt + 1e-9)


def test_plant_faults_change_the_rig_only_in_their_window(proto):
    """stick ×3 triples the friction the kernel is given; valve_null shifts the valve's input (a
    centred command on a shifted null moves the DAM as the shifted command does on a healthy one)."""
    faults = [parse_fault("stick@0.05+0.05,value=3"), parse_fault("valve_null@0.05+0.05,value=0.02")]
    rig = Rig(proto, seed=1)
    seal = rig._args[2][0]
    plant = PlantFaults(faults)
    plant.apply(rig, 0.06)
    assert rig._args[2][0] == pytest.approx(3 * seal) and rig.valve_null == 0.02
    plant.apply(rig, 0.2)
    assert rig._args[2][0] == pytest.approx(seal) and rig.valve_null == 0.0
    shifted, healthy = Rig(proto, seed=1), Rig(proto, seed=1)
    shifted.set_plant_faults(valve_null=0.02)
    for _ in range(50):
        shifted.step(0.0, PERIOD_S)
        healthy.step(0.02, PERIOD_S)
    assert shifted.l14 == healthy.l14 and shifted.l14 != Rig(proto, seed=1).l14
