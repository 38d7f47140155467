"""The Newton–Euler balances of `plant.dynamics`, compiled: one time step at a time, all modules and
the shared ring and actuator, with the friction iteration done per step.

Each step's balances are independent of every other step's (prescribed motion), so the fixed-point
iteration of friction runs per step until no joint force of that step changes by more than the
tolerance times the step's largest joint force: the same criterion as over the whole series, at
least as strict. Scalar complex arithmetic per element, no temporaries: the vectorised numpy form
ran 0.24–0.67 M module-steps/s (`bench/bench_dynamics.py`).

Inputs are packed by the caller (`plant.dynamics.InverseDynamics`), rows named by the constants
below; forces and torques follow `plant.dynamics`' sign conventions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Rows of the per-module input `mod` (rows, modules, steps).
S, S_DOT, S_DDOT, TH3, W3, A3, TH4, W4, A4, PRESSURE = range(10)
MODULE_ROWS = 10
# Rows of the per-step input `step` (rows, steps).
(L14, L14_DOT, L14_DDOT, CAM_SPEED, W9, A9, W11, A11, TH12, TH13, W13, A13, TH14, W14, A14,
 UNIT_W9, UNIT_W11, UNIT_W13, UNIT_W14) = range(19)
STEP_ROWS = 19
# Constants `k` (a float array).
(L4, L5, L12, L13, AREA, CASE_PA, M2, M3, I3, M4, I4, M9, I9, M11, I11, I13, M_BARREL, M_ROD, I_ACT,
 CG3_WRIST, CG3_ROLLER, CG4, CG9, CG11, BARREL_CG, ROD_CG, ROLLER_R, MU_NEEDLE, MU_PLAIN, D_WRIST,
 D_ROCKER_JOINT, D_ROLLER, D_ROCKER_PIVOT, D_MAIN, D_DAM, D_RING, PISTON_SEAL, ACTUATOR_SEAL) = range(38)
CONSTANTS = 38
# Complex constants `kc`: the 100 % TDC, e^{i(θ5 − θ3)}, DAM link I's ground pivot, the actuator's ground pivot.
TDC, COUPLER_TURN, PIVOT_1, ACTUATOR_PIVOT = range(4)
# Per-module complex outputs (rows, modules, steps) and real ones.
F_3_2, F_4_3, F_9_4, F_1_2, F_9_11, F_13_11, F_1_9 = range(7)
MODULE_FORCES = 7
CAM_FORCE, MODULE_TORQUE = range(2)
# Shared complex outputs (rows, steps) and real ones.
F_14_13, F_1_14, F_1_13, F_CAM_GROUND = range(4)
SHARED_FORCES = 4
SHAFT, ACTUATOR, BAND, ITERATIONS, CHANGE = range(5)
SHARED_REAL = 5


@njit(cache=True, error_model="numpy")
def _cross(a, b):
    """z-component of a × b for complex a, b."""
    return a.real * b.imag - a.imag * b.real


@njit(cache=True, error_model="numpy")
def _rate(omega, alpha):
    """(iα − ω²) of a rigid link: a point's acceleration relative to another is this times their distance."""
    return complex(-omega * omega, alpha)


@njit(cache=True, error_model="numpy")
def _mag(z):
    """|z| by one square root (the library's hypot guards against overflow, which these forces never near)."""
    return math.sqrt(z.real * z.real + z.imag * z.imag)


@njit(cache=True, error_model="numpy")
def _unit(angle):
    """e^{i·angle}."""
    return complex(math.cos(angle), math.sin(angle))


