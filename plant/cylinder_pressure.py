"""Cylinder pressure dynamics of the five pistons (paper §2.3, Eqs 12–14).

    dp/dt = beta_eff(p) / V · (Q_in − Q_out − v_p·A_p),   V = V_dead + A_p·s,   v_p = ds/dt   (Eq 12)
    Q_in  = C_d·A_in·sqrt(2/rho)·r(p_high − p),   Q_out = C_d·A_out·sqrt(2/rho)·r(p − p_low)      (Eqs 13–14)

`r` is the signed square root sgn(dp)·sqrt|dp|, regularised near dp = 0 (see `orifice_flow`).
Pressures are absolute. Parameters: `plant.parameters.Cylinder` (the `[cylinder]` section).

Effective bulk modulus after Cho, Lee & Oh (2002), "Estimation technique of air content in automatic
transmission fluid by measuring effective bulk modulus", Int. J. Automotive Technology 3(2), 57–61,
the paper's ref [19]; compared with other low-pressure models by Gholizadeh, Burton & Schoenau,
"Fluid bulk modulus: comparison of low pressure models", Int. J. Fluid Power 13(1), 2012. A unit of
mixture at the reference pressure p0 holds oil of volume 1 − x0, compressed with a constant modulus
K_l, and free air of volume x0, compressed polytropically with index n:

    v(p) = (1 − x0)·exp((p0 − p)/K_l) + x0·(p0/p)^(1/n)
    beta_eff(p) = −v / (dv/dp)
                = K_l · [(1 − x0)·e + x0·(p0/p)^(1/n)] / [(1 − x0)·e + x0·K_l/(n·p)·(p0/p)^(1/n)],
    e = exp((p0 − p)/K_l).

It tends to K_l at high pressure (within 0.3 % at 35 MPa for x0 = 0.5 %) and to n·p as p → 0, where
the air takes up the volume: that is the guard against negative absolute pressure. Air is taken as
undissolved at every pressure, the model's own assumption.

Integration: Eq 12 is very stiff (beta/V·dQ/dp is 1e5–4e6 1/s with a port open). It is
integrated in the equivalent form dPhi/dt = (Q_in − Q_out − v_p·A_p)/V with Phi(p) = −ln v(p)
(the log of the mixture's density; dPhi = dp/beta_eff), by variable-step BDF2 (first step backward
Euler), which is L-stable. Each step solves one scalar equation per cylinder,
Phi(p) − Phi* − c·G(p) = 0, whose left side rises strictly with p and runs from −inf at p → 0+
(Phi → −inf) to +inf: one root, always positive, found by Newton's method kept inside a bracket.
The kernel is compiled with numba; cylinders are independent (diagonal Jacobian).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit, vectorize

from plant.kinematics import MotorKinematics
from plant.parameters import Cylinder, Prototype
from plant.reference_motion import ActuatorMotion

DEFAULT_MAX_STEP_S = 2.0e-5
"""Largest integration step [s]: 31 250 steps per revolution at 96 rpm; pressures within 15 kPa (96 rpm)
and 25 kPa (148 rpm) of a converged solution at 33 MPa, 100 % (tests/test_cylinder_pressure.py)."""
NEWTON_RTOL = 1e-11
"""Newton stops when the pressure update is below this fraction of the pressure."""
NEWTON_MAX_ITERATIONS = 60

Signal = np.ndarray | Callable[[np.ndarray], np.ndarray]


# ---------------------------------------------------------------------------------- fluid properties
@njit(cache=True)
def fluid_state(p, air_fraction, p_ref, oil_modulus, polytropic):
    """Phi(p) = −ln v(p) and its slope 1/beta_eff(p) for the oil–air mixture of Cho et al."""
    liquid = (1.0 - air_fraction) * math.exp((p_ref - p) / oil_modulus)
    gas = air_fraction * (p_ref / p) ** (1.0 / polytropic)
    v = liquid + gas
    compliance = (liquid / oil_modulus + gas / (polytropic * p)) / v
    return -math.log(v), compliance


@vectorize(["float64(float64, float64, float64, float64, float64)"], cache=True)
def _bulk_modulus(p, air_fraction, p_ref, oil_modulus, polytropic):
    return 1.0 / fluid_state(p, air_fraction, p_ref, oil_modulus, polytropic)[1]


def bulk_modulus(pressure_pa, cyl: Cylinder) -> np.ndarray:
    """Effective bulk modulus beta_eff [Pa] at absolute pressure [Pa] (Cho et al., module docstring)."""
    p = np.asarray(pressure_pa, dtype=float)
    if np.any(p <= 0):
        raise ValueError("absolute pressure must be > 0")
    return _bulk_modulus(p, cyl.air_fraction, cyl.reference_pressure_pa, cyl.oil_bulk_modulus_pa, cyl.polytropic_index)


# ---------------------------------------------------------------------------------- orifice flow
@njit(cache=True)
def signed_root(dp, transition):
    """sgn(dp)·sqrt|dp| [Pa^0.5] above `transition`, an odd quintic below it; value and slope."""
    a = abs(dp)
    if a >= transition:
        root = math.sqrt(a)
        return math.copysign(root, dp), 0.5 / root
    x = dp / transition
    x2 = x * x
    root = math.sqrt(transition)
    return root * x * (45.0 - 18.0 * x2 + 5.0 * x2 * x2) / 32.0, (45.0 - 54.0 * x2 + 25.0 * x2 * x2) / (32.0 * root)


@vectorize(["float64(float64, float64)"], cache=True)
def _signed_root_value(dp, transition):
    return signed_root(dp, transition)[0]


def orifice_flow(area_m2, pressure_drop_pa, cyl: Cylinder) -> np.ndarray:
    """Flow [m³/s] through an orifice of `area_m2` under `pressure_drop_pa` (Eqs 13–14, regularised).

    Q = C_d·A·sqrt(2/rho)·r(dp). Above the transition |dp| >= dp_t, r = sgn(dp)·sqrt|dp| exactly;
    below it r = sqrt(dp_t)·x·(45 − 18x² + 5x⁴)/32 with x = dp/dp_t, an odd quintic matching value,
    slope and curvature at |x| = 1 (C², strictly increasing, linear — laminar — at dp → 0), which
    removes the square root's infinite slope at zero pressure drop.
    """
    gain = cyl.discharge_coefficient * np.asarray(area_m2, dtype=float) * math.sqrt(2.0 / cyl.density_kg_m3)
    return gain * _signed_root_value(np.asarray(pressure_drop_pa, dtype=float), cyl.laminar_transition_pa)


# ---------------------------------------------------------------------------------- check valves
def check_valves(cyl: Cylinder) -> tuple[float, float]:
    """(k, cracking pressure) of each cylinder's two check valves, Q = k·r(dp − crack), k = C_d·A·sqrt(2/rho)."""
    return cyl.discharge_coefficient * cyl.check_valve_area_m2 * math.sqrt(2.0 / cyl.density_kg_m3), cyl.check_cracking_pa


