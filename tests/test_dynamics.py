"""Newton–Euler balances: conservation of power, global equilibrium, friction and ideal torque."""

import numpy as np
import pytest

from plant import dynamics as dyn_module
from plant.dynamics import FrictionDidNotConverge, InverseDynamics, o_ring_friction_n
from plant.reference_motion import step_motion

P_LOW, DP = 2e6, 33e6


def _smooth_pressure(kin, cam_angle, direction=-1):
    """A smooth stand-in for the cylinder pressures: high on the power stroke, low on the return.

    Conservation and equilibrium hold for any pressure field; smooth keeps finite differences clean.
    """
    local = cam_angle[None, :] - kin.module_angles[:, None]
    stroke_phase = np.mod(direction * kin.n_lobes * local, 2 * np.pi)  # 0 at TDC, pi at BDC
    return P_LOW + DP * 0.5 * (1 + np.tanh(8 * np.sin(stroke_phase)))


@pytest.fixture(scope="module")
def dyn(kin):
    return InverseDynamics(kin)


def _adjusting_state(kin, speed, t):
    mo = step_motion(t, 0.121, 0.150, settling_time_s=0.04, t_step_s=-0.01)
    return kin.solve(speed * t, mo.l14_m, mo.l14_dot_m_s, mo.l14_ddot_m_s2, speed)


def test_frictionless_balances_conserve_power(kin, dyn):
    """pressure power + actuator power + shaft power = d(kinetic energy)/dt.

    Kinetic energy comes from velocities alone and is differentiated numerically (central, h = 2 µs):
    an independent check of every balance. Tolerance 1e-5 of the largest power term: the finite
    difference's truncation error there is ~h²·d³KE/dt³ ≈ 1e-7 of it.
    """
    speed = -148 * 2 * np.pi / 60
    t = np.linspace(0.0, 0.05, 2001)
    h = 2e-6
    st = _adjusting_state(kin, speed, t)
    pressure = _smooth_pressure(kin, st.cam_angle)
    bal = dyn.solve(st, pressure, friction=False)
    gauge = pressure - kin.proto.dynamics.case_pressure_pa
    p_pistons = (gauge * kin.proto.motor.piston_area_m2 * st.linkage.s_dot).sum(axis=0)
    p_actuator = bal.actuator_force_n * st.l14_dot
    p_shaft = -bal.shaft_torque_n_m * st.cam_speed  # the load's torque on the cam is -shaft torque
    ke_rate = (dyn.kinetic_energy_j(_adjusting_state(kin, speed, t + h))
               - dyn.kinetic_energy_j(_adjusting_state(kin, speed, t - h))) / (2 * h)
    scale = np.max(np.abs(p_pistons))
    assert np.max(np.abs(ke_rate)) > 1e-3 * scale  # the inertial term is really exercised
    assert np.max(np.abs(p_pistons + p_actuator + p_shaft - ke_rate)) < 1e-5 * scale


def test_quasi_static_mechanism_is_in_global_equilibrium(kin, dyn):
    """Without inertia the external forces on the whole motor sum to zero (1e-9 of the largest)."""
    t = np.linspace(0.0, 0.03, 301)
    st = _adjusting_state(kin, -96 * 2 * np.pi / 60, t)
    pressure = _smooth_pressure(kin, st.cam_angle)
    bal = dyn.solve(st, pressure, friction=False, inertia=False)
    f = bal.joint_forces_n
    rot = np.exp(1j * kin.module_angles)[:, None]
    piston = (pressure - kin.proto.dynamics.case_pressure_pa) * kin.proto.motor.piston_area_m2
    per_module = ((piston + f["F_1_2"] + f["F_1_9"]) * rot).sum(axis=0)
    total = per_module + f["F_1_13"] + f["F_1_14"] + f["F_cam_ground"]
    assert np.max(np.abs(total)) < 1e-9 * np.max(np.abs(piston))


def test_without_inertia_the_force_does_not_depend_on_speed(kin, dyn):
    cam = np.linspace(0, 2 * np.pi, 700)
    forces = []
    for rpm in (40, 148):
        speed = -rpm * 2 * np.pi / 60
        st = kin.solve(cam, 0.121, 0.0, 0.0, speed)
        forces.append(dyn.solve(st, _smooth_pressure(kin, cam), friction=False, inertia=False).actuator_force_n)
    assert np.max(np.abs(forces[0] - forces[1])) < 1e-9 * np.max(np.abs(forces[0]))