@njit(cache=True, error_model="numpy")
def _sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, error_model="numpy")
def _geometry(mod, step, k, kc, rotation, j, geo):
    """Joint and mass-centre positions and accelerations of step j into `geo` (complex rows, modules).

    Rows: 0 O, 1 B, 2 W, 3 C, 4 G3, 5 G4, 6 G9, 7 G11, 8 a_G3, 9 a_G4, 10 a_G9, 11 a_G11, 12 e3, 13 n
    (the cam normal is filled by the caller); the shared ring and actuator points are returned.
    """
    tdc, turn, p1 = kc[TDC], kc[COUPLER_TURN], kc[PIVOT_1]
    r = k[L12] * _unit(step[TH12, j])
    acc_r = _rate(step[W13, j], step[A13, j]) * r
    for m in range(rotation.size):
        o = geo[14, m]
        e3 = _unit(mod[TH3, m, j])
        e4 = _unit(mod[TH4, m, j])
        b = o + k[L4] * e4
        w = tdc + mod[S, m, j]
        c = w + k[L5] * e3 * turn
        g3 = b + k[CG3_WRIST] * (w - b) + k[CG3_ROLLER] * (c - b)
        g4 = o + k[CG4] * (b - o)
        g9 = p1 + k[CG9] * (o - p1)
        g11 = o + k[CG11] * (r - o)
        acc_o = geo[15, m]
        rate4 = _rate(mod[W4, m, j], mod[A4, m, j])
        acc_b = acc_o + rate4 * (b - o)
        geo[0, m], geo[1, m], geo[2, m], geo[3, m] = o, b, w, c
        geo[4, m], geo[5, m], geo[6, m], geo[7, m] = g3, g4, g9, g11
        geo[8, m] = acc_b + _rate(mod[W3, m, j], mod[A3, m, j]) * (g3 - b)
        geo[9, m] = acc_o + rate4 * (g4 - o)
        geo[10, m] = _rate(step[W9, j], step[A9, j]) * (g9 - p1)
        geo[11, m] = acc_r + _rate(step[W11, j], step[A11, j]) * (g11 - r)
        geo[12, m] = e3
    return r