def check_valve_flows(pressure_pa, p_high_pa: float, p_low_pa: float, cyl: Cylinder) -> tuple[np.ndarray, np.ndarray]:
    """Flows [m³/s] of the relief check (cylinder → high-pressure port, open above p_high + crack)
    and the make-up check (low-pressure port → cylinder, open below p_low − crack)."""
    p = np.asarray(pressure_pa, dtype=float)
    k, crack = check_valves(cyl)
    area = cyl.check_valve_area_m2
    relief = orifice_flow(area, np.maximum(p - p_high_pa - crack, 0.0), cyl)
    makeup = orifice_flow(area, np.maximum(p_low_pa - crack - p, 0.0), cyl)
    return relief, makeup


def pressure_bounds_pa(p_high_pa: float, p_low_pa: float, max_flow_m3_s: float, cyl: Cylinder) -> tuple[float, float]:
    """The range the check valves keep a cylinder in while at most `max_flow_m3_s` is displaced:
    p_high + crack + the drop that flow needs through the relief check, and p_low − crack − that
    drop, but at least 0 Pa absolute (the oil–air mixture's modulus n·p → 0 there: cavitation)."""
    drop = 0.5 * cyl.density_kg_m3 * (max_flow_m3_s / (cyl.discharge_coefficient * cyl.check_valve_area_m2)) ** 2
    return max(0.0, p_low_pa - cyl.check_cracking_pa - drop), p_high_pa + cyl.check_cracking_pa + drop


