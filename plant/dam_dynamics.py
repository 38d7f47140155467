"""The DAM as one degree of freedom: the actuator force the mechanism needs, from the balances.

With the shaft at constant speed omega (the load HST holds it), the frictionless balances are affine
in the actuator's acceleration and in the cylinder pressures, and quadratic in the velocities:

    F = M(l14, θ)·l̈14 + C_ll(l14, θ)·l̇14² + C_lw(l14, θ)·l̇14·omega + C_ww(l14, θ)·omega²
        + Σ_j P(l14, ψ_j)·(p_j - p_case)

M, C_ll, C_lw, C_ww sum over all modules; by the ring's symmetry they repeat every 2·pi/(pistons ×
lobes) of cam angle θ (the modules' phases only permute), so they are tabulated over one such period.
P = -A_p·∂s/∂l14 is one module's pressure coefficient (virtual work), a function of its lobe phase
ψ_j; the piston travel s and ∂s/∂θ are tabulated beside it, so that the rig gets each piston's
travel and speed without a kinematic solve. The tables come from `InverseDynamics` and
`MotorKinematics` at unit accelerations/velocities; interpolation is bilinear, compiled. The
forward model of the rig solves this for l̈14 (M > 0: an effective mass).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics


@dataclass(frozen=True)
class DamLoad:
    """Effective mass [kg] and the rest of the required force [N] at one or more states."""

    mass_kg: np.ndarray
    rest_n: np.ndarray

    def force_n(self, l14_ddot_m_s2) -> np.ndarray:
        return self.mass_kg * l14_ddot_m_s2 + self.rest_n


class DamLoadMaps:
    """Tabulated coefficients of the DAM's required force (see the module docstring)."""

    def __init__(self, kin: MotorKinematics, n_l14: int = 121, n_angle: int = 64, n_phase: int = 512):
        self.kin = kin
        lo, hi = kin.l14_range_m
        self.l14_grid = np.linspace(lo, hi, n_l14)
        self.period = 2 * math.pi / (kin.n_modules * kin.n_lobes)
        self.area_m2 = kin.proto.motor.piston_area_m2
        self.case_pa = kin.proto.dynamics.case_pressure_pa
        dyn = InverseDynamics(kin)
        angle = np.arange(n_angle) * self.period / n_angle
        l14, cam = (g.ravel() for g in np.meshgrid(self.l14_grid, angle, indexing="ij"))
        still = np.full(kin.n_modules, self.case_pa)[:, None]

        def force(l14_dot, l14_ddot, omega):
            st = kin.solve(cam, l14, l14_dot, l14_ddot, omega)
            return dyn.solve(st, still, friction=False).actuator_force_n.reshape(n_l14, n_angle)

        self.mass = force(0.0, 1.0, 0.0)
        self.c_ll = force(1.0, 0.0, 0.0)
        self.c_ww = force(0.0, 0.0, 1.0)
        self.c_lw = force(1.0, 0.0, 1.0) - self.c_ll - self.c_ww
        if not np.all(self.mass > 0):
            raise ValueError("the DAM's effective mass is not positive everywhere: check the inertia parameters")
        # One module's ∂s/∂l14 over its lobe phase: the piston rate for a unit actuator speed, cam held.
        phase = np.arange(n_phase) * kin.lobe_period / n_phase
        l14p, camp = (g.ravel() for g in np.meshgrid(self.l14_grid, phase, indexing="ij"))
        lk = kin.solve(camp, l14p, 1.0, 0.0, 1.0).linkage
        # With l̇14 = 1 and cam speed 1: ṡ = ∂s/∂l14 + ∂s/∂θ, the second from the unit-cam solve alone.
        cam_rate = kin.solve(camp, l14p, 0.0, 0.0, 1.0).linkage.s_dot[0].reshape(n_l14, n_phase)
        self.pressure_coefficient = -self.area_m2 * (lk.s_dot[0].reshape(n_l14, n_phase) - cam_rate)
        self.piston_s = lk.s[0].reshape(n_l14, n_phase)
        self.piston_s_per_rad = cam_rate

    def load(self, l14_m, l14_dot_m_s, cam_angle_rad, omega_rad_s, cylinder_pressure_pa) -> DamLoad:
        """Effective mass and the remaining required force; pressures (modules, ...) absolute."""
        l14, v, cam, w = (np.array(x) for x in np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (l14_m, l14_dot_m_s, cam_angle_rad, omega_rad_s))))
        n_mod = self.kin.n_modules
        gauge = np.asarray(cylinder_pressure_pa, dtype=float) - self.case_pa
        gauge = np.ascontiguousarray(np.broadcast_to(gauge.reshape(n_mod, -1) if gauge.ndim else gauge, (n_mod, l14.size)))
        mass, rest = np.empty(l14.size), np.empty(l14.size)
        inside = _load_kernel(l14.ravel(), v.ravel(), cam.ravel(), w.ravel(), gauge,
                     self.l14_grid, self.period, self.kin.lobe_period, self.kin.module_angles,
                     self.mass, self.c_ll, self.c_lw, self.c_ww, self.pressure_coefficient, mass, rest)
        if not inside:
            self._out_of_range()
        return DamLoad(mass.reshape(l14.shape), rest.reshape(l14.shape))

    def pistons(self, l14_m: float, l14_dot_m_s: float, cam_angle_rad: float, omega_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Every module's piston travel s [m] and speed ds/dt [m/s] at one state, from the tables."""
        if not self.l14_grid[0] <= l14_m <= self.l14_grid[-1]:
            self._out_of_range()
        n = self.kin.n_modules
        s, s_dot, coef = np.empty(n), np.empty(n), np.empty(n)
        pistons_at(float(l14_m), float(l14_dot_m_s), float(cam_angle_rad), float(omega_rad_s), self.l14_grid,
                   self.kin.lobe_period, self.kin.module_angles, np.ones(self.kin.n_lobes), self.piston_s,
                   self.piston_s_per_rad, self.pressure_coefficient, self.area_m2, s, s_dot, coef)
        return s, s_dot

    def _out_of_range(self):
        g = self.l14_grid
        raise ValueError(f"actuator length outside the modelled range [{g[0]:.4f}, {g[-1]:.4f}] m")


@njit(cache=True)
def row_fraction(grid, l14):
    """Row index and fraction of l14 in the table's grid (clipped to the last interval)."""
    j = min(max(np.searchsorted(grid, l14) - 1, 0), grid.size - 2)
    return j, (l14 - grid[j]) / (grid[j + 1] - grid[j])


@njit(cache=True)
def bilinear(table, j, fy, angle, step):
    """Bilinear interpolation at row j + fy and the periodic column angle/step."""
    x = angle / step
    i0 = int(math.floor(x))
    fx = x - i0
    n = table.shape[1]
    i0 %= n
    i1 = (i0 + 1) % n
    low = table[j, i0] * (1 - fx) + table[j, i1] * fx
    high = table[j + 1, i0] * (1 - fx) + table[j + 1, i1] * fx
    return low * (1 - fy) + high * fy


@njit(cache=True)
def _load_kernel(l14, v, cam, w, gauge, grid, period, lobe, module_angles, m_t, ll_t, lw_t, ww_t, p_t, mass, rest):
    angle_step = period / m_t.shape[1]
    phase_step = lobe / p_t.shape[1]
    for k in range(l14.size):
        if not grid[0] <= l14[k] <= grid[-1]:
            return False
        j, fy = row_fraction(grid, l14[k])
        a = cam[k] % period
        mass[k], r = velocity_terms(m_t, ll_t, lw_t, ww_t, j, fy, a, angle_step, v[k], w[k])
        for m in range(module_angles.size):
            r += bilinear(p_t, j, fy, (cam[k] - module_angles[m]) % lobe, phase_step) * gauge[m, k]
        rest[k] = r
    return True


@njit(cache=True)
def velocity_terms(m_t, ll_t, lw_t, ww_t, j, fy, angle, step, v, w):
    """Effective mass and the velocity part of the required force, C_ll·v² + C_lw·v·w + C_ww·w²."""
    mass = bilinear(m_t, j, fy, angle, step)
    rest = (bilinear(ll_t, j, fy, angle, step) * v * v + bilinear(lw_t, j, fy, angle, step) * v * w
            + bilinear(ww_t, j, fy, angle, step) * w * w)
    return mass, rest


@njit(cache=True)
def _column0(table, j, fy):
    return table[j, 0] * (1.0 - fy) + table[j + 1, 0] * fy


@njit(cache=True)
def pistons_at(l14, v, cam, w, grid, lobe, module_angles, lift_factor, s_t, s_theta_t, p_t, area, s, s_dot, coef):
    """Each module's piston travel s, speed ds/dt and pressure coefficient P at one state.

    `lift_factor` (one per lobe, 1 for the nominal cam) scales each lobe's lift about its value at
    the lobe's start (lobe phase 0, the top dead centre within 4°, so the travel stays continuous
    from lobe to lobe): s' = s0 + f·(s - s0), and with it P and the piston speed.
    """
    j, fy = row_fraction(grid, l14)
    step = lobe / s_t.shape[1]
    n_lobes = lift_factor.size
    for m in range(module_angles.size):
        local = (cam - module_angles[m]) % (2.0 * math.pi)
        f = lift_factor[int(local // lobe) % n_lobes]
        a = local % lobe
        s0 = _column0(s_t, j, fy)
        p = f * bilinear(p_t, j, fy, a, step) + (1.0 - f) * _column0(p_t, j, fy)
        s[m] = s0 + f * (bilinear(s_t, j, fy, a, step) - s0)
        s_dot[m] = f * bilinear(s_theta_t, j, fy, a, step) * w - p / area * v
        coef[m] = p