@njit(cache=True, error_model="numpy")
def _balance(mod, step, k, kc, rotation, j, geo, r, masses, fr, out_m, out_mr, shared):
    """One linear solve of every balance of step j for the friction terms `fr` (see `_friction`).

    masses: (m2, m3, i3, m4, i4, m9, i9, m11, i11, i13, m_barrel, m_rod, i_act), zeros without inertia.
    Writes per-module forces into out_m (complex rows, modules) and out_mr (cam force, module torque);
    returns (F_14_13, F_1_14, F_1_13, F_cam_ground, shaft torque, actuator force) via `shared`.
    """
    m2, m3, i3, m4, i4, m9, i9, m11, i11, i13, m_barrel, m_rod, i_act = masses
    f_cam_ground = 0j
    torque_sum = 0.0
    ring_moment = 0.0
    on_ring = 0j
    for m in range(rotation.size):
        o, b, w, c = geo[0, m], geo[1, m], geo[2, m], geo[3, m]
        g3, g4 = geo[4, m], geo[5, m]
        n = geo[13, m]
        ma3, ma4 = m3 * geo[8, m], m4 * geo[9, m]
        # 1. Piston: F_3_2 + p·A + i·N + F_f = m2·s̈  →  F_2_3 = x + i·N.
        x = (mod[PRESSURE, m, j] - k[CASE_PA]) * k[AREA] + fr[4, m] - m2 * mod[S_DDOT, m, j]
        dwb, dbo = w - b, b - o
        # Coupler moment about B and rocker moment about O (F_3_4 = F_2_3 + F_C·n − m3·a_G3).
        j3 = i3 * mod[A3, m, j] + _cross(g3 - b, ma3) - fr[0, m]
        j4 = i4 * mod[A4, m, j] + _cross(g4 - o, ma4) - fr[1, m]
        a11, a12, a21, a22 = dwb.real, _cross(c - b, n), dbo.real, _cross(dbo, n)
        b1, b2 = j3 + x * dwb.imag, j4 + x * dbo.imag + _cross(dbo, ma3)
        det = a11 * a22 - a12 * a21
        normal = (b1 * a22 - a12 * b2) / det
        cam_force = (a11 * b2 - a21 * b1) / det
        f23 = complex(x, normal)
        f43 = ma3 - f23 - cam_force * n
        f94 = ma4 + f43
        # 2. Cam: the roller pushes the cam with −F_C·n along the normal through C.
        module_torque = _cross(c, -cam_force * n)
        f_cam_ground += cam_force * n * rotation[m]
        torque_sum += module_torque
        # 3. DAM links II (moment about R) and I (moment about P1) → F_9_11.
        p1, g9, g11 = kc[PIVOT_1], geo[6, m], geo[7, m]
        ma9, ma11 = m9 * geo[10, m], m11 * geo[11, m]
        j11 = i11 * step[A11, j] + _cross(g11 - r, ma11) - fr[3, m]
        j9 = i9 * step[A9, j] + _cross(g9 - p1, ma9) - fr[2, m]
        dor, dop = o - r, o - p1
        a11, a12, a21, a22 = -dor.imag, dor.real, dop.imag, -dop.real
        b1, b2 = j11, j9 + _cross(dop, f94)
        det = a11 * a22 - a12 * a21
        f9_11 = complex((b1 * a22 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det)
        f13_11 = ma11 - f9_11
        ring_moment += _cross(r, -f13_11)
        on_ring += -f13_11 * rotation[m]
        out_m[F_3_2, m], out_m[F_4_3, m], out_m[F_9_4, m], out_m[F_1_2, m] = -f23, f43, f94, complex(0.0, normal)
        out_m[F_9_11, m], out_m[F_13_11, m], out_m[F_1_9, m] = f9_11, f13_11, ma9 + f94 + f9_11
        out_mr[CAM_FORCE, m], out_mr[MODULE_TORQUE, m] = cam_force, module_torque
    # 4. Ring (moment about the centre, its CG there) and actuator (moment about A) → F_14_13.
    l14, l14_dot, l14_ddot = step[L14, j], step[L14_DOT, j], step[L14_DDOT, j]
    w14, a14 = step[W14, j], step[A14, j]
    e14 = _unit(step[TH14, j])
    q = k[L13] * _unit(step[TH13, j])
    a_pt = kc[ACTUATOR_PIVOT]
    lb, lr = k[BARREL_CG], l14 - k[ROD_CG]
    gb, gr = a_pt + lb * e14, a_pt + lr * e14
    acc_gb = _rate(w14, a14) * lb * e14
    acc_gr = complex(l14_ddot - lr * w14 * w14, 2.0 * l14_dot * w14 + lr * a14) * e14
    ring_rhs = i13 * step[A13, j] - fr[5, 0] - ring_moment
    act_j = i_act * a14 + _cross(gb - a_pt, m_barrel * acc_gb) + _cross(gr - a_pt, m_rod * acc_gr)
    dqa = q - a_pt
    a11, a12, a21, a22 = -q.imag, q.real, -dqa.imag, dqa.real
    b1, b2 = ring_rhs, fr[6, 0] - act_j
    det = a11 * a22 - a12 * a21
    f14_13 = complex((b1 * a22 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det)
    e14c = e14.conjugate()
    shared[0] = f14_13
    shared[1] = m_barrel * acc_gb + m_rod * acc_gr + f14_13
    shared[2] = -on_ring - f14_13
    shared[3] = f_cam_ground
    shared[4] = torque_sum + fr[8, 0]
    shared[5] = m_rod * (e14c * acc_gr).real + (e14c * f14_13).real + fr[7, 0]


@njit(cache=True, error_model="numpy")
def _magnitudes(n_mod, out_m, out_mr, shared, mags):
    """|F| of every joint force into `mags` (rows 0–6 the per-module joint forces, 7 the cam force;
    row 8, columns 0–3, the shared ones); returns (largest, change from the previous contents) over
    the joint forces (the cam force, a normal force's magnitude, is not one of them)."""
    largest, change = 1.0, 0.0
    for row in range(MODULE_FORCES):
        for m in range(n_mod):
            v = _mag(out_m[row, m])
            largest = max(largest, v)
            change = max(change, abs(v - mags[row, m]))
            mags[row, m] = v
    for m in range(n_mod):
        mags[MODULE_FORCES, m] = abs(out_mr[CAM_FORCE, m])
    for row in range(SHARED_FORCES):
        v = _mag(shared[row])
        largest = max(largest, v)
        change = max(change, abs(v - mags[MODULE_FORCES + 1, row]))
        mags[MODULE_FORCES + 1, row] = v
    return largest, change


@njit(cache=True, error_model="numpy")
def _friction(k, n_mod, mags, signs, fr):
    """Pin friction torques (Eq 39) on each body and seal forces (Eq 41) from the joint forces' magnitudes.

    fr rows: 0 coupler, 1 rocker, 2 link I, 3 link II, 4 piston seal (per module); 5 ring, 6 actuator,
    7 actuator seals, 8 main bearing (in column 0). mags: see `_magnitudes`; signs rows: see `_signs`.
    """
    mn, mp = k[MU_NEEDLE], k[MU_PLAIN]
    shared = MODULE_FORCES + 1
    ring_pins = 0.0
    for m in range(n_mod):
        t_wrist = -mn * mags[F_3_2, m] * k[D_WRIST] / 2.0 * signs[0, m]
        t_b = -mn * mags[F_4_3, m] * k[D_ROCKER_JOINT] / 2.0 * signs[1, m]
        t_roller = -mn * mags[MODULE_FORCES, m] * k[D_ROLLER] / 2.0 * signs[2, m]
        t_o = -mn * mags[F_9_4, m] * k[D_ROCKER_PIVOT] / 2.0 * signs[3, m]
        t_p1 = -mp * mags[F_1_9, m] * k[D_DAM] / 2.0 * signs[4, m]
        t_911 = -mp * mags[F_9_11, m] * k[D_DAM] / 2.0 * signs[5, m]
        t_r = -mp * mags[F_13_11, m] * k[D_DAM] / 2.0 * signs[6, m]
        # A joint's torque acts on one body and, reversed, on the other.
        fr[0, m] = t_wrist + t_b + t_roller
        fr[1, m] = -t_b + t_o
        fr[2, m] = t_p1 + t_911 - t_o
        fr[3, m] = -t_911 + t_r
        fr[4, m] = -k[PISTON_SEAL] * signs[7, m]
        ring_pins += t_r
    t_ring = -mp * mags[shared, F_1_13] * k[D_RING] / 2.0 * signs[8, 0]
    t_q = -mp * mags[shared, F_14_13] * k[D_DAM] / 2.0 * signs[9, 0]
    t_a = -mp * mags[shared, F_1_14] * k[D_DAM] / 2.0 * signs[10, 0]
    fr[5, 0] = t_ring - ring_pins + t_q
    fr[6, 0] = t_a - t_q
    fr[7, 0] = k[ACTUATOR_SEAL] * signs[11, 0]
    fr[8, 0] = -mn * mags[shared, F_CAM_GROUND] * k[D_MAIN] / 2.0 * signs[12, 0]


@njit(cache=True, error_model="numpy")
def _signs(mod, step, k, kc, j, geo, direction, signs):
    """Directions of every friction term (sgn of the relative speeds, Eqs 39 and 41) at step j.

    The DAM joints' relative speeds scale with l̇14: their signs are those of a unit extension times
    `direction` (which also holds at instants without DAM motion). Rows: 0 wrist, 1 B, 2 roller, 3 O,
    4 P1, 5 O (links I/II), 6 R, 7 piston (per module); 8 ring, 9 Q, 10 A, 11 actuator seals, 12 cam.
    """
    cam_speed = step[CAM_SPEED, j]
    r_roller = k[ROLLER_R]
    w9u, w11u = direction * step[UNIT_W9, j], direction * step[UNIT_W11, j]
    w13u, w14u = direction * step[UNIT_W13, j], direction * step[UNIT_W14, j]
    for m in range(signs.shape[1]):
        w3, w4 = mod[W3, m, j], mod[W4, m, j]
        n = geo[13, m]
        # Roller spin from rolling without slip on the cam (contact point P = C − r·n, n towards the roller).
        v_c = mod[S_DOT, m, j] + 1j * k[L5] * w3 * geo[12, m] * kc[COUPLER_TURN]
        contact = geo[3, m] - r_roller * n
        omega_roller = ((v_c - 1j * cam_speed * contact) / (1j * r_roller * n)).real
        signs[0, m] = _sign(w3)
        signs[1, m] = _sign(w3 - w4)
        signs[2, m] = _sign(w3 - omega_roller)
        signs[3, m] = _sign(w4 - step[W9, j])
        signs[4, m] = _sign(w9u)
        signs[5, m] = _sign(w9u - w11u)
        signs[6, m] = _sign(w11u - w13u)
        signs[7, m] = _sign(mod[S_DOT, m, j])
    signs[8, 0] = _sign(w13u)
    signs[9, 0] = _sign(w13u - w14u)
    signs[10, 0] = _sign(w14u)
    signs[11, 0] = direction
    signs[12, 0] = _sign(cam_speed)


@njit(cache=True, error_model="numpy")
def _iterate(mod, step, k, kc, rotation, j, geo, r, masses, friction, direction, tolerance, max_iterations,
             out_m, out_mr, shared, fr, signs, mags, warm):
    """The balances of step j, with friction by fixed-point iteration. It starts from the friction of
    the joint forces' magnitudes in `mags` (the previous step's solution when `warm`, else none) and
    leaves this step's in it. Returns (balances solved, last change); more than max_iterations when
    it did not settle. (One call site of each kernel: numba compiles a copy per call site.)"""
    fr[:, :] = 0.0
    n_mod = rotation.size
    if friction:
        _signs(mod, step, k, kc, j, geo, direction, signs)
        if warm:
            _friction(k, n_mod, mags, signs, fr)
    iteration = 0
    while True:
        _balance(mod, step, k, kc, rotation, j, geo, r, masses, fr, out_m, out_mr, shared)
        iteration += 1
        if not friction:
            return 0, 0.0
        largest, change = _magnitudes(n_mod, out_m, out_mr, shared, mags)
        if iteration > 1 and change <= tolerance * largest:
            return iteration, change
        if iteration >= max_iterations:
            return max_iterations + 1, change
        _friction(k, n_mod, mags, signs, fr)


@njit(cache=True, error_model="numpy")
def solve_balances(mod, normal, pivot, step, k, kc, rotation, masses, friction, joints, tolerance, max_iterations,
                   out_module, out_module_real, out_shared, out_shared_real):
    """Every step's balances into the outputs (see the row constants); `normal` (modules, steps) the
    cam normals, `pivot` (2, steps) the rocker pivot's position and acceleration.

    With friction, a step without DAM motion (l̇14 = 0) is solved three times: once without DAM
    friction for the joint forces, and extending and retracting for the band, whose mid-point is
    the actuator force (the paper's §3.1) and half-width `BAND`. Without `joints` the first of the
    three is skipped: the joint forces and torques of such a step are then NaN (for callers that want
    the actuator force alone). Returns False if a step's friction did not settle (its `ITERATIONS`
    row then exceeds max_iterations).
    """
    n_mod, n_steps = normal.shape
    geo = np.empty((16, n_mod), dtype=np.complex128)
    out_m = np.empty((MODULE_FORCES, n_mod), dtype=np.complex128)
    out_mr = np.empty((2, n_mod))
    shared = np.empty(6, dtype=np.complex128)
    fr = np.zeros((9, n_mod))
    signs = np.zeros((13, n_mod))
    # The joint forces' magnitudes of the last step solved in each of the three directions: a step's
    # friction starts from its predecessor's (steps a time step apart differ little).
    mags = np.zeros((3, MODULE_FORCES + 2, max(n_mod, SHARED_FORCES)))
    settled = True
    for j in range(n_steps):
        for m in range(n_mod):
            geo[14, m] = pivot[0, j]
            geo[15, m] = pivot[1, j]
            geo[13, m] = normal[m, j]
        r = _geometry(mod, step, k, kc, rotation, j, geo)
        l14_dot = step[L14_DOT, j]
        still = friction and l14_dot == 0.0
        most, worst, up = 0, 0.0, 0.0
        if still and not joints:
            for row in range(MODULE_FORCES):
                for m in range(n_mod):
                    out_module[row, m, j] = complex(math.nan, math.nan)
            for m in range(n_mod):
                out_module_real[CAM_FORCE, m, j] = math.nan
                out_module_real[MODULE_TORQUE, m, j] = math.nan
            for row in range(SHARED_FORCES):
                out_shared[row, j] = complex(math.nan, math.nan)
            out_shared_real[SHAFT, j] = math.nan
        first = 1 if still and not joints else 0
        for solve in range(first, 3 if still else 1):
            # 0: the DAM's own direction (none when still); 1, 2: extending, retracting.
            direction = _sign(l14_dot) if solve == 0 else (1.0 if solve == 1 else -1.0)
            its, change = _iterate(mod, step, k, kc, rotation, j, geo, r, masses, friction, direction, tolerance,
                                   max_iterations, out_m, out_mr, shared, fr, signs, mags[solve], j > 0)
            most, worst = max(most, its), max(worst, change)
            if solve == 0:
                for row in range(MODULE_FORCES):
                    for m in range(n_mod):
                        out_module[row, m, j] = out_m[row, m]
                for m in range(n_mod):
                    out_module_real[CAM_FORCE, m, j] = out_mr[CAM_FORCE, m]
                    out_module_real[MODULE_TORQUE, m, j] = out_mr[MODULE_TORQUE, m]
                for row in range(SHARED_FORCES):
                    out_shared[row, j] = shared[row]
                out_shared_real[SHAFT, j] = shared[4].real
                out_shared_real[ACTUATOR, j] = shared[5].real
                out_shared_real[BAND, j] = 0.0
            elif solve == 1:
                up = shared[5].real
            else:
                # The paper's §3.1: without DAM motion, the mid-point of the extending/retracting band.
                down = shared[5].real
                out_shared_real[ACTUATOR, j] = 0.5 * (up + down)
                out_shared_real[BAND, j] = 0.5 * abs(up - down)
        out_shared_real[ITERATIONS, j] = most
        out_shared_real[CHANGE, j] = worst
        if most > max_iterations:
            settled = False
    return settled


@njit(cache=True, error_model="numpy")
def kinetic_energy(mod, step, k, kc, rotation, masses, pivot_vel, geo_in):
    """Kinetic energy of all moving links [J] per step, from velocities alone (for power checks).

    Uses the mass centres of `_geometry`; `geo_in` (2, steps): the rocker pivot's position and
    acceleration (the latter unused here), `pivot_vel` its velocity.
    """
    m2, m3, i3, m4, i4, m9, i9, m11, i11, i13, m_barrel, m_rod, i_act = masses
    n_mod, n_steps = rotation.size, step.shape[1]
    geo = np.empty((16, n_mod), dtype=np.complex128)
    out = np.empty(n_steps)
    p1 = kc[PIVOT_1]
    for j in range(n_steps):
        for m in range(n_mod):
            geo[14, m] = geo_in[0, j]
            geo[15, m] = geo_in[1, j]
            geo[13, m] = 0j
        r = _geometry(mod, step, k, kc, rotation, j, geo)
        v_o = pivot_vel[j]
        w9, w11, w13, w14 = step[W9, j], step[W11, j], step[W13, j], step[W14, j]
        v_r = 1j * w13 * r
        energy = 0.0
        for m in range(n_mod):
            o, b, g3, g4, g9, g11 = geo[0, m], geo[1, m], geo[4, m], geo[5, m], geo[6, m], geo[7, m]
            w3, w4 = mod[W3, m, j], mod[W4, m, j]
            v_g4 = v_o + 1j * w4 * (g4 - o)
            v_g3 = v_o + 1j * w4 * (b - o) + 1j * w3 * (g3 - b)
            v_g9 = 1j * w9 * (g9 - p1)
            v_g11 = v_r + 1j * w11 * (g11 - r)
            energy += 0.5 * (m2 * mod[S_DOT, m, j] ** 2 + m3 * _mag(v_g3) ** 2 + i3 * w3 * w3 + m4 * _mag(v_g4) ** 2
                             + i4 * w4 * w4 + m9 * _mag(v_g9) ** 2 + i9 * w9 * w9 + m11 * _mag(v_g11) ** 2 + i11 * w11 * w11)
        lr = step[L14, j] - k[ROD_CG]
        v_gb = 1j * w14 * k[BARREL_CG]
        v_gr = complex(step[L14_DOT, j], w14 * lr)
        energy += 0.5 * (i13 * w13 * w13 + m_barrel * _mag(v_gb) ** 2 + m_rod * _mag(v_gr) ** 2 + i_act * w14 * w14)
        out[j] = energy
    return out