# ---------------------------------------------------------------------------------- valve timing
def stroke_phase(shaft_angle_rad, n_pistons: int, n_lobes: int, rotation: int) -> np.ndarray:
    """Stroke phase [rad] of each cylinder, shape (n_pistons, steps): 0 at TDC, pi at BDC, rising in time.

    Module j's lobe phase is psi = mod(n_lobes·(theta_c − 2·pi·j/n_pistons), 2·pi) (TDC at psi = 0 at
    100 %); it rises in time for rotation = +1 (counter-clockwise) and falls for −1 (clockwise, the
    paper's motoring direction), so the stroke phase is mod(rotation·psi, 2·pi).
    """
    local = np.asarray(shaft_angle_rad, dtype=float)[None, :] - 2.0 * np.pi * np.arange(n_pistons)[:, None] / n_pistons
    return np.mod(rotation * n_lobes * local, 2.0 * np.pi)


@njit(cache=True)
def _smooth_step(x):
    """10x³ − 15x⁴ + 6x⁵ on [0, 1], 0 below, 1 above: spool position, velocity, acceleration continuous."""
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 + x * (6.0 * x - 15.0))


@njit(cache=True)
def _open(phase, start, end, ramp):
    """Open fraction of a port whose window runs from `start` to `end` (mod 2·pi) with ramps of width `ramp`."""
    x = (phase - start) % (2.0 * math.pi)
    return min(_smooth_step(x / ramp), _smooth_step((end - start - x) / ramp))


@vectorize(["float64(float64, float64, float64, float64)"], cache=True)
def _open_fraction(phase, start, end, ramp):
    return _open(phase, start, end, ramp)


def valve_areas(stroke_phase_rad, cyl: Cylinder) -> tuple[np.ndarray, np.ndarray]:
    """Inlet and outlet areas [m²] of the spool valve at the given stroke phases.

    Each port: closed dwell, opening ramp, open dwell, closing ramp; the ramps are the 5th-order
    polynomial of `_smooth_step` in stroke phase (area taken proportional to spool travel). The inlet
    is the high-pressure port, open on the power stroke; the outlet the low-pressure port. The valve
    cam is symmetric, so reversing the rotation swaps which physical port is the inlet.
    """
    ramp = cyl.valve_ramp_rad
    a_in = cyl.inlet_area_max_m2 * _open_fraction(stroke_phase_rad, cyl.inlet_open_rad, cyl.inlet_close_rad, ramp)
    a_out = cyl.outlet_area_max_m2 * _open_fraction(stroke_phase_rad, cyl.outlet_open_rad, cyl.outlet_close_rad, ramp)
    return a_in, a_out


# ---------------------------------------------------------------------------------- the integrator
@njit(cache=True)
def _one_sided_root(dp, transition):
    """signed_root for dp > 0, zero (and slope zero) below: a check valve passes flow one way."""
    if dp <= 0.0:
        return 0.0, 0.0
    return signed_root(dp, transition)


