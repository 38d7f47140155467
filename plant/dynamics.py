"""Inverse dynamics (kinetostatics) of the motor: Newton–Euler balances of every link (Eqs 15–37).

Per module: piston, coupler (with its roller), rocker, DAM link I, DAM link II and the module's
share of the cam; shared by all modules: the DAM ring and the actuator (barrel + rod). With
prescribed motion the 23 balances per module are linear in the joint forces and nearly block
triangular, so they are eliminated block by block, one time step at a time in compiled code
(`plant.balance_kernel`):

1. piston + coupler + rocker: moments about B and O give the cylinder's side force N and the cam
   force F_C (2×2), then the coupler and rocker force balances give F_43 and F_94;
2. cam: each roller's force gives the module's shaft torque;
3. DAM links I and II: moments about their ring and ground pins give the link I/II pin force (2×2);
4. ring + actuator: the ring's moment about the motor centre and the actuator's about its ground
   pivot give the actuator's force on the ring (2×2); the rod's axial balance gives the hydraulic
   force; force balances give the ground reactions.

Friction (Eq 39 for pins, Eqs 40–41 for O-rings) depends on the joint forces: fixed-point iteration
from the frictionless solution until no joint force of a step changes by more than
`FRICTION_TOLERANCE` of that step's largest one. Sign convention: F_a_b is the force body a exerts on body b (complex x + iy in the
module frame, except ring/actuator quantities, in the ground frame = module 0's frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant import balance_kernel as bk
from plant.kinematics import MotorKinematics, MotorState

FRICTION_TOLERANCE = 1e-6
"""Friction iterations stop when no joint force changes by more than this share of the largest
(~0.03 N at 33 MPa; the actuator force then agrees with a 1e-9 iteration to 1e-4 N, two fewer iterations)."""
FRICTION_MAX_ITERATIONS = 50


class FrictionDidNotConverge(RuntimeError):
    """The friction iteration did not settle: the mechanism is near self-locking or a toggle."""


def o_ring_friction_n(mu_f: float, youngs_pa: float, d1_m: float, d2_m: float, cs_m: float) -> float:
    """Magnitude of an O-ring's friction force, Xia and Durfee (paper Eqs 40–41)."""
    r = cs_m / 2.0
    eps = 1.0 - abs(d1_m - d2_m) / (4.0 * r)
    if not 0.0 < eps < 1.0:
        raise ValueError(f"O-ring squeeze outside (0, 1): eps = {eps:.3f} (d1={d1_m}, d2={d2_m}, cs={cs_m})")
    return math.pi * mu_f * d1_m * cs_m * youngs_pa * eps * math.sqrt(2.0 * eps - eps * eps)


@dataclass(frozen=True)
class Balance:
    """Result of the balances over (modules, steps) or (steps,); forces [N], torques [N·m].

    actuator_force_n: hydraulic force of all actuators together, positive extending (the paper's sign);
    at instants without DAM motion it is the mid-point of the friction band (the paper's §3.1
    convention) and `actuator_band_n` its half-width (zero when moving or frictionless).
    shaft_torque_n_m: torque the linkages deliver to the cam, less main-bearing friction
    (negative when motoring clockwise, as in the paper); ideal_torque_n_m: Eq 38 per module.
    """

    actuator_force_n: np.ndarray
    actuator_band_n: np.ndarray
    shaft_torque_n_m: np.ndarray
    module_torque_n_m: np.ndarray
    ideal_torque_n_m: np.ndarray
    cam_force_n: np.ndarray
    joint_forces_n: dict
    friction_iterations: int


