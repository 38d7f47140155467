"""The DAM's servo-hydraulic circuit (paper Fig 6): supply, tank, a 4-way servo valve and the
actuators' cap and rod chambers.

Valve: zero-lapped 4-way spool, normalised opening x in [-1, 1], second-order spool dynamics
    x'' = wn²·(u - x) - 2·zeta·wn·x',   u the command clipped to [-1, 1];
per land Q = K·|x|·r(dp) with K = Q_rated / sqrt(dp_rated / 2) (the rated flow at the rated total
drop, half of it on each land), r the regularised signed root of `plant.cylinder_pressure` (laminar
below its transition), plus laminar leakage C_l·dp on each of the four lands. x > 0 connects
supply → cap and rod → tank (extends), x < 0 supply → rod and cap → tank.
Chambers: dp/dt = beta(p)/V·(Q_net ∓ A·l̇14) with the oil–air bulk modulus of Cho et al. (the
same oil as the motor: `[cylinder]`'s fluid values). Both actuators hang on the ports in parallel
through equal hoses and are modelled as one of twice the area and volume.

Pressures are integrated by backward Euler (a scalar Newton solve per chamber: the chambers are
stiff, beta/V·dQ/dp reaches 1e4–1e5 1/s), the spool by semi-implicit Euler, in substeps of the
caller's step. Compiled with numba: the rig calls this every millisecond.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plant.cylinder_pressure import fluid_state, signed_root
from plant.parameters import Prototype


def actuator_force_n(cap_pressure_pa, rod_pressure_pa, cap_area_m2, rod_area_m2):
    """The force an actuator's chambers give, positive extending: p_cap·A_cap − p_rod·A_rod [N]
    (floats or arrays; the one definition: the rig's kernel compiles this function, the estimator,
    the comparison and `ServoCircuit.force_n` call it)."""
    return cap_pressure_pa * cap_area_m2 - rod_pressure_pa * rod_area_m2


_actuator_force_n = njit(cache=True)(actuator_force_n)
"""The same, compiled for the numba kernels."""

STATE_FIELDS = ("spool", "spool_rate", "cap_pressure_pa", "rod_pressure_pa")
FLOW_FIELDS = ("supply_m3_s", "tank_m3_s", "cap_in_m3_s", "rod_in_m3_s")
NEWTON_RTOL = 1e-12


@dataclass(frozen=True)
class ServoCircuit:
    """Constants of the circuit in SI units, derived once from the parameter file."""

    supply_pa: float
    tank_pa: float
    gain: float
    wn: float
    zeta: float
    leakage: float
    cap_area_m2: float
    rod_area_m2: float
    retracted_l14_m: float
    stroke_m: float
    cap_dead_m3: float
    rod_dead_m3: float
    fluid: tuple
    transition_pa: float

    @classmethod
    def from_prototype(cls, proto: Prototype) -> "ServoCircuit":
        sv, d, cyl = proto.servo, proto.dynamics, proto.cylinder
        n = d.n_actuators
        cap, rod = d.actuator_cap_area_m2, d.actuator_rod_area_m2
        return cls(
            supply_pa=sv.supply_pressure_pa, tank_pa=sv.tank_pressure_pa,
            gain=sv.rated_flow_m3_s / math.sqrt(sv.rated_pressure_drop_pa / 2.0),
            wn=sv.spool_natural_frequency_rad_s, zeta=sv.spool_damping_ratio, leakage=sv.leakage_m3_s_pa,
            cap_area_m2=n * cap, rod_area_m2=n * rod, retracted_l14_m=sv.actuator_retracted_l14_m,
            stroke_m=sv.actuator_stroke_m, cap_dead_m3=n * (sv.cap_dead_volume_m3 + sv.hose_volume_m3),
            rod_dead_m3=n * (sv.rod_dead_volume_m3 + sv.hose_volume_m3),
            fluid=(cyl.air_fraction, cyl.reference_pressure_pa, cyl.oil_bulk_modulus_pa, cyl.polytropic_index),
            transition_pa=cyl.laminar_transition_pa,
        )

    def volumes_m3(self, l14_m: float) -> tuple[float, float]:
        """Cap and rod chamber volumes (hoses included) at an actuator length."""
        x = l14_m - self.retracted_l14_m
        return self.cap_dead_m3 + self.cap_area_m2 * x, self.rod_dead_m3 + self.rod_area_m2 * (self.stroke_m - x)

    def leak_across_pistons(self, state: np.ndarray, l14_m: float, coefficient_m3_s_pa: float, dt_s: float) -> None:
        """Internal leakage cap ↔ rod across the actuators' pistons (a worn seal: laminar, Q = C·(p_cap − p_rod),
        C for all actuators together) over dt_s, on `state` in place. The pressure difference relaxes
        exactly (exponentially, rate C·(beta_cap/V_cap + beta_rod/V_rod)) so that any C is stable at the
        rig's 1 ms step; it is applied after the step's substeps (the leak is slow beside them)."""
        if not coefficient_m3_s_pa > 0:
            return
        v_cap, v_rod = self.volumes_m3(l14_m)
        k_cap = 1.0 / (fluid_state(state[2], *self.fluid)[1] * v_cap)  # beta/V [Pa/m³]
        k_rod = 1.0 / (fluid_state(state[3], *self.fluid)[1] * v_rod)
        k = k_cap + k_rod
        d = state[2] - state[3]
        moved = d * (1.0 - math.exp(-coefficient_m3_s_pa * k * dt_s)) / k  # oil volume cap → rod [m³]
        state[2] -= k_cap * moved
        state[3] += k_rod * moved

    def force_n(self, cap_pressure_pa: float, rod_pressure_pa: float) -> float:
        """Hydraulic force of all actuators, positive extending."""
        return actuator_force_n(cap_pressure_pa, rod_pressure_pa, self.cap_area_m2, self.rod_area_m2)

    def _args(self):
        return (self.supply_pa, self.tank_pa, self.gain, self.wn, self.zeta, self.leakage, self.cap_area_m2,
                self.rod_area_m2, self.retracted_l14_m, self.stroke_m, self.cap_dead_m3, self.rod_dead_m3,
                *self.fluid, self.transition_pa)

    def step(self, state: np.ndarray, command: float, l14_m: float, l14_dot_m_s: float, dt_s: float,
             substeps: int = 10) -> np.ndarray:
        """Advance `state` (spool, spool rate, cap and rod pressure) in place by dt_s with the actuator
        at l14_m moving at l14_dot_m_s; returns the mean flows over the step (supply, tank, into cap,
        into rod) [m³/s]."""
        flows = np.zeros(4)
        _step(state, float(command), float(l14_m), float(l14_dot_m_s), float(dt_s), int(substeps), flows, *self._args())
        return flows

    def flows(self, state: np.ndarray) -> np.ndarray:
        """Instantaneous flows (supply, tank, into cap, into rod) [m³/s] of a state."""
        out = np.zeros(4)
        _valve_flows(state[0], state[2], state[3], self.supply_pa, self.tank_pa, self.gain, self.leakage,
                     self.transition_pa, out)
        return out


@njit(cache=True)
def _lands(x, p, ps, pt, gain, leak, transition, cap):
    """One chamber's two lands at the clipped spool opening x: the flow from supply into it and from
    it to tank, and the slope of their difference in its pressure p (for Newton)."""
    r_in, d_in = signed_root(ps - p, transition)
    r_out, d_out = signed_root(p - pt, transition)
    fill = gain * max(x if cap else -x, 0.0)  # x > 0: supply → cap, rod → tank; x < 0 the other way
    drain = gain * max(-x if cap else x, 0.0)
    return fill * r_in + leak * (ps - p), drain * r_out + leak * (p - pt), -fill * d_in - drain * d_out - 2.0 * leak


@njit(cache=True)
def _valve_flows(x, pa, pb, ps, pt, gain, leak, transition, out):
    """Flows through the valve for spool x: out = (supply, tank, into cap, into rod); returns the
    derivatives of (into cap) w.r.t. pa and of (into rod) w.r.t. pb, for Newton."""
    x = min(max(x, -1.0), 1.0)
    cap_in, cap_out, dcap = _lands(x, pa, ps, pt, gain, leak, transition, True)
    rod_in, rod_out, drod = _lands(x, pb, ps, pt, gain, leak, transition, False)
    out[0] = cap_in + rod_in
    out[1] = cap_out + rod_out
    out[2] = cap_in - cap_out
    out[3] = rod_in - rod_out
    return dcap, drod


@njit(cache=True)
def _chamber(p_old, dt, volume, volume_rate, cap, x, ps, pt, gain, leak, transition, air, p_ref, oil, poly):
    """Backward-Euler pressure of one chamber (`cap` or the rod side): Phi(p) - Phi(p_old) =
    dt·(Q(p) - dV/dt)/V, solved by Newton in p (Phi = -ln v, dPhi = dp/beta, as in the motor's
    cylinders). Each chamber's valve flow depends on its own pressure only."""
    phi_old = fluid_state(p_old, air, p_ref, oil, poly)[0]
    x = min(max(x, -1.0), 1.0)
    p = p_old
    for _ in range(50):
        q_in, q_out, dq = _lands(x, p, ps, pt, gain, leak, transition, cap)
        q = q_in - q_out
        phi, compliance = fluid_state(p, air, p_ref, oil, poly)
        g = phi - phi_old - dt * (q - volume_rate) / volume
        slope = compliance - dt * dq / volume
        step = g / slope
        p_new = p - step
        if p_new <= 0.0:
            p_new = 0.5 * p  # stay in the physical half-line; the air keeps p > 0
        if abs(p_new - p) < NEWTON_RTOL * p:
            return p_new
        p = p_new
    return p