@njit(cache=True)
def _solve_step(phi_star, c, volume, piston_flow, k_in, k_out, p_high, p_low, guess, fluid, transition, check):
    """Root p of Phi(p) − phi_star − c·G(p) = 0, G = (Q_in − Q_out − Q_relief + Q_makeup − piston_flow)/V;
    NaN if none found. `check` = (k_check, cracking pressure) of the two check valves."""
    air, p_ref, oil, poly = fluid
    k_check, crack = check
    lo, hi = 0.0, math.inf
    p = guess
    last = math.inf
    for _ in range(NEWTON_MAX_ITERATIONS):
        phi, compliance = fluid_state(p, air, p_ref, oil, poly)
        r_in, d_in = signed_root(p_high - p, transition)
        r_out, d_out = signed_root(p - p_low, transition)
        r_relief, d_relief = _one_sided_root(p - p_high - crack, transition)
        r_makeup, d_makeup = _one_sided_root(p_low - crack - p, transition)
        net = k_in * r_in - k_out * r_out - k_check * (r_relief - r_makeup) - piston_flow
        residual = phi - phi_star - c * net / volume
        slope = compliance + c * (k_in * d_in + k_out * d_out + k_check * (d_relief + d_makeup)) / volume
        step = residual / slope
        if abs(step) <= NEWTON_RTOL * p:
            return p - step
        if residual > 0.0:
            hi = p
        else:
            lo = p
        newton = p - step
        # Newton while it converges; bisect when it leaves the bracket or stalls (it can ping-pong
        # across the kink of the orifice flow at p = p_high or p_low); widen an open bracket.
        if lo < newton < hi and abs(residual) < 0.5 * last:
            p = newton
        else:
            p = 0.5 * (lo + hi) if hi < math.inf else 2.0 * max(lo, p)
        last = abs(residual)
    return math.nan


@njit(cache=True)
def _integrate(t, volume, piston_flow, k_in, k_out, p_high, p_low, p_start, fluid, transition, check, out):
    """Fill out (cylinders, steps) with pressures by variable-step BDF2 in Phi; False if a step failed."""
    air, p_ref, oil, poly = fluid
    n_cyl, n_steps = volume.shape
    for i in range(n_cyl):
        out[i, 0] = p_start[i]
        phi_old = 0.0
        phi = fluid_state(p_start[i], air, p_ref, oil, poly)[0]
        h_old = 0.0
        for k in range(n_steps - 1):
            h = t[k + 1] - t[k]
            if k == 0:
                phi_star, c, guess = phi, h, out[i, 0]
            else:
                w = h / h_old
                a0 = (1.0 + 2.0 * w) / (1.0 + w)
                phi_star = ((1.0 + w) * phi - w * w / (1.0 + w) * phi_old) / a0
                c = h / a0
                guess = max(out[i, k] + w * (out[i, k] - out[i, k - 1]), 0.5 * out[i, k])
            p = _solve_step(
                phi_star, c, volume[i, k + 1], piston_flow[i, k + 1], k_in[i, k + 1], k_out[i, k + 1],
                p_high, p_low, guess, fluid, transition, check,
            )
            if not p > 0.0:
                return False
            out[i, k + 1] = p
            phi_old = phi
            phi = fluid_state(p, air, p_ref, oil, poly)[0]
            h_old = h
    return True


@njit(cache=True)
def pressure_step(p_old, s, s_dot, phase, dt, area, dead, gain, in_max, out_max, in_open, in_close, out_open,
                  out_close, ramp, p_high, p_low, fluid, transition, check, out):
    """One backward-Euler step of Eq 12 for every cylinder into `out`, for callers that own the clock
    (the rig): the state at the step's end (travel, rate, stroke phase), pressures at its start;
    `gain` = C_d·sqrt(2/rho), `check` = (k_check, cracking pressure). False if a cylinder's step found no root."""
    air, p_ref, oil, poly = fluid
    for i in range(p_old.size):
        k_in = gain * in_max * _open(phase[i], in_open, in_close, ramp)
        k_out = gain * out_max * _open(phase[i], out_open, out_close, ramp)
        phi = fluid_state(p_old[i], air, p_ref, oil, poly)[0]
        p = _solve_step(phi, dt, dead + area * s[i], area * s_dot[i], k_in, k_out, p_high, p_low, p_old[i], fluid, transition,
                        check)
        if not p > 0.0:
            return False
        out[i] = p
    return True