def test_friction_lowers_the_torque_a_little_below_ideal(kin, dyn):
    """Over one revolution at 100 %: |computed| ≤ |ideal| and within 5 % of it (paper §3.2)."""
    speed = -96 * 2 * np.pi / 60
    cam = np.linspace(0, -2 * np.pi, 3501)[:-1]
    st = kin.solve(cam, 0.121, 0.0, 0.0, speed)
    bal = dyn.solve(st, _smooth_pressure(kin, cam), friction=True)
    computed = bal.shaft_torque_n_m.mean()
    ideal = bal.ideal_torque_n_m.sum(axis=0).mean()
    assert ideal < 0 and computed < 0  # clockwise motoring: negative torque, as in the paper
    assert abs(computed) <= abs(ideal)
    assert abs(computed) > 0.95 * abs(ideal)
    assert 1 <= bal.friction_iterations < 20


def test_constant_displacement_reports_the_friction_band(kin, dyn):
    """Without DAM motion the force is the mid-point of the band between extending and retracting."""
    cam = np.linspace(0, -2 * np.pi / 7, 200)
    st = kin.solve(cam, 0.121, 0.0, 0.0, -1.0)
    p = _smooth_pressure(kin, cam)
    bal = dyn.solve(st, p)
    assert np.all(bal.actuator_band_n > 0)
    frictionless = dyn.solve(st, p, friction=False).actuator_force_n
    # The DAM's friction is symmetric to first order in mu: the mid-point is near the frictionless force.
    assert np.max(np.abs(bal.actuator_force_n - frictionless)) < 0.2 * np.max(bal.actuator_band_n)


def test_friction_that_does_not_settle_is_a_clear_error(kin, dyn, monkeypatch):
    cam = np.linspace(0, 1, 50)
    st = kin.solve(cam, 0.13, 0.01, 0.0, -1.0)
    monkeypatch.setattr(dyn_module, "FRICTION_MAX_ITERATIONS", 1)
    with pytest.raises(FrictionDidNotConverge, match="did not converge in 1 iterations"):
        dyn.solve(st, _smooth_pressure(kin, cam))


def test_o_ring_friction_grows_with_squeeze():
    forces = [o_ring_friction_n(0.4, 5.5e6, 0.030, 0.030 - 2 * depth, 0.00262) for depth in (0.0024, 0.0022, 0.0020)]
    assert forces[0] < forces[1] < forces[2]
    with pytest.raises(ValueError, match="squeeze"):
        o_ring_friction_n(0.4, 5.5e6, 0.030, 0.020, 0.00262)


def test_holding_force_is_the_virtual_work_of_the_pistons(kin, dyn):
    """Quasi-static, frictionless: F_act = -Σ (p - p_case)·A·∂s/∂l14 at fixed cam angle.

    ∂s/∂l14 by central differences (h = 1 µm: Newton's 1e-13 m noise gives < 1e-6 relative).
    """
    cam = np.linspace(0, -2 * np.pi / 7, 120)
    pressure = _smooth_pressure(kin, cam)
    for l14 in (0.121, 0.135, 0.150):
        force = dyn.solve(kin.solve(cam, l14, 0.0, 0.0, -1.0), pressure, friction=False, inertia=False).actuator_force_n
        h = 1e-6
        ds = (kin.solve(cam, l14 + h).linkage.s - kin.solve(cam, l14 - h).linkage.s) / (2 * h)
        virtual = -((pressure - kin.proto.dynamics.case_pressure_pa) * kin.proto.motor.piston_area_m2 * ds).sum(axis=0)
        assert np.max(np.abs(force - virtual)) < 1e-6 * np.max(np.abs(virtual))


def test_actuator_force_alone_matches_the_whole_solve(kin, dyn):
    """`joints=False` (what a sweep's summary needs) gives the whole solve's actuator force and band
    within the friction iteration's tolerance (1e-6 of the largest joint force, ~0.03 N here; 0.01 N
    asked of a force of kN), and leaves the joint forces NaN exactly where the DAM is still."""
    t = np.linspace(0.0, 0.06, 1201)
    mo = step_motion(t, 0.121, 0.150, settling_time_s=0.03, t_step_s=0.02)
    speed = -96 * 2 * np.pi / 60
    st = kin.solve(speed * t, mo.l14_m, mo.l14_dot_m_s, mo.l14_ddot_m_s2, speed)
    p = _smooth_pressure(kin, st.cam_angle)
    whole, alone = dyn.solve(st, p), dyn.solve(st, p, joints=False)
    assert np.max(np.abs(alone.actuator_force_n - whole.actuator_force_n)) < 0.05
    assert np.max(np.abs(alone.actuator_band_n - whole.actuator_band_n)) < 0.05
    still = st.l14_dot == 0.0
    assert still.any() and (~still).any()
    assert np.all(np.isnan(alone.joint_forces_n["F_9_4"][:, still])) and np.all(np.isfinite(alone.joint_forces_n["F_9_4"][:, ~still]))
    assert np.all(np.isfinite(whole.joint_forces_n["F_9_4"]))
