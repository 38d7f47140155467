"""The rig's substep, compiled: servo circuit → DAM forward dynamics with stick friction and end stops
→ piston travel → cylinder pressures, for n substeps in one call (`plant.rig` holds the physics'
description and the Python side). One call per 1 ms step keeps Python out of the 10 substeps.

State arrays, updated in place: `dam` = (t, cam angle, l14, l̇14, l̈14, friction force, stuck, the
mechanism's required force M·l̈14 + rest without DAM friction),
`servo` = (spool, spool rate, cap and rod pressure), `cyl_p`, `piston_s`, `piston_v` and the
pressure coefficients `coef` per module (travel, speed and coefficients at the current state, as
`plant.dam_dynamics.pistons_at` gives them with the lobes' lift factors).

The DAM's effective mass and velocity terms keep their nominal tables under as-built lobe errors
(lift errors of a few per cent change them by as much, against a load dominated by the pressures).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.cylinder_pressure import pressure_step
from plant.dam_dynamics import pistons_at, row_fraction, velocity_terms
from plant.servo_hydraulics import _actuator_force_n
from plant.servo_hydraulics import _step as servo_step

T, CAM, L14, V, A, FRICTION, STUCK, LOAD = range(8)
DAM_FIELDS = ("t_s", "cam_angle_rad", "l14_m", "l14_dot_m_s", "l14_ddot_m_s2", "friction_force_n", "stuck",
              "load_force_n")
OK, PRESSURE_FAILED = 0, 2


@njit(cache=True)
def advance(n, h, command, dam, servo, cyl_p, piston_s, piston_v, coef,
            ps, pt, gain, wn, zeta, leak, a_cap, a_rod, retracted, stroke, v_cap0, v_rod0, transition_servo,
            grid, period, lobe, module_angles, lift_factor, m_t, ll_t, lw_t, ww_t, p_t, s_t, s_theta_t, area, case_pa,
            seal_n, pin_ratio, stick_speed, lo, hi, locked, omega, rotation, p_high, p_low,
            dead, orifice_gain, in_max, out_max, in_open, in_close, out_open, out_close, ramp, fluid, transition, check):
    """n substeps of h seconds; returns OK or PRESSURE_FAILED (a cylinder step found no root).
    `locked`: the DAM is pinned where it is (no motion; the pin takes the net force)."""
    air, p_ref, oil, poly = fluid
    flows = np.zeros(4)
    phase = np.empty(module_angles.size)
    new_p = np.empty(module_angles.size)
    n_lobes = lift_factor.size
    angle_step = period / m_t.shape[1]
    for _ in range(n):
        l14, v, cam = dam[L14], dam[V], dam[CAM]
        servo_step(servo, command, l14, v, h, 1, flows, ps, pt, gain, wn, zeta, leak, a_cap, a_rod, retracted, stroke,
                   v_cap0, v_rod0, air, p_ref, oil, poly, transition_servo)
        hydraulic = _actuator_force_n(servo[2], servo[3], a_cap, a_rod)
        # The required force without acceleration, at the substep's start (pressures included; the
        # pressure coefficients are those the previous substep left for this state).
        j, fy = row_fraction(grid, l14)
        mass, rest = velocity_terms(m_t, ll_t, lw_t, ww_t, j, fy, cam % period, angle_step, v, omega)
        for m in range(module_angles.size):
            rest += coef[m] * (cyl_p[m] - case_pa)
        net = hydraulic - rest
        limit = seal_n + pin_ratio * abs(rest)
        if locked:
            dam[V], dam[A], dam[FRICTION], dam[STUCK] = 0.0, 0.0, 0.0, 1.0
        elif abs(v) < stick_speed and abs(net) <= limit:
            dam[V], dam[A], dam[FRICTION], dam[STUCK] = 0.0, 0.0, net, 1.0
        else:
            direction = math.copysign(1.0, v if abs(v) >= stick_speed else net)
            dam[FRICTION] = -direction * limit
            dam[A] = (net + dam[FRICTION]) / mass
            v_new = v + dam[A] * h
            if v != 0.0 and v_new * v < 0.0:
                v_new = 0.0  # friction stops the DAM; the next substep decides whether it sticks
            dam[V], dam[STUCK] = v_new, 0.0
        dam[L14] += dam[V] * h
        if dam[L14] < lo or dam[L14] > hi:
            dam[L14] = min(max(dam[L14], lo), hi)
            dam[V], dam[A] = 0.0, 0.0  # inelastic end stop: the stop takes the net force
        dam[LOAD] = mass * dam[A] + rest
        dam[T] += h
        dam[CAM] += omega * h
        pistons_at(dam[L14], dam[V], dam[CAM], omega, grid, lobe, module_angles, lift_factor, s_t, s_theta_t, p_t, area,
                   piston_s, piston_v, coef)
        for m in range(module_angles.size):
            phase[m] = (rotation * n_lobes * (dam[CAM] - module_angles[m])) % (2.0 * math.pi)
        if not pressure_step(cyl_p, piston_s, piston_v, phase, h, area, dead, orifice_gain, in_max, out_max, in_open,
                              in_close, out_open, out_close, ramp, p_high, p_low, fluid, transition, check, new_p):
            return PRESSURE_FAILED
        cyl_p[:] = new_p
    return OK