# ---------------------------------------------------------------------------------- result
@dataclass(frozen=True)
class CylinderPressures:
    """Pressures and flows of every cylinder on the output time grid; arrays (cylinders, steps), SI units.

    `piston_flow_m3_s` is v_p·A_p (positive while the piston moves away from TDC); `steps` counts the
    integrator's internal steps.
    """

    t_s: np.ndarray
    pressure_pa: np.ndarray
    q_in_m3_s: np.ndarray
    q_out_m3_s: np.ndarray
    q_relief_m3_s: np.ndarray
    q_makeup_m3_s: np.ndarray
    piston_flow_m3_s: np.ndarray
    area_in_m2: np.ndarray
    area_out_m2: np.ndarray
    bulk_modulus_pa: np.ndarray
    volume_m3: np.ndarray
    stroke_phase_rad: np.ndarray
    p_high_pa: float
    p_low_pa: float
    steps: int

    def volume_balance(self) -> tuple[np.ndarray, np.ndarray]:
        """Cumulative ∫(Q_in − Q_out − Q_relief + Q_makeup − v_p·A_p) dt and ∫ V/beta_eff dp [m³] from the start (trapezoid on this grid).

        The two agree when the volume bookkeeping holds: what flows in and is not swept by the piston
        is stored by compressing the fluid.
        """
        net = self.q_in_m3_s - self.q_out_m3_s - self.q_relief_m3_s + self.q_makeup_m3_s - self.piston_flow_m3_s
        inflow = np.cumsum(0.5 * (net[:, 1:] + net[:, :-1]) * np.diff(self.t_s), axis=1)
        compliance = self.volume_m3 / self.bulk_modulus_pa
        stored = np.cumsum(0.5 * (compliance[:, 1:] + compliance[:, :-1]) * np.diff(self.pressure_pa, axis=1), axis=1)
        zero = np.zeros((net.shape[0], 1))
        return np.hstack([zero, inflow]), np.hstack([zero, stored])


