"""The rig's substep, compiled: servo circuit → DAM forward dynamics with stick friction and end stops
→ piston travel → cylinder pressures, for n substeps in one call (`plant.rig` holds the physics'
description and the Python side). One call per 1 ms step keeps Python out of the 10 substeps.

One state array, updated in place (`state_slices`): the DAM's fields (t, cam angle, l14, l̇14, l̈14,
friction force, stuck, the mechanism's required force M·l̈14 + rest without DAM friction), the
servo's (spool, spool rate, cap and rod pressure), and per module the cylinder pressure, piston
travel and speed and the pressure coefficient (travel, speed and coefficients at the current
state, as `plant.dam_dynamics.pistons_at` gives them with the lobes' lift factors).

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
SERVO_AT = len(DAM_FIELDS)
"""The state array: the DAM's fields, then the servo's four, then per module cylinder pressure,
piston travel, piston speed and pressure coefficient (`state_slices`)."""
OK, PRESSURE_FAILED = 0, 2
# The constants array `k` (one float array: numba checks each argument's type on every call, so a
# few arrays cost less than sixty scalars).
(PS, PT, GAIN, WN, ZETA, LEAK, A_CAP, A_ROD, RETRACTED, STROKE, V_CAP0, V_ROD0, TRANSITION_SERVO,
 PERIOD, LOBE, AREA, CASE_PA, SEAL_N, PIN_RATIO, STICK_SPEED, LO, HI,
 DEAD, ORIFICE_GAIN, IN_MAX, OUT_MAX, IN_OPEN, IN_CLOSE, OUT_OPEN, OUT_CLOSE, RAMP,
 AIR, P_REF, OIL, POLY, TRANSITION, K_CHECK, CRACK) = range(38)
CONSTANTS = 38


def state_slices(n_modules: int) -> dict[str, slice]:
    """Where each part of the state array lies."""
    c = SERVO_AT + 4
    return {"dam": slice(0, SERVO_AT), "servo": slice(SERVO_AT, c), "cylinder_p": slice(c, c + n_modules),
            "piston_s": slice(c + n_modules, c + 2 * n_modules), "piston_v": slice(c + 2 * n_modules, c + 3 * n_modules),
            "coef": slice(c + 3 * n_modules, c + 4 * n_modules)}


@njit(cache=True)
def advance(n, h, command, state, k, grid, module_angles, lift_factor, load_tables, piston_tables, locked, omega,
            rotation, p_high, p_low):
    """n substeps of h seconds; returns OK or PRESSURE_FAILED (a cylinder step found no root).
    `locked`: the DAM is pinned where it is (no motion; the pin takes the net force).
    load_tables: M, C_ll, C_lw, C_ww over (l14, cam angle); piston_tables: P, s, ∂s/∂θ over (l14, lobe phase)."""
    n_mod = module_angles.size
    dam = state[:SERVO_AT]
    servo = state[SERVO_AT:SERVO_AT + 4]
    c = SERVO_AT + 4
    cyl_p, piston_s = state[c:c + n_mod], state[c + n_mod:c + 2 * n_mod]
    piston_v, coef = state[c + 2 * n_mod:c + 3 * n_mod], state[c + 3 * n_mod:c + 4 * n_mod]
    m_t, ll_t, lw_t, ww_t = load_tables[0], load_tables[1], load_tables[2], load_tables[3]
    p_t, s_t, s_theta_t = piston_tables[0], piston_tables[1], piston_tables[2]
    fluid = (k[AIR], k[P_REF], k[OIL], k[POLY])
    check = (k[K_CHECK], k[CRACK])
    period, lobe, area, case_pa = k[PERIOD], k[LOBE], k[AREA], k[CASE_PA]
    seal_n, pin_ratio, stick_speed, lo, hi = k[SEAL_N], k[PIN_RATIO], k[STICK_SPEED], k[LO], k[HI]
    no_flows = np.empty(0)  # the servo's mean flows are not wanted here
    phase = np.empty(n_mod)
    new_p = np.empty(n_mod)
    n_lobes = lift_factor.size
    angle_step = period / m_t.shape[1]
    for _ in range(n):
        l14, v, cam = dam[L14], dam[V], dam[CAM]
        servo_step(servo, command, l14, v, h, 1, no_flows, k[PS], k[PT], k[GAIN], k[WN], k[ZETA], k[LEAK], k[A_CAP],
                   k[A_ROD], k[RETRACTED], k[STROKE], k[V_CAP0], k[V_ROD0], k[AIR], k[P_REF], k[OIL], k[POLY],
                   k[TRANSITION_SERVO])
        hydraulic = _actuator_force_n(servo[2], servo[3], k[A_CAP], k[A_ROD])
        # The required force without acceleration, at the substep's start (pressures included; the
        # pressure coefficients are those the previous substep left for this state).
        j, fy = row_fraction(grid, l14)
        mass, rest = velocity_terms(m_t, ll_t, lw_t, ww_t, j, fy, cam % period, angle_step, v, omega)
        for m in range(n_mod):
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
        for m in range(n_mod):
            phase[m] = (rotation * n_lobes * (dam[CAM] - module_angles[m])) % (2.0 * math.pi)
        if not pressure_step(cyl_p, piston_s, piston_v, phase, h, area, k[DEAD], k[ORIFICE_GAIN], k[IN_MAX], k[OUT_MAX],
                             k[IN_OPEN], k[IN_CLOSE], k[OUT_OPEN], k[OUT_CLOSE], k[RAMP], p_high, p_low, fluid,
                             k[TRANSITION], check, new_p):
            return PRESSURE_FAILED
        cyl_p[:] = new_p
    return OK