@njit(cache=True)
def _step(state, command, l14, l14_dot, dt, substeps, flows, ps, pt, gain, wn, zeta, leak, a_cap, a_rod,
          retracted, stroke, v_cap0, v_rod0, air, p_ref, oil, poly, transition):
    """Substeps of the spool (semi-implicit Euler) and both chambers (backward Euler); the mean flows
    accumulate into `flows` (4 entries; none, an empty array, to skip them)."""
    h = dt / substeps
    u = min(max(command, -1.0), 1.0)
    scratch = np.zeros(4)
    x_act = l14 - retracted
    v_cap = v_cap0 + a_cap * x_act
    v_rod = v_rod0 + a_rod * (stroke - x_act)
    for _ in range(substeps):
        # Spool: implicit in the rate, exact enough at h << 1/wn.
        rate = (state[1] + h * wn * wn * (u - state[0])) / (1.0 + h * (2.0 * zeta * wn + h * wn * wn))
        state[0] += h * rate
        state[1] = rate
        pa = _chamber(state[2], h, v_cap, a_cap * l14_dot, True, state[0], ps, pt, gain, leak, transition,
                      air, p_ref, oil, poly)
        pb = _chamber(state[3], h, v_rod, -a_rod * l14_dot, False, state[0], ps, pt, gain, leak, transition,
                      air, p_ref, oil, poly)
        state[2], state[3] = pa, pb
        if flows.size:
            _valve_flows(state[0], pa, pb, ps, pt, gain, leak, transition, scratch)
            for i in range(4):
                flows[i] += scratch[i] / substeps


def initial_state(circuit: ServoCircuit, cap_pressure_pa: float | None = None, rod_pressure_pa: float | None = None) -> np.ndarray:
    """Spool centred and at rest; chambers at the given pressures (default: mid-way supply/tank)."""
    mid = 0.5 * (circuit.supply_pa + circuit.tank_pa)
    cap = mid if cap_pressure_pa is None else cap_pressure_pa
    rod = mid if rod_pressure_pa is None else rod_pressure_pa
    return np.array([0.0, 0.0, cap, rod])