# ---------------------------------------------------------------------------------- public functions
def integrate_pressures(
    proto: Prototype,
    t_s: np.ndarray,
    s_m: Signal,
    s_dot_m_s: Signal,
    shaft_angle_rad: Signal,
    rotation: int,
    p_high_pa: float,
    p_low_pa: float,
    p_start_pa: np.ndarray | None = None,
    max_step_s: float = DEFAULT_MAX_STEP_S,
) -> CylinderPressures:
    """Integrate Eq 12 for every cylinder over the time grid `t_s` [s]; results on that grid.

    s_m, s_dot_m_s: piston travel from the 100 % TDC [m] and its rate [m/s], arrays (cylinders, steps)
    on `t_s` or callables t → (cylinders, len(t)); shaft_angle_rad: array (steps,) or callable t → (len(t),),
    counter-clockwise positive. rotation: +1 counter-clockwise, −1 clockwise (sets which port feeds
    the power stroke). Each interval of `t_s` is cut into equal steps no longer than `max_step_s`;
    arrays are interpolated to them (cubic Hermite for s from s and ds/dt; linear for the shaft
    angle), callables are evaluated there. p_start_pa: pressures at t_s[0], by default p_high on the
    power stroke (stroke phase in [0, pi)) and p_low on the return; the start is forgotten once a
    port has been open, within one stroke.
    """
    t = _time_grid(t_s)
    n_cyl = proto.motor.n_pistons
    if rotation not in (-1, 1):
        raise ValueError(f"rotation must be +1 or -1, got {rotation!r}")
    if not 0.0 < p_low_pa < p_high_pa or not math.isfinite(p_high_pa):
        raise ValueError(f"need 0 < p_low_pa < p_high_pa, got p_low_pa={p_low_pa!r}, p_high_pa={p_high_pa!r}")
    if not max_step_s > 0.0:
        raise ValueError(f"max_step_s must be > 0, got {max_step_s!r}")
    fine_t, interval, u, at = _refine(t, max_step_s)
    s, s_dot = _piston_on(fine_t, t, interval, u, s_m, s_dot_m_s, n_cyl)
    angle = shaft_angle_rad(fine_t) if callable(shaft_angle_rad) else np.interp(fine_t, t, _shaft_angle_samples(shaft_angle_rad, t.size))

    cyl = proto.cylinder
    area_p = proto.motor.piston_area_m2
    volume = cyl.dead_volume_m3 + area_p * s
    if not np.all(volume > 0.0):
        raise ValueError("cylinder volume must stay > 0: piston travel below −dead volume / piston area")
    phase = stroke_phase(angle, n_cyl, proto.motor.n_lobes, rotation)
    a_in, a_out = valve_areas(phase, cyl)
    gain = cyl.discharge_coefficient * math.sqrt(2.0 / cyl.density_kg_m3)
    p_start = _start_pressure(p_start_pa, phase[:, 0], p_high_pa, p_low_pa, n_cyl)
    fluid = (cyl.air_fraction, cyl.reference_pressure_pa, cyl.oil_bulk_modulus_pa, cyl.polytropic_index)
    fine_p = np.empty_like(volume)
    ok = _integrate(
        fine_t, volume, area_p * s_dot, gain * a_in, gain * a_out, float(p_high_pa), float(p_low_pa),
        p_start, fluid, cyl.laminar_transition_pa, check_valves(cyl), fine_p,
    )
    if not ok:
        raise RuntimeError("cylinder pressure step did not converge")

    p = fine_p[:, at]
    a_in, a_out = a_in[:, at], a_out[:, at]
    relief, makeup = check_valve_flows(p, p_high_pa, p_low_pa, cyl)
    return CylinderPressures(
        t_s=t,
        pressure_pa=p,
        q_in_m3_s=orifice_flow(a_in, p_high_pa - p, cyl),
        q_out_m3_s=orifice_flow(a_out, p - p_low_pa, cyl),
        q_relief_m3_s=relief,
        q_makeup_m3_s=makeup,
        piston_flow_m3_s=area_p * s_dot[:, at],
        area_in_m2=a_in,
        area_out_m2=a_out,
        bulk_modulus_pa=bulk_modulus(p, cyl),
        volume_m3=volume[:, at],
        stroke_phase_rad=phase[:, at],
        p_high_pa=float(p_high_pa),
        p_low_pa=float(p_low_pa),
        steps=fine_t.size - 1,
    )


def motor_pressures(
    kinematics: MotorKinematics,
    shaft_speed_rad_s: float,
    delta_p_pa: float,
    t_s: np.ndarray,
    motion: ActuatorMotion,
    shaft_angle_start_rad: float = 0.0,
    max_step_s: float = DEFAULT_MAX_STEP_S,
) -> CylinderPressures:
    """Cylinder pressures of the motor turning at a constant `shaft_speed_rad_s` (ccw positive; the
    paper motors clockwise, < 0) with p_high = p_low + `delta_p_pa`, the actuator following `motion`
    (arrays on `t_s`). The kinematics are solved once, on `t_s`.
    """
    if shaft_speed_rad_s == 0.0 or not math.isfinite(shaft_speed_rad_s):
        raise ValueError("shaft_speed_rad_s must be finite and non-zero: the direction of rotation sets the valve timing")
    if not delta_p_pa > 0.0:
        raise ValueError(f"delta_p_pa must be > 0, got {delta_p_pa!r}")
    t = _time_grid(t_s)
    angle = shaft_angle_start_rad + shaft_speed_rad_s * t
    state = kinematics.solve(angle, motion.l14_m, motion.l14_dot_m_s, motion.l14_ddot_m_s2, shaft_speed_rad_s, 0.0)
    proto = kinematics.proto
    p_low = proto.cylinder.low_pressure_pa
    return integrate_pressures(
        proto, t, state.linkage.s, state.linkage.s_dot, angle, int(np.sign(shaft_speed_rad_s)),
        p_low + delta_p_pa, p_low, max_step_s=max_step_s,
    )


