"""Inverse dynamics (kinetostatics) of the motor: Newton–Euler balances of every link (Eqs 15–37).

Per module: piston, coupler (with its roller), rocker, DAM link I, DAM link II and the module's
share of the cam; shared by all modules: the DAM ring and the actuator (barrel + rod). With
prescribed motion the 23 balances per module are linear in the joint forces and nearly block
triangular, so they are eliminated block by block with vectorised arithmetic over (modules, steps):

1. piston + coupler + rocker: moments about B and O give the cylinder's side force N and the cam
   force F_C (2×2), then the coupler and rocker force balances give F_43 and F_94;
2. cam: each roller's force gives the module's shaft torque;
3. DAM links I and II: moments about their ring and ground pins give the link I/II pin force (2×2);
4. ring + actuator: the ring's moment about the motor centre and the actuator's about its ground
   pivot give the actuator's force on the ring (2×2); the rod's axial balance gives the hydraulic
   force; force balances give the ground reactions.

Friction (Eq 39 for pins, Eqs 40–41 for O-rings) depends on the joint forces: fixed-point iteration
from the frictionless solution until no joint force changes by more than `FRICTION_TOLERANCE` of
the largest one. Sign convention: F_a_b is the force body a exerts on body b (complex x + iy in the
module frame, except ring/actuator quantities, in the ground frame = module 0's frame).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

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


def _take(obj, idx):
    """The steps `idx` (last axis) of a state, a dict of arrays or an array; scalars pass through."""
    if isinstance(obj, np.ndarray):
        return obj[..., idx] if obj.ndim else obj
    if isinstance(obj, dict):
        return {k: _take(v, idx) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj):
        return dataclasses.replace(obj, **{f.name: _take(getattr(obj, f.name), idx) for f in dataclasses.fields(obj)})
    return obj


def _cross(a, b):
    """z-component of a × b for complex vectors a, b: Im(conj(a)·b)."""
    return a.real * b.imag - a.imag * b.real


def _solve2(a11, a12, a21, a22, b1, b2):
    """Elementwise 2×2 linear solve by Cramer's rule."""
    det = a11 * a22 - a12 * a21
    return (b1 * a22 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det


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
        self.l12 = ln.l12_m
        self.rotation = np.exp(1j * kin.module_angles)[:, None]

    # ------------------------------------------------------------------ geometry and accelerations
    def _points(self, st: MotorState):
        """Joint and mass-centre positions, velocities and accelerations of every link."""
        kin, d, lk, dam = self.kin, self.d, st.linkage, st.dam
        e3, e4 = np.exp(1j * lk.theta3), np.exp(1j * lk.theta4)
        e5 = e3 * kin.coupler_turn
        o = dam.pivot[None, :]
        b = o + kin.l4 * e4
        w = kin.tdc + lk.s
        c = w + kin.l5 * e5
        g3 = b + d.coupler_cg_wrist_weight * (w - b) + d.coupler_cg_roller_weight * (c - b)
        g4 = o + d.rocker_cg_fraction * (b - o)
        p1 = kin.dam.pivot_1
        g9 = p1 + d.link1_cg_fraction * (o - p1)
        r = self.l12 * np.exp(1j * dam.theta12)[None, :]
        g11 = o + d.link2_cg_fraction * (r - o)
        rate = lambda w_, a_: 1j * a_ - w_**2  # noqa: E731  (iα - ω²) of a rigid link
        w3, a3, w4, a4 = lk.omega3, lk.alpha3, lk.omega4, lk.alpha4
        w9, a9 = dam.omega9[None, :], dam.alpha9[None, :]
        w11, a11 = dam.omega11[None, :], dam.alpha11[None, :]
        w13, a13 = dam.omega13[None, :], dam.alpha13[None, :]
        acc_o = dam.pivot_acc[None, :]
        acc_b = acc_o + rate(w4, a4) * (b - o)
        acc_r = rate(w13, a13) * r
        pts = dict(o=o, b=b, w=w, c=c, g3=g3, g4=g4, p1=p1, g9=g9, r=r, g11=g11,
                   acc_g3=acc_b + rate(w3, a3) * (g3 - b), acc_g4=acc_o + rate(w4, a4) * (g4 - o),
                   acc_g9=rate(w9, a9) * (g9 - p1), acc_g11=acc_r + rate(w11, a11) * (g11 - r))
        # Actuator (ground frame): barrel CG at fixed distance from A, rod CG at fixed distance from Q.
        e14 = np.exp(1j * dam.theta14)
        q = kin.proto.links.l13_m * np.exp(1j * dam.theta13)
        a_pt = kin.dam.actuator_pivot
        lb, lr = d.barrel_cg_from_pivot_m, st.l14 - d.rod_cg_from_joint_m
        pts.update(q=q, a=a_pt, e14=e14, gb=a_pt + lb * e14, gr=a_pt + lr * e14,
                   acc_gb=rate(dam.omega14, dam.alpha14) * lb * e14,
                   acc_gr=(st.l14_ddot - lr * dam.omega14**2 + 1j * (2 * st.l14_dot * dam.omega14 + lr * dam.alpha14)) * e14)
        return pts

    def kinetic_energy_j(self, st: MotorState, inertia: bool = True) -> np.ndarray:
        """Kinetic energy of all moving links [J] per step, from velocities alone (for power checks)."""
        d, lk, dam, m = self.d, st.linkage, st.dam, self.mass
        pts = self._points(st)
        o, b = pts["o"], pts["b"]
        v_o = dam.pivot_vel[None, :]
        v_g4 = v_o + 1j * lk.omega4 * (pts["g4"] - o)
        v_g3 = v_o + 1j * lk.omega4 * (b - o) + 1j * lk.omega3 * (pts["g3"] - b)
        v_g9 = 1j * dam.omega9[None, :] * (pts["g9"] - pts["p1"])
        v_r = 1j * dam.omega13[None, :] * pts["r"]
        v_g11 = v_r + 1j * dam.omega11[None, :] * (pts["g11"] - pts["r"])
        modules = 0.5 * (
            m["m2"] * lk.s_dot**2 + m["m3"] * np.abs(v_g3) ** 2 + m["i3"] * lk.omega3**2
            + m["m4"] * np.abs(v_g4) ** 2 + m["i4"] * lk.omega4**2
            + m["m9"] * np.abs(v_g9) ** 2 + m["i9"] * dam.omega9**2
            + m["m11"] * np.abs(v_g11) ** 2 + m["i11"] * dam.omega11**2
        ).sum(axis=0)
        lr = st.l14 - d.rod_cg_from_joint_m
        v_gb = 1j * dam.omega14 * d.barrel_cg_from_pivot_m
        v_gr = st.l14_dot + 1j * dam.omega14 * lr
        shared = 0.5 * (m["i13"] * dam.omega13**2 + self.m_barrel * np.abs(v_gb) ** 2 + self.m_rod * np.abs(v_gr) ** 2
                        + (self.i_barrel + self.i_rod) * dam.omega14**2)
        return (modules + shared) * (1.0 if inertia else 0.0)

    # ------------------------------------------------------------------ the balances
    def solve(self, st: MotorState, cylinder_pressure_pa, friction: bool = True, inertia: bool = True) -> Balance:
        """Joint forces, actuator force and shaft torque for a kinematic solution and cylinder pressures.

        cylinder_pressure_pa: absolute pressure per module and step, shape (modules, steps); the
        piston's back face sees the case pressure.
        friction/inertia False: the paper's "without friction"/"without inertial forces" variants.
        """
        pressure = np.broadcast_to(np.asarray(cylinder_pressure_pa, dtype=float), st.linkage.s.shape)
        pts = self._points(st)
        if not inertia:
            zero = {k: 0.0 for k in self.mass}
            masses, m_barrel, m_rod, i_act = zero, 0.0, 0.0, 0.0
        else:
            masses, m_barrel, m_rod, i_act = self.mass, self.m_barrel, self.m_rod, self.i_barrel + self.i_rod
        if not friction:
            forces = self._balance(st, pts, pressure, masses, m_barrel, m_rod, i_act, None)
            band = np.zeros_like(st.l14)
            iterations = 0
        else:
            forces, iterations = self._with_friction(st, pts, pressure, masses, m_barrel, m_rod, i_act, np.sign(st.l14_dot))
            band = np.zeros_like(st.l14)
            still = np.flatnonzero(st.l14_dot == 0.0)
            if still.size:
                # The paper's §3.1: without DAM motion, the mid-point of the extending/retracting band.
                sub, sub_pts, sub_p = _take(st, still), _take(pts, still), pressure[:, still]
                ones = np.ones(still.size)
                up, it_up = self._with_friction(sub, sub_pts, sub_p, masses, m_barrel, m_rod, i_act, ones)
                down, it_dn = self._with_friction(sub, sub_pts, sub_p, masses, m_barrel, m_rod, i_act, -ones)
                iterations = max(iterations, it_up, it_dn)
                forces["actuator"][still] = 0.5 * (up["actuator"] + down["actuator"])
                band[still] = 0.5 * np.abs(up["actuator"] - down["actuator"])
        lk = st.linkage
        omega = st.cam_speed[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            gauge = pressure - self.d.case_pressure_pa
            ideal = np.where(omega != 0, gauge * lk.s_dot * self.area_m2 / omega, 0.0)
        joints = {k: v for k, v in forces.items() if k.startswith("F")}
        return Balance(forces["actuator"], band, forces["shaft"], forces["module_torque"], ideal,
                       forces["cam_force"], joints, iterations)

    def _with_friction(self, st, pts, pressure, masses, m_barrel, m_rod, i_act, dam_direction):
        friction = self._zero_friction(st)
        signs = self._friction_signs(st, pts, dam_direction)
        previous, change = None, np.inf
        for iteration in range(1, FRICTION_MAX_ITERATIONS + 1):
            forces = self._balance(st, pts, pressure, masses, m_barrel, m_rod, i_act, friction)
            magnitudes = np.concatenate([np.abs(v).ravel() for k, v in forces.items() if k.startswith("F")])
            if previous is not None:
                change = np.max(np.abs(magnitudes - previous))
                if change <= FRICTION_TOLERANCE * max(np.max(magnitudes), 1.0):
                    return forces, iteration
            previous = magnitudes
            friction = self._friction(forces, signs)
        raise FrictionDidNotConverge(
            f"friction iteration did not converge in {FRICTION_MAX_ITERATIONS} iterations (last change {change:.3g} N)"
        )

    def _zero_friction(self, st):
        z = np.zeros_like(st.linkage.s)
        zs = np.zeros_like(st.l14)
        return dict(t3=z, t4=z, t9=z, t11=z, piston=z, ring=zs, act=zs, seal=zs, main_bearing=zs)

    def _friction_signs(self, st, pts, dam_direction):
        """Directions of every friction term (sgn of the relative speeds, Eqs 39 and 41): they depend on
        the motion only, so they are found once per solve, not in every friction iteration."""
        d, lk, dam = self.d, st.linkage, st.dam
        # Roller spin from rolling without slip on the cam (contact point P = C - r·n, n towards the roller).
        n = lk.cam_normal
        v_c = lk.s_dot + 1j * self.kin.l5 * lk.omega3 * np.exp(1j * lk.theta3) * self.kin.coupler_turn
        contact = pts["c"] - d.roller_radius_m * n
        omega_roller = np.real((v_c - 1j * st.cam_speed[None, :] * contact) / (1j * d.roller_radius_m * n))
        # DAM joints: relative speeds scale with l̇14, so their signs are those of a unit extension
        # times the direction of adjustment (which also holds at instants without DAM motion).
        unit = self.kin.dam.solve(st.l14, np.ones_like(st.l14), 0.0)
        w9, w11, w13, w14 = (dam_direction * getattr(unit, f"omega{k}") for k in (9, 11, 13, 14))
        return dict(
            wrist=np.sign(lk.omega3), b=np.sign(lk.omega3 - lk.omega4), roller=np.sign(lk.omega3 - omega_roller),
            o=np.sign(lk.omega4 - dam.omega9[None, :]), p1=np.sign(w9)[None, :], o911=np.sign(w9 - w11)[None, :],
            r=np.sign(w11 - w13)[None, :], ring=np.sign(w13), q=np.sign(w13 - w14), a=np.sign(w14),
            piston=np.sign(lk.s_dot), seal=dam_direction, cam=np.sign(st.cam_speed),
        )

    def _friction(self, f, sign):
        """Pin friction torques (Eq 39) on each body and seal forces (Eq 41) from the joint forces."""
        d = self.d
        mn, mp = d.mu_needle, d.mu_plain
        pin = lambda mu, force, dia, direction: -mu * np.abs(force) * dia / 2.0 * direction  # noqa: E731
        t_wrist = pin(mn, f["F_3_2"], d.wrist_pin_d_m, sign["wrist"])
        t_b = pin(mn, f["F_4_3"], d.rocker_joint_d_m, sign["b"])
        t_roller = pin(mn, f["cam_force"], d.roller_pin_d_m, sign["roller"])
        t_o = pin(mn, f["F_9_4"], d.rocker_pivot_d_m, sign["o"])
        t_p1 = pin(mp, f["F_1_9"], d.dam_pin_d_m, sign["p1"])
        t_911 = pin(mp, f["F_9_11"], d.dam_pin_d_m, sign["o911"])
        t_r = pin(mp, f["F_13_11"], d.dam_pin_d_m, sign["r"])
        t_ring = pin(mp, f["F_1_13"], d.ring_journal_d_m, sign["ring"])
        t_q = pin(mp, f["F_14_13"], d.dam_pin_d_m, sign["q"])
        t_a = pin(mp, f["F_1_14"], d.dam_pin_d_m, sign["a"])
        # Torques on each body: a joint's torque acts on one body and, reversed, on the other.
        return dict(
            t3=t_wrist + t_b + t_roller,
            t4=-t_b + t_o,
            t9=t_p1 + t_911 - t_o,
            t11=-t_911 + t_r,
            ring=t_ring - t_r.sum(axis=0) + t_q,
            act=t_a - t_q,
            piston=-self.piston_seal_n * sign["piston"],
            seal=self.actuator_seal_n * sign["seal"],
            main_bearing=-mn * np.abs(f["F_cam_ground"]) * d.main_bearing_d_m / 2.0 * sign["cam"],
        )

    def _balance(self, st, pts, pressure, m, m_barrel, m_rod, i_act, fr):
        """One linear solve of all balances for given friction torques (None: frictionless)."""
        lk, dam = st.linkage, st.dam
        if fr is None:
            fr = self._zero_friction(st)
        n = lk.cam_normal
        o, b, w, c, g3, g4 = pts["o"], pts["b"], pts["w"], pts["c"], pts["g3"], pts["g4"]
        ma3, ma4 = m["m3"] * pts["acc_g3"], m["m4"] * pts["acc_g4"]
        # 1. Piston: F_3_2 + p·A + i·N + F_f = m2·s̈  →  F_2_3 = x + i·N.
        x = (pressure - self.d.case_pressure_pa) * self.area_m2 + fr["piston"] - m["m2"] * lk.s_ddot
        dwb, dbo = w - b, b - o
        # Coupler moment about B:  -x·dwb_y + N·dwb_x + F_C·(C-B)×n + T3 = I3·α3 + (G3-B)×m3·a_G3
        j3 = m["i3"] * lk.alpha3 + _cross(g3 - b, ma3) - fr["t3"]
        # Rocker moment about O, with F_3_4 = F_2_3 + F_C·n - m3·a_G3:
        j4 = m["i4"] * lk.alpha4 + _cross(g4 - o, ma4) - fr["t4"]
        normal, cam_force = _solve2(
            dwb.real, _cross(c - b, n), dbo.real, _cross(dbo, n),
            j3 + x * dwb.imag, j4 + x * dbo.imag + _cross(dbo, ma3),
        )
        f23 = x + 1j * normal
        f43 = ma3 - f23 - cam_force * n
        f94 = ma4 + f43
        # 2. Cam: the roller pushes the cam with -F_C·n along the normal through C.
        module_torque = _cross(c, -cam_force * n)
        f_cam_ground = (cam_force * n * self.rotation).sum(axis=0)  # bearing reaction on the cam
        # 3. DAM links II (moment about R) and I (moment about P1) → F_9_11.
        r, p1 = pts["r"], pts["p1"]
        ma9, ma11 = m["m9"] * pts["acc_g9"], m["m11"] * pts["acc_g11"]
        j11 = m["i11"] * dam.alpha11[None, :] + _cross(pts["g11"] - r, ma11) - fr["t11"]
        j9 = m["i9"] * dam.alpha9[None, :] + _cross(pts["g9"] - p1, ma9) - fr["t9"]
        dor, dop = o - r, o - p1
        fx, fy = _solve2(-dor.imag, dor.real, dop.imag, -dop.real, j11, j9 + _cross(dop, f94))
        f9_11 = fx + 1j * fy
        f13_11 = ma11 - f9_11
        f1_9 = ma9 + f94 + f9_11
        # 4. Ring (moment about the centre, CG there) and actuator (moment about A) → F_14_13.
        on_ring = -f13_11 * self.rotation  # links II on the ring, ground frame
        q, a_pt, e14 = pts["q"], pts["a"], pts["e14"]
        ring_rhs = m["i13"] * dam.alpha13 - fr["ring"] - _cross(r, -f13_11).sum(axis=0)
        act_j = (i_act * dam.alpha14 + _cross(pts["gb"] - a_pt, m_barrel * pts["acc_gb"])
                 + _cross(pts["gr"] - a_pt, m_rod * pts["acc_gr"]))
        dqa = q - a_pt
        gx, gy = _solve2(-q.imag, q.real, -dqa.imag, dqa.real, ring_rhs, fr["act"] - act_j)
        f14_13 = gx + 1j * gy
        hydraulic = m_rod * np.real(np.conj(e14) * pts["acc_gr"]) + np.real(np.conj(e14) * f14_13) + fr["seal"]
        f1_14 = m_barrel * pts["acc_gb"] + m_rod * pts["acc_gr"] + f14_13
        f1_13 = -on_ring.sum(axis=0) - f14_13
        return {
            "F_3_2": -f23, "F_4_3": f43, "F_9_4": f94, "F_1_2": 1j * normal, "F_9_11": f9_11,
            "F_13_11": f13_11, "F_1_9": f1_9, "F_14_13": f14_13, "F_1_14": f1_14, "F_1_13": f1_13,
            "F_cam_ground": f_cam_ground, "cam_force": cam_force, "module_torque": module_torque,
            "shaft": module_torque.sum(axis=0) + fr["main_bearing"], "actuator": hydraulic,
        }
