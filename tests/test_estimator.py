"""The estimate: displacement from the Hall stroke through the kinematic map, actuator forces from
the cap/rod pressures, checked against the kinematics and against the simulated rig's truth."""

import math

import numpy as np
import pytest

from drivers.sim import SimDaq
from plant.rig import Rig
from vdlm_hil.run.estimator import DisplacementMap, Estimator


@pytest.fixture(scope="module")
def dmap(kin):
    return DisplacementMap(kin)


def test_map_follows_the_kinematics(kin, dmap):
    """At points between the map's nodes the table is within 1e-6 of `fractional_displacement`
    (the spline through 34 solves is within 1e-7; the 10 µm grid's linear step adds < 1e-7)."""
    lo, hi = kin.l14_range_m
    l14 = np.random.default_rng(3).uniform(lo, hi, 12)
    exact = kin.fractional_displacement(l14)
    assert np.max(np.abs([dmap.fraction_at(x) for x in l14] - exact)) < 1e-6
    assert dmap.fraction_at(kin.proto.motor.l14_full_m) == pytest.approx(1.0, abs=2e-3)
    assert dmap.fraction_at(kin.proto.motor.l14_half_m) == pytest.approx(0.5, abs=2e-3)


def test_map_inverse_and_edges(kin, dmap):
    for fraction in (0.5, 0.62, 0.75, 0.9, 1.0):
        assert dmap.fraction_at(dmap.l14_at(fraction)) == pytest.approx(fraction, abs=1e-7)
    lo, hi = kin.l14_range_m
    assert dmap.fraction_at(lo - 0.01) == dmap.fraction_at(lo)  # clamped to the end stops' span
    assert dmap.fraction_at(hi + 0.01) == dmap.fraction_at(hi)
    assert math.isnan(dmap.fraction_at(math.nan))
    with pytest.raises(ValueError, match="outside the reachable"):
        dmap.l14_at(0.3)


def test_force_and_displacement_against_the_rigs_truth(proto, kin, dmap):
    """Over 300 periods of moving and holding, the estimated force of each actuator stays within what
    its two transducers' ±0.25 % FS allow (|A_cap·e_cap| + |A_rod·e_rod|, e = 0.25 % of 0–3000 psi =
    51.7 kPa: 38.8 N per actuator, 77.6 N for both), while the force itself spans kilonewtons; the
    length is within the Hall sensor's ±1 mm calibrated accuracy plus one 25 µm step."""
    rig = Rig(proto, 40.0, 5e6, proto.motor.l14_full_m, seed=7, kin=kin)
    daq = SimDaq(rig)
    est = Estimator(kin, dmap)
    s = proto.sensors
    e_pa = s.actuator_pressure_accuracy_fs * s.actuator_pressure_range_pa
    bound_one = (est.cap_area_m2 + est.rod_area_m2) * e_pa
    errors, errors1, errors2, forces, l14_errors = [], [], [], [], []
    for k in range(300):
        est.update(daq.read(k * 1e-3, 1e-3))
        truth = rig.truth()  # the rig's two actuators share one pair of chambers: each carries half
        errors.append(est.force_n - truth.hydraulic_force_n)
        errors1.append(est.force1_n - truth.hydraulic_force_n / 2)
        errors2.append(est.force2_n - truth.hydraulic_force_n / 2)
        forces.append(truth.hydraulic_force_n)
        l14_errors.append(est.l14_m - truth.l14_m)
        daq.write(k * 1e-3, 1e-3, 0.3 * math.sin(k / 15))
    assert np.ptp(forces) > 1000.0
    assert np.max(np.abs(errors1)) <= bound_one and np.max(np.abs(errors2)) <= bound_one
    assert np.max(np.abs(errors)) <= 2 * bound_one
    assert np.max(np.abs(errors)) > 0.0  # the transducers do err: the estimate is not the truth
    assert np.max(np.abs(l14_errors)) <= s.hall_accuracy_fs * s.hall_range_m + s.hall_resolution_m
    assert est.displacement == pytest.approx(dmap.fraction_at(est.l14_m))