class InverseDynamics:
    """The balances of the prototype; `solve(state, pressure)` for any kinematic solution."""

    def __init__(self, kin: MotorKinematics):
        self.kin = kin
        p = kin.proto
        d, ln, mi = p.dynamics, p.links, p.inertia
        self.d = d
        self.area_m2 = p.motor.piston_area_m2
        self.mass = dict(m2=mi.m2_kg, m3=mi.m3_kg, i3=mi.i3_kgm2, m4=mi.m4_kg, i4=mi.i4_kgm2, m9=mi.m9_kg,
                         i9=mi.i9_kgm2, m11=mi.m11_kg, i11=mi.i11_kgm2, i13=mi.i13_kgm2)
        # Actuator: Table 1's m14, I14 are per actuator; n_actuators move together.
        n = d.n_actuators
        self.m_barrel = n * mi.m14_kg * d.barrel_mass_fraction
        self.m_rod = n * mi.m14_kg * (1.0 - d.barrel_mass_fraction)
        self.i_barrel = n * mi.i14_kgm2 * d.barrel_mass_fraction
        self.i_rod = n * mi.i14_kgm2 * (1.0 - d.barrel_mass_fraction)
        self.piston_seal_n = o_ring_friction_n(d.mu_seal, d.seal_youngs_modulus_pa, d.piston_seal_d1_m,
                                               d.piston_seal_d2_m, d.piston_seal_cs_m)
        per_actuator = o_ring_friction_n(
            d.mu_seal, d.seal_youngs_modulus_pa, d.actuator_bore_d_m, d.actuator_piston_seal_d2_m, d.actuator_seal_cs_m
        ) + o_ring_friction_n(d.mu_seal, d.seal_youngs_modulus_pa, d.actuator_rod_d_m, d.actuator_rod_seal_d2_m,
                              d.actuator_seal_cs_m)
        self.actuator_seal_n = n * per_actuator
        self.rotation = np.exp(1j * kin.module_angles)
        k = np.zeros(bk.CONSTANTS)
        for index, value in (
            (bk.L4, kin.l4), (bk.L5, kin.l5), (bk.L12, ln.l12_m), (bk.L13, ln.l13_m), (bk.AREA, self.area_m2),
            (bk.CASE_PA, d.case_pressure_pa), (bk.CG3_WRIST, d.coupler_cg_wrist_weight),
            (bk.CG3_ROLLER, d.coupler_cg_roller_weight), (bk.CG4, d.rocker_cg_fraction), (bk.CG9, d.link1_cg_fraction),
            (bk.CG11, d.link2_cg_fraction), (bk.BARREL_CG, d.barrel_cg_from_pivot_m), (bk.ROD_CG, d.rod_cg_from_joint_m),
            (bk.ROLLER_R, d.roller_radius_m), (bk.MU_NEEDLE, d.mu_needle), (bk.MU_PLAIN, d.mu_plain),
            (bk.D_WRIST, d.wrist_pin_d_m), (bk.D_ROCKER_JOINT, d.rocker_joint_d_m), (bk.D_ROLLER, d.roller_pin_d_m),
            (bk.D_ROCKER_PIVOT, d.rocker_pivot_d_m), (bk.D_MAIN, d.main_bearing_d_m), (bk.D_DAM, d.dam_pin_d_m),
            (bk.D_RING, d.ring_journal_d_m), (bk.PISTON_SEAL, self.piston_seal_n), (bk.ACTUATOR_SEAL, self.actuator_seal_n),
        ):
            k[index] = value
        self.constants = k
        self.complex_constants = np.array([kin.tdc, kin.coupler_turn, kin.dam.pivot_1, kin.dam.actuator_pivot], dtype=complex)

    # ------------------------------------------------------------------ the compiled kernel's inputs
    def _pack(self, st: MotorState, inertia: bool, friction: bool = False):
        """The kernel's inputs (rows named in `plant.balance_kernel`) for a kinematic solution."""
        kin, lk, dam = self.kin, st.linkage, st.dam
        # The pressure row is the caller's (`solve`); zero for the kinetic energy.
        mod = np.stack([lk.s, lk.s_dot, lk.s_ddot, lk.theta3, lk.omega3, lk.alpha3, lk.theta4, lk.omega4, lk.alpha4,
                        np.zeros_like(lk.s)])
        # DAM joints' angular velocities for a unit extension: the directions of their friction.
        if friction:
            unit = kin.dam.solve(st.l14, np.ones_like(st.l14), 0.0)
            units = [unit.omega9, unit.omega11, unit.omega13, unit.omega14]
        else:
            units = [np.zeros_like(st.l14)] * 4
        step = np.stack([st.l14, st.l14_dot, st.l14_ddot, st.cam_speed, dam.omega9, dam.alpha9, dam.omega11, dam.alpha11,
                         dam.theta12, dam.theta13, dam.omega13, dam.alpha13, dam.theta14, dam.omega14, dam.alpha14, *units])
        pivot = np.stack([dam.pivot, dam.pivot_acc])
        m = self.mass
        masses = ((m["m2"], m["m3"], m["i3"], m["m4"], m["i4"], m["m9"], m["i9"], m["m11"], m["i11"], m["i13"],
                   self.m_barrel, self.m_rod, self.i_barrel + self.i_rod) if inertia else (0.0,) * 13)
        return mod, step, pivot, masses

    def kinetic_energy_j(self, st: MotorState, inertia: bool = True) -> np.ndarray:
        """Kinetic energy of all moving links [J] per step, from velocities alone (for power checks)."""
        mod, step, pivot, masses = self._pack(st, inertia)
        return bk.kinetic_energy(mod, step, self.constants, self.complex_constants, self.rotation, masses,
                                 np.ascontiguousarray(st.dam.pivot_vel, dtype=complex), pivot)

    # ------------------------------------------------------------------ the balances
    def solve(self, st: MotorState, cylinder_pressure_pa, friction: bool = True, inertia: bool = True,
              joints: bool = True) -> Balance:
        """Joint forces, actuator force and shaft torque for a kinematic solution and cylinder pressures.

        cylinder_pressure_pa: absolute pressure per module and step, shape (modules, steps); the
        piston's back face sees the case pressure.
        friction/inertia False: the paper's "without friction"/"without inertial forces" variants.
        joints False: only the actuator force (and band) is wanted; where the DAM is still, the joint
        forces, cam forces and torques are then NaN (one friction iteration of three fewer there).
        Raises FrictionDidNotConverge if a step's friction iteration does not settle.
        """
        lk = st.linkage
        pressure = np.broadcast_to(np.asarray(cylinder_pressure_pa, dtype=float), lk.s.shape)
        mod, step, pivot, masses = self._pack(st, inertia, friction)
        mod[bk.PRESSURE] = pressure
        n_mod, n_steps = lk.s.shape
        out_module = np.empty((bk.MODULE_FORCES, n_mod, n_steps), dtype=complex)
        out_module_real = np.empty((2, n_mod, n_steps))
        out_shared = np.empty((bk.SHARED_FORCES, n_steps), dtype=complex)
        out_shared_real = np.empty((bk.SHARED_REAL, n_steps))
        settled = bk.solve_balances(mod, np.ascontiguousarray(lk.cam_normal, dtype=complex), pivot, step,
                                    self.constants, self.complex_constants, self.rotation, masses, friction, joints,
                                    FRICTION_TOLERANCE, FRICTION_MAX_ITERATIONS, out_module, out_module_real,
                                    out_shared, out_shared_real)
        if not settled:
            raise FrictionDidNotConverge(
                f"friction iteration did not converge in {FRICTION_MAX_ITERATIONS} iterations "
                f"(last change {np.max(out_shared_real[bk.CHANGE]):.3g} N)")
        omega = st.cam_speed[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            gauge = pressure - self.d.case_pressure_pa
            ideal = np.where(omega != 0, gauge * lk.s_dot * self.area_m2 / omega, 0.0)
        joints = dict(zip(("F_3_2", "F_4_3", "F_9_4", "F_1_2", "F_9_11", "F_13_11", "F_1_9"), out_module))
        joints.update(zip(("F_14_13", "F_1_14", "F_1_13", "F_cam_ground"), out_shared))
        shared = out_shared_real
        return Balance(shared[bk.ACTUATOR], shared[bk.BAND], shared[bk.SHAFT], out_module_real[bk.MODULE_TORQUE], ideal,
                       out_module_real[bk.CAM_FORCE], joints,
                       int(np.max(shared[bk.ITERATIONS], initial=0)))
