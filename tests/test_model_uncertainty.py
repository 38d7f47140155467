"""The model's own uncertainty (`vdlm_hil.model_uncertainty`) against the physics it stands for:
a shut cylinder's pressure per metre of piston travel against the model's own integration of Eq 12;
the actuators' oil-spring stiffness against the servo circuit's chambers; how far shut a cylinder
is, at the limits (both ports closed, a port open); the force transducers' bound against the
estimator's force formula."""

import math

import numpy as np
import pytest

from plant.cylinder_pressure import integrate_pressures, stroke_phase, valve_areas
from plant.servo_hydraulics import ServoCircuit, actuator_force_n, initial_state
from vdlm_hil.model_uncertainty import Transducers, chamber_response, prediction_uncertainty, shut_pressure_per_travel


def test_a_shut_cylinders_pressure_per_travel_is_eq12s(proto):
    """Both ports of cylinder 0 closed (stroke phase 172° → 178°, between the inlet's closing at 170°
    and the outlet's opening at 180°): its piston pushed 1 µm further in over the window raises the
    integrated pressure (Eq 12, the model's BDF2) by beta·A_p/V × 1 µm. Tolerance 1 %: beta changes
    by less than 0.1 % over the 0.1 MPa the micrometre gives; the integration converges far below."""
    cyl = proto.cylinder
    assert math.radians(172) > cyl.inlet_close_rad and math.radians(178) < cyl.outlet_open_rad
    omega = 40 * 2 * math.pi / 60
    t = np.linspace(0.0, math.radians(6) / (proto.motor.n_lobes * omega), 200)
    angle = (math.radians(172) + proto.motor.n_lobes * omega * t) / proto.motor.n_lobes
    s0 = np.full((proto.motor.n_pistons, t.size), 0.006)
    p_start = np.full(proto.motor.n_pistons, 12e6)
    delta = 1e-6

    def end_pressure(extra):
        s = s0.copy()
        s[0] -= extra * t / t[-1]  # s counts from the TDC: less travel is less volume
        s_dot = np.zeros_like(s)
        s_dot[0] = -extra / t[-1]
        return integrate_pressures(proto, t, s, s_dot, angle, 1, cyl.low_pressure_pa + 22e6, cyl.low_pressure_pa,
                                   p_start_pa=p_start).pressure_pa[0, -1]

    rise = end_pressure(delta) - end_pressure(0.0)
    expected = float(shut_pressure_per_travel(proto, 12e6, 0.006)) * delta
    assert rise == pytest.approx(expected, rel=0.01)
    assert 0.05e6 < rise < 0.5e6  # what makes trapped oil matter: a tenth of a MPa per micrometre


def test_the_oil_spring_stiffness_is_the_servo_circuits(proto):
    """The valve centred, the actuators pushed 1 µm out within 0.1 ms: the servo circuit's chambers
    change the hydraulic force by −k × 1 µm against the same step held still (which leaves the
    valve's leakage), k from `chamber_response`. Tolerance 1 %: beta's change over the few kPa and
    the leakage's change with them are far below it."""
    c = ServoCircuit.from_prototype(proto)
    l14, cap, rod, delta, dt = 0.135, 6e6, 4e6, 1e-6, 1e-4

    def force_after(speed):
        state = initial_state(c, cap, rod)
        c.step(state, 0.0, l14 + 0.5 * speed * dt, speed, dt, substeps=20)
        return c.force_n(state[2], state[3])

    k = chamber_response(proto, l14, cap, rod, 5.0).stiffness_n_m
    assert (force_after(0.0) - force_after(delta / dt)) / delta == pytest.approx(float(k), rel=0.01)
    assert 1e7 < k < 1e8  # tens of N per micrometre: the chambers ring at a few ms with the DAM's ~5 kg


def test_a_cylinder_is_shut_only_where_both_ports_are(proto, kin):
    """Along a hold at 100 %: `sealed` is 1 (within 1 %) where the valve plate closes both ports of a
    cylinder and below 2 % where a port is fully open (the port returns the pressure 50 times faster
    than the DAM rings on its oil springs; 1.03 % measured late in the stroke, where the cylinder's
    volume is largest); the pressure's uncertainty from trapped oil is nil where the cylinder is open."""
    from vdlm_hil.compare.model import CompareModel, ModelInputs, smoothing_coefficients

    model = CompareModel(proto, kin)
    t = np.arange(0.0, 0.6, 1e-3)
    omega = -40 * 2 * math.pi / 60  # clockwise, as the rig turns
    dp = np.full(t.size, 22e6)
    pred = model.predict(ModelInputs(t, omega * t, np.full(t.size, proto.motor.l14_full_m), dp))
    mid = 0.5 * (proto.servo.supply_pressure_pa + proto.servo.tank_pressure_pa)
    u = prediction_uncertainty(proto, pred, dp, mid, mid, smoothing_coefficients(1e-3))
    phase = stroke_phase(pred.shaft_angle_rad, proto.motor.n_pistons, proto.motor.n_lobes, -1)
    a_in, a_out = valve_areas(phase, proto.cylinder)
    closed = (a_in == 0) & (a_out == 0)
    open_ = (a_in == proto.cylinder.inlet_area_max_m2) | (a_out == proto.cylinder.outlet_area_max_m2)
    assert closed.any() and open_.any()
    assert np.all(u.sealed[closed] > 0.99) and np.all(u.sealed[open_] < 0.02)
    assert np.all(u.trapped_pa[open_] < 0.01 * np.max(u.trapped_pa))


def test_the_force_transducers_bound_is_the_estimators_worst_case(proto):
    """Each of the four actuator transducers at its datasheet accuracy in the direction that moves the
    force estimate (p_cap·A_cap − p_rod·A_rod, both actuators) the most: the estimate moves by
    `Transducers.force_n`."""
    tr = Transducers.from_prototype(proto)
    d = proto.dynamics
    a_cap, a_rod = d.actuator_cap_area_m2, d.actuator_rod_area_m2
    nominal = 2 * actuator_force_n(5e6, 4e6, a_cap, a_rod)
    worst = 2 * actuator_force_n(5e6 + tr.actuator_pa, 4e6 - tr.actuator_pa, a_cap, a_rod)
    assert d.n_actuators == 2 and worst - nominal == pytest.approx(tr.force_n, rel=1e-12)