# ---------------------------------------------------------------------------------- grid helpers
def _time_grid(t_s) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 2 or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        raise ValueError("t_s must be a 1-D, finite, strictly increasing array of at least 2 times")
    return t


def _refine(t: np.ndarray, max_step: float):
    """Fine grid cutting each interval of t into equal steps <= max_step.

    Returns the fine times, each fine time's interval of t and fraction u in it (the last time: the
    last interval, u = 1), and the fine-grid positions of the points of t.
    """
    dt = np.diff(t)
    cuts = np.maximum(1, np.ceil(dt / max_step * (1.0 - 1e-12))).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(cuts)])
    interval = np.append(np.repeat(np.arange(dt.size), cuts), dt.size - 1)
    u = np.append((np.arange(starts[-1]) - starts[interval[:-1]]) / cuts[interval[:-1]], 1.0)
    return t[interval] + u * dt[interval], interval, u, starts


def _shaft_angle_samples(x, n: int) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"shaft angle must have shape ({n},), got {a.shape}")
    return a


def _piston_on(fine_t, t, interval, u, s_m, s_dot_m_s, n_cyl):
    """Piston travel and velocity on the fine grid: callables evaluated, arrays by cubic Hermite."""
    if callable(s_m) and callable(s_dot_m_s):
        s, s_dot = np.asarray(s_m(fine_t), dtype=float), np.asarray(s_dot_m_s(fine_t), dtype=float)
        expected = (n_cyl, fine_t.size)
    else:
        s, s_dot = np.asarray(s_m, dtype=float), np.asarray(s_dot_m_s, dtype=float)
        expected = (n_cyl, t.size)
    if s.shape != expected or s_dot.shape != expected:
        raise ValueError(f"piston travel and velocity must both be arrays of shape {expected} (or both callables)")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(s_dot))):
        raise ValueError("piston travel and velocity must be finite")
    if callable(s_m):
        return s, s_dot
    return _hermite(s, s_dot, np.diff(t)[interval], interval, u)


def _hermite(y, y_dot, h, interval, u):
    """Cubic Hermite value and derivative inside intervals from end values and slopes."""
    y0, y1 = y[:, interval], y[:, interval + 1]
    m0, m1 = y_dot[:, interval] * h, y_dot[:, interval + 1] * h
    u2, u3 = u * u, u * u * u
    value = (2 * u3 - 3 * u2 + 1) * y0 + (u3 - 2 * u2 + u) * m0 + (3 * u2 - 2 * u3) * y1 + (u3 - u2) * m1
    slope = ((6 * u2 - 6 * u) * (y0 - y1) + (3 * u2 - 4 * u + 1) * m0 + (3 * u2 - 2 * u) * m1) / h
    return value, slope


def _start_pressure(p_start_pa, phase0, p_high, p_low, n_cyl) -> np.ndarray:
    """Given start pressures, checked; or p_high on the power stroke (phase in [0, pi)), p_low elsewhere."""
    if p_start_pa is None:
        return np.where(phase0 < np.pi, p_high, p_low).astype(float)
    p = np.asarray(p_start_pa, dtype=float)
    if p.shape != (n_cyl,) or not np.all(p > 0):
        raise ValueError(f"p_start_pa must be {n_cyl} absolute pressures > 0")
    return p.copy()
