"""Identification of the geometry the paper leaves open, from Table 1 and the paper's results.

Free: θ8, the ring's angle at 100 % (θ12), the top dead centre T, and the three assembly branches.
Targets taken from the paper:
  - 6.000 mm stroke at l14 = 0.150 m (Table 1: 50 % displacement); 12 mm at 0.121 m holds by the
    cam's construction;
  - the holding force at 100 %, 40 rpm: −1859.6 N (§3.1), mean over a revolution, signed as a
    retraction (see `HOLDING_TARGET`);
  - every force of the paper's grid at T_s 25 ms (the speeds and pressures of Fig 11, both
    directions) within its actuator sizing (§3.2): `SIZED_EXTENSION_N`, `SIZED_RETRACTION_N`.
The first two are equalities (the "fitted" rows of `vdlm-hil paper`), the third inequalities.
Kinematic goals without a paper number, the objective: top and bottom dead centre at their lobe
phase at every displacement (the valve cam is fixed to the shaft; also a hard limit,
`PHASE_LIMIT_DEG`), the top dead centre near the 100 % one (small dead volume), every transmission
angle between the end stops at least `TRANSMISSION_BOUND_RAD` from a toggle (and never below
`TRANSMISSION_FLOOR_RAD`), a trapped-oil term (how far the dead centres move per unit l14 where a
step of Eq 7 moves the actuator fastest: the volume a closed valve window traps changes by
A_p·∂s/∂l14·Δl14), and a displacement map not steeper than `HOLD_SLOPE_SCALE_PER_M` at 100 %.

The search scores each candidate with proxies: a frictionless virtual-work holding force,
F = −A_p·Σ (p_j − p_case)·∂s_j/∂l14 with the ports' pressures idealised (p_high on the power stroke),
and the frictionless balances along the grid's T_s 25 ms moves with the same pressures
(`sizing_forces_proxy`). From every start a least-squares stage (targets, goals and the broken
inequalities as residuals) brings it near, then SLSQP minimises the goals with the targets as
constraints. The best result is checked by the full model (`plant.analysis.analyse`: friction,
inertia, the cylinders' pressure dynamics); the proxies' targets are moved by the full model's
differences and the search repeated from there until the full model meets them. Candidates are
evaluated on any `concurrent.futures.Executor` (a process pool or a dask cluster), each task with
one BLAS thread (the cam fit's least squares is 25× slower threaded).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from plant.analysis import MotorModel, analyse, rpm_to_rad_s
from plant.cylinder_pressure import stroke_phase
from plant.dam import DamMechanism, dyad_solve
from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import Prototype
from plant.reference_motion import FASTEST_FRACTION, step_motion

PHASE_SCALE_DEG = 5.0
"""Dead-centre phase shifts (lobe phase) are weighed in units of this: the valve timing has ramps of 15°."""
PHASE_LIMIT_DEG = 9.0
"""Largest dead-centre phase shift allowed (lobe phase): within the 10° by which the inlet closes
before BDC and the 6° by which the outlet closes before TDC plus its 15° ramp (a goal, weighed hard)."""
TRANSMISSION_BOUND_RAD = float(np.deg2rad(30.0))
"""Every joint's angle stays this far from a toggle (0°/180°), the cam's pressure angle below 90° minus it."""
FORCE_SCALE = 0.002
"""The holding force's miss is weighed in units of this fraction of the target (0.2 %)."""
TRAPPED_OIL_SCALE = 0.4
"""Dead-centre slopes ∂s/∂l14 are weighed in units of this; the stroke's mean slope is 6 mm / 29 mm = 0.21,
so the slopes cannot all vanish: the term only prefers the designs whose dead centres move least."""
PHASE_POINTS = 256
"""Samples of one lobe in the search (the dead centres are refined by a parabola)."""


@dataclass(frozen=True)
class HoldingTarget:
    """The paper's holding force (§3.1) and the operating point it is taken at.

    Sign: positive = extension (the paper's Fig 9 convention). The paper prints 1859.6 N without a
    sign; its percentages (+55.8 % at 19 ms, +33.33 % and +47.1 % from 150 to 25 ms) only agree with
    its own 1.86 kN and its 328 mm² / 299 mm² sizing if the 100 % holding force is a retraction
    (../shared/notes/model-identification.md). Δp: the paper does not state Fig 8's; 22 MPa is the
    lower of its two analysis pressures, the one of its abstract, and the one whose +47.1 %
    implies a constant-100 % peak of 1.8–2.5 kN, the level of 1.86 kN (33 MPa's +33.33 % implies
    2.6–3.5 kN).
    """

    force_n: float = -1859.6
    speed_rpm: float = 40.0
    delta_p_pa: float = 22e6


HOLDING_TARGET = HoldingTarget()

GRID_SPEEDS_RPM = (40.0, 96.0, 148.0)
"""Shaft speeds of the paper's grid (§3.2, Fig 11)."""
GRID_PRESSURES_PA = (22e6, 33e6)
"""Pressure differences of the paper's grid."""
SIZING_PRESSURE_PA = 13.79e6
"""The actuators' operating pressure of the paper's sizing (§3.2: 2000 psi)."""
SIZING_SETTLING_TIME_S = 0.025
"""The settling time the paper sizes the actuators for (§3.2)."""
GRID_SETTLING_TIMES_S = (0.019, 0.025, 0.050, 0.075, 0.100, 0.150)
"""Settling times of the paper's grid (Figs 10–11); the sizing holds from `SIZING_SETTLING_TIME_S` up."""
SIZED_SETTLING_TIMES_S = tuple(t for t in GRID_SETTLING_TIMES_S if t >= SIZING_SETTLING_TIME_S)
SIZED_EXTENSION_N = 2 * 328e-6 * SIZING_PRESSURE_PA
"""What the paper's sizing (§3.2) lets the two actuators push: 2 × 328 mm² × 13.79 MPa."""
SIZED_RETRACTION_N = 2 * 299e-6 * SIZING_PRESSURE_PA
"""And pull: 2 × 299 mm² × 13.79 MPa."""


@dataclass(frozen=True)
class TransmissionAngles:
    """Smallest distance from a toggle [rad] of each joint between the end stops (pi/2 is best)."""

    rocker_coupler: float
    link1_link2: float
    link2_ring: float
    ring_actuator: float
    cam_pressure: float

    def worst(self) -> float:
        return min(dataclasses.astuple(self))


def _toggle_margin(angle) -> float:
    """Smallest distance of the angle between two links from 0 or pi."""
    return float(np.min(np.arcsin(np.abs(np.sin(angle)))))


def transmission_angles(kin: MotorKinematics, points: int = 96) -> TransmissionAngles:
    """Transmission angles over one lobe at 11 actuator lengths from end stop to end stop.

    The cam's entry is 90° minus the pressure angle, the angle between the cam normal and the path the
    roller centre takes when the piston moves with the pivot held.
    """
    m = kin.proto.motor
    l14 = np.repeat(np.linspace(m.l14_min_m, m.l14_max_m, 11), points)
    phase = np.tile(np.arange(points) * kin.lobe_period / points, 11)
    st = kin.solve(phase, l14)
    lk, dam = st.linkage, st.dam
    _, omega3 = dyad_solve(kin.l4, np.exp(1j * lk.theta4), kin.l3, np.exp(1j * lk.theta3), np.ones_like(lk.s, dtype=complex))
    path = 1.0 + 1j * kin.l5 * omega3 * np.exp(1j * lk.theta3) * kin.coupler_turn
    cos_pressure = np.abs(np.real(path * np.conj(lk.cam_normal))) / np.abs(path)
    return TransmissionAngles(
        rocker_coupler=_toggle_margin(lk.theta3 - lk.theta4),
        link1_link2=_toggle_margin(dam.theta9 - dam.theta11),
        link2_ring=_toggle_margin(dam.theta11 - dam.theta12),
        ring_actuator=_toggle_margin(dam.theta14 - dam.theta13),
        cam_pressure=float(np.min(np.arcsin(np.clip(cos_pressure, 0.0, 1.0)))),
    )


def with_geometry(proto: Prototype, **changes) -> Prototype:
    """A copy of the prototype with some geometry fields replaced."""
    return dataclasses.replace(proto, geometry=dataclasses.replace(proto.geometry, **changes))


def fastest_l14_m(proto: Prototype) -> tuple[float, float]:
    """Actuator lengths where a step of Eq 7 moves fastest: 100 → 50 % and 50 → 100 %."""
    m = proto.motor
    travel = FASTEST_FRACTION * (m.l14_half_m - m.l14_full_m)
    return m.l14_full_m + travel, m.l14_half_m - travel


@dataclass(frozen=True)
class DesignFigures:
    """What the identification weighs, for one geometry (SI units, angles in degrees)."""

    stroke_half_m: float
    max_phase_shift_deg: float
    tdc_drift_rms_m: float
    worst_transmission_deg: float
    holding_force_proxy_n: float
    """Virtual-work holding force at 100 % [N]; `holding_forces_proxy_n` at 5 lengths from 100 to 50 %."""
    holding_forces_proxy_n: tuple[float, ...]
    tdc_slopes: tuple[float, float]
    bdc_slopes: tuple[float, float]
    extension_proxy_n: float = math.nan
    """`sizing_forces_proxy`: the largest extension and retraction the grid asks at T_s >= 25 ms [N]."""
    retraction_proxy_n: float = math.nan
    stroke_slope_full: float = math.nan
    """∂stroke/∂l14 at 100 % (the displacement map's slope there, times s_max)."""


def design_figures(proto: Prototype, phase_points: int = PHASE_POINTS, table_points=(34, 256),
                   transmission_points: int = 32, target: HoldingTarget = HOLDING_TARGET,
                   sizing: bool = True) -> DesignFigures:
    """Stroke, dead-centre phases and slopes, transmission, the virtual-work holding force and (with
    `sizing`) the proxy of the sizing forces.

    The dead centres' slopes use ∂s/∂l14 at the extreme's phase (an extreme's own slope, since
    ∂s/∂phase = 0 there). Raises ValueError if the linkage cannot be assembled.
    """
    kin = MotorKinematics(proto, table_points=table_points)
    m = proto.motor
    l14 = np.concatenate([np.linspace(m.l14_full_m, m.l14_half_m, 5), fastest_l14_m(proto)])
    phase = np.arange(phase_points) * (kin.lobe_period / phase_points)
    st = kin.solve(np.tile(phase, l14.size), np.repeat(l14, phase_points), 1.0)
    s = st.linkage.s[0].reshape(l14.size, phase_points)
    ds = st.linkage.s_dot[0].reshape(l14.size, phase_points)  # ∂s/∂l14: l14_dot = 1, cam at rest
    i_top, i_bottom = np.argmin(s, axis=1), np.argmax(s, axis=1)
    top, top_at = _refined(s, i_top, -1)
    bottom, bottom_at = _refined(s, i_bottom, +1)
    to_phase = 2 * np.pi / phase_points
    shift = np.rad2deg(np.concatenate([_wrapped(top_at[:5] * to_phase), _wrapped(bottom_at[:5] * to_phase - np.pi)]))
    forces = _virtual_work_n(proto, phase, ds[:5], target.delta_p_pa)
    angles = transmission_angles(kin, points=transmission_points)
    extension, retraction = sizing_forces_proxy(kin) if sizing else (math.nan, math.nan)
    return DesignFigures(
        stroke_half_m=float(bottom[4] - top[4]),
        max_phase_shift_deg=float(np.max(np.abs(shift))),
        tdc_drift_rms_m=float(np.sqrt(np.mean((top[:5] - top[0]) ** 2))),
        worst_transmission_deg=float(np.rad2deg(angles.worst())),
        holding_force_proxy_n=float(forces[0]),
        holding_forces_proxy_n=tuple(float(v) for v in forces),
        tdc_slopes=(float(ds[5, i_top[5]]), float(ds[6, i_top[6]])),
        bdc_slopes=(float(ds[5, i_bottom[5]]), float(ds[6, i_bottom[6]])),
        extension_proxy_n=extension,
        retraction_proxy_n=retraction,
        stroke_slope_full=float(ds[0, i_bottom[0]] - ds[0, i_top[0]]),
    )


def _virtual_work_n(proto: Prototype, cam_angle: np.ndarray, ds_dl14: np.ndarray, delta_p_pa: float) -> np.ndarray:
    """Frictionless mean holding force of all pistons, −n·A_p·mean((p − p_case)·∂s/∂l14), from one
    module's ∂s/∂l14 over one lobe (rows: actuator lengths; every module sees the same lobe), the
    ports' pressures idealised: p_high on the power stroke, p_low on the return, motoring clockwise."""
    m, cyl = proto.motor, proto.cylinder
    phase = stroke_phase(cam_angle, 1, m.n_lobes, -1)[0]
    gauge = np.where(phase < np.pi, cyl.low_pressure_pa + delta_p_pa, cyl.low_pressure_pa) - proto.dynamics.case_pressure_pa
    return -m.n_pistons * m.piston_area_m2 * np.mean(gauge * ds_dl14, axis=-1)


def holding_forces_n(kin: MotorKinematics, l14_m, delta_p_pa: float, phase_points: int = PHASE_POINTS) -> np.ndarray:
    """Frictionless mean holding force [N] at each actuator length (positive = extension), quasi-static."""
    l14 = np.atleast_1d(np.asarray(l14_m, dtype=float))
    cam = np.arange(phase_points) * (kin.lobe_period / phase_points)
    ds = kin.solve(np.tile(cam, l14.size), np.repeat(l14, phase_points), 1.0).linkage.s_dot[0]
    return _virtual_work_n(kin.proto, cam, ds.reshape(l14.size, phase_points), delta_p_pa)


def sizing_forces_proxy(kin: MotorKinematics, dyn: InverseDynamics | None = None,
                        settling_time_s: float = SIZING_SETTLING_TIME_S, envelope_points: tuple[int, int] = (15, 24)
                        ) -> tuple[float, float]:
    """Largest extension and retraction force [N] (both positive) the paper's grid asks of the
    actuators at T_s >= 25 ms, frictionless, with the ports' pressures idealised (p_high on the power
    stroke): the search's estimate of the sizing's forces. Two parts, at every speed and pressure:

    - the 100 → 50 % and 50 → 100 % moves of Eq 7 at `settling_time_s`, the most inertia: each
      starts where `plant.analysis.analyse` starts it (two lobes in, so the force ripple has the
      phase the grid's cases have), sampled every T_s/100 from a fifth of a lobe (one period of the
      ripple) before it to a fifth of a lobe after T_s;
    - the quasi-static envelope the slower moves sweep through: the actuator held at
      `envelope_points[0]` lengths from 100 % to 50 %, over one period of the ripple
      (`envelope_points[1]` cam angles), the shaft turning.
    All of it is solved as one series (the balances of each step are independent).
    """
    proto = kin.proto
    dyn = dyn or InverseDynamics(kin)
    m, cyl = proto.motor, proto.cylinder
    dt = settling_time_s / 100
    period = 2 * np.pi / (m.n_pistons * m.n_lobes)
    held_l14, held_cam = (g.ravel() for g in np.meshgrid(np.linspace(m.l14_full_m, m.l14_half_m, envelope_points[0]),
                                                          np.arange(envelope_points[1]) * period / envelope_points[1]))
    parts = []
    for speed in GRID_SPEEDS_RPM:
        omega = rpm_to_rad_s(speed)
        lobe_s = kin.lobe_period / abs(omega)
        t_step = 2 * lobe_s
        t = t_step + dt * np.arange(-math.ceil(lobe_s / 5 / dt), math.ceil((settling_time_s + lobe_s / 5) / dt) + 1)
        for start, end in ((m.l14_full_m, m.l14_half_m), (m.l14_half_m, m.l14_full_m)):
            motion = step_motion(t, start, end, settling_time_s, t_step, proto.cam.tolerance_fraction)
            parts.append((omega * t, motion.l14_m, motion.l14_dot_m_s, motion.l14_ddot_m_s2, np.full(t.size, omega)))
        still = np.zeros(held_l14.size)
        parts.append((held_cam, held_l14, still, still, np.full(held_l14.size, omega)))
    cam, l14, l14_dot, l14_ddot, omega = (np.concatenate(column) for column in zip(*parts))
    st = kin.solve(cam, l14, l14_dot, l14_ddot, omega)
    high = stroke_phase(cam, m.n_pistons, m.n_lobes, -1) < np.pi
    extension = retraction = -math.inf
    for dp in GRID_PRESSURES_PA:
        f = dyn.solve(st, np.where(high, cyl.low_pressure_pa + dp, cyl.low_pressure_pa), friction=False).actuator_force_n
        extension, retraction = max(extension, float(f.max())), max(retraction, float(-f.min()))
    return extension, retraction


def _refined(samples: np.ndarray, i: np.ndarray, sign: int) -> tuple[np.ndarray, np.ndarray]:
    """Extreme of periodic rows at sample i refined by a parabola: (value, fractional index)."""
    n = samples.shape[1]
    rows = np.arange(samples.shape[0])
    ym, y0, yp = (sign * samples[rows, (i + k) % n] for k in (-1, 0, 1))
    denom = ym - 2 * y0 + yp
    shift = np.where(denom != 0, 0.5 * (ym - yp) / np.where(denom != 0, denom, 1), 0.0)
    return sign * (y0 - 0.25 * (ym - yp) * shift), i + shift


def actuator_force_limits_n(proto: Prototype) -> tuple[float, float]:
    """Largest retraction (negative) and extension force the rig's actuators give at full valve
    opening with the chambers at supply and tank pressure (paper §2.7: 10.34 MPa supply)."""
    d, sv = proto.dynamics, proto.servo
    cap, rod = d.actuator_cap_area_m2, d.actuator_rod_area_m2
    extend = d.n_actuators * (sv.supply_pressure_pa * cap - sv.tank_pressure_pa * rod)
    retract = d.n_actuators * (sv.supply_pressure_pa * rod - sv.tank_pressure_pa * cap)
    return -retract, extend


def _wrapped(angle):
    """Angle folded into [-pi, pi)."""
    return np.mod(angle + np.pi, 2 * np.pi) - np.pi


FAILED = 1e3
"""Residual of each entry for a geometry that cannot be assembled."""
HALF_FORCE_SCALE_N = 100.0
"""The optional 50 % holding-force target's miss is weighed in units of this (0.1 kN)."""
SIZING_MARGIN = 0.02
"""The search keeps its sizing forces this share inside the paper's bounds (the full model's forces
differ from the proxy's by a few per cent between the geometries it corrects at)."""
SIZING_SCALE_N = 100.0
"""A sizing force beyond its bound is weighed in units of this in the least-squares stage."""
HOLD_SLOPE_SCALE_PER_M = 10.0
"""The displacement map's slope at 100 % beyond this [1/m] (10 = 1 % of displacement per mm of l14)
is weighed in units of it. The paper held 100 % within ±0.2 % (§4), reading the actuator with a Hall
sensor of 0.025 mm resolution (§2.7): with a steeper map the sensor's own steps and noise (and the
oil springs' give under the load's ripple) approach that band. A goal, not a constraint: with the
sizing's bounds no geometry found meets even 1.5 %/mm and the stroke at 50 % together."""
TRANSMISSION_FLOOR_RAD = float(np.deg2rad(10.0))
"""No joint closer to a toggle than this, whatever the forces ask: a hard constraint (the goal is
`TRANSMISSION_BOUND_RAD`; nearer a toggle the friction iteration and the real linkage lock up)."""


@dataclass(frozen=True)
class SearchTargets:
    """What the search's proxies must meet: the 100 % holding force and the sizing's two bounds, each
    moved by the full model's difference from its proxy at the last geometry checked by the full model."""

    holding_n: float = HOLDING_TARGET.force_n
    extension_n: float = SIZED_EXTENSION_N * (1.0 - SIZING_MARGIN)
    retraction_n: float = SIZED_RETRACTION_N * (1.0 - SIZING_MARGIN)
    half_force_n: float | None = None
    """An optional extra target, the virtual-work holding force at 50 % (not a paper number)."""

    def corrected(self, offsets: "ModelOffsets") -> "SearchTargets":
        return dataclasses.replace(
            self, holding_n=HOLDING_TARGET.force_n - offsets.holding_n,
            extension_n=SIZED_EXTENSION_N * (1.0 - SIZING_MARGIN) - offsets.extension_n,
            retraction_n=SIZED_RETRACTION_N * (1.0 - SIZING_MARGIN) - offsets.retraction_n)


@dataclass(frozen=True)
class ModelOffsets:
    """Full model minus proxy at one geometry [N]: 100 % holding force, largest extension and retraction."""

    holding_n: float = 0.0
    extension_n: float = 0.0
    retraction_n: float = 0.0


def kinematic_residuals(f: DesignFigures, stroke_max_m: float) -> np.ndarray:
    """The kinematic goals' misses (dimensionless; their squares sum to the search's objective)."""
    shortfall = max(0.0, np.rad2deg(TRANSMISSION_BOUND_RAD) + 2.0 - f.worst_transmission_deg)
    steep = max(0.0, abs(f.stroke_slope_full) / stroke_max_m - HOLD_SLOPE_SCALE_PER_M) / HOLD_SLOPE_SCALE_PER_M
    return np.array([
        f.max_phase_shift_deg / PHASE_SCALE_DEG,
        np.sqrt(0.1) * f.tdc_drift_rms_m * 1e3,                      # 3.2 mm rms of TDC drift = 1
        np.hypot(np.hypot(*f.tdc_slopes), np.hypot(*f.bdc_slopes)) / TRAPPED_OIL_SCALE,
        shortfall,                                                   # 1° below bound + 2° margin = 1
        steep,                                                       # 1 %/mm beyond 1 %/mm = 1
    ])


def equality_residuals(f: DesignFigures, proto: Prototype, targets: SearchTargets) -> np.ndarray:
    """The fitted targets' misses: 0.1 mm of stroke at 50 % = 1, 0.2 % of the 100 % force = 1 (and the
    optional 50 % force, 0.1 kN = 1)."""
    out = [10.0 * (f.stroke_half_m - proto.motor.stroke_max_m / 2) * 1e3,
           (f.holding_force_proxy_n - targets.holding_n) / (FORCE_SCALE * abs(HOLDING_TARGET.force_n))]
    if targets.half_force_n is not None:
        out.append((f.holding_forces_proxy_n[-1] - targets.half_force_n) / HALF_FORCE_SCALE_N)
    return np.array(out)


def inequality_margins(f: DesignFigures, targets: SearchTargets) -> np.ndarray:
    """What must stay >= 0: the sizing forces' room below their bounds [kN] (none without the
    proxy), the worst transmission angle's above the floor [10°] and the dead centres' phase shift
    below its limit [°]."""
    sizing = [] if math.isnan(f.extension_proxy_n) else [(targets.extension_n - f.extension_proxy_n) / 1e3,
                                                          (targets.retraction_n - f.retraction_proxy_n) / 1e3]
    return np.array(sizing + [(f.worst_transmission_deg - np.rad2deg(TRANSMISSION_FLOOR_RAD)) / 10.0,
                              PHASE_LIMIT_DEG - f.max_phase_shift_deg])


def _residual_size(targets: SearchTargets, sizing: bool) -> int:
    return 9 + 2 * sizing + (targets.half_force_n is not None)


def _residual_vector(f: DesignFigures, proto: Prototype, targets: SearchTargets) -> np.ndarray:
    """The least-squares stage's vector: fitted targets, kinematic goals, and the inequalities as
    penalties where they are broken (sizing: 0.1 kN beyond = 1; the floor: 1° below = 1; the phase
    limit: 0.1° beyond = 1)."""
    margins = inequality_margins(f, targets)
    weights = np.array([1e3 / SIZING_SCALE_N] * (margins.size - 2) + [10.0, 10.0])
    return np.concatenate([equality_residuals(f, proto, targets), kinematic_residuals(f, proto.motor.stroke_max_m),
                           np.minimum(margins, 0.0) * weights])


def _geometry_from(proto: Prototype, x, branches) -> Prototype:
    """Search variables → geometry: θ8, θ12 − θ8, and the 100 % top dead centre in polar form about
    the 100 % rocker pivot (so the rocker and coupler can always reach it)."""
    theta8, delta12, tdc_radius, tdc_angle = map(float, x)
    trial = with_geometry(proto, theta8_rad=theta8, theta12_full_rad=theta8 + delta12, tdc_x_m=0.0, tdc_y_m=0.0,
                          fourbar_branch=int(branches[0]), rocker_branch=int(branches[1]), coupler_side=int(branches[2]))
    pivot = complex(DamMechanism(trial).solve(proto.motor.l14_full_m).pivot[0])
    tdc = pivot + tdc_radius * np.exp(1j * tdc_angle)
    return with_geometry(trial, tdc_x_m=float(tdc.real), tdc_y_m=float(tdc.imag))


def _variables_of(proto: Prototype) -> tuple[list[float], tuple[int, int, int]]:
    """The search variables and branches of a prototype's geometry (the inverse of `_geometry_from`)."""
    g = proto.geometry
    pivot = complex(DamMechanism(proto).solve(proto.motor.l14_full_m).pivot[0])
    arm = complex(g.tdc_x_m, g.tdc_y_m) - pivot
    x = [g.theta8_rad, g.theta12_full_rad - g.theta8_rad, abs(arm), float(np.angle(arm))]
    return [float(v) for v in x], (g.fourbar_branch, g.rocker_branch, g.coupler_side)


X_SCALE = np.array([0.1, 0.1, 0.002, 0.1])
"""Typical size of a step in each search variable (rad, rad, m, rad)."""


def _figures_at(proto, x, branches, sizing: bool = True) -> tuple[Prototype, DesignFigures] | None:
    """The geometry of search variables x and its figures; None if it cannot be assembled."""
    try:
        trial = _geometry_from(proto, x, branches)
        return trial, design_figures(trial, sizing=sizing)
    except (ValueError, FloatingPointError, ZeroDivisionError):
        return None


def _residuals_at(proto, x, branches, targets: SearchTargets, sizing: bool = True) -> np.ndarray:
    found = _figures_at(proto, x, branches, sizing)
    if found is None:
        return np.full(_residual_size(targets, sizing), FAILED)
    return _residual_vector(found[1], found[0], targets)


def _one_blas_thread() -> threadpool_limits:
    return threadpool_limits(limits=1)


def _score_batch(proto: Prototype, xs: list, branches: list, targets: SearchTargets) -> list[float]:
    """Least-squares objective of each seed without the sizing forces (a seed is mostly far from the
    fitted targets; the sizing proxy costs as much as the rest); a task for the executor."""
    with _one_blas_thread():
        return [float(np.sum(_residuals_at(proto, x, b, targets, sizing=False) ** 2)) for x, b in zip(xs, branches)]


@dataclass(frozen=True)
class Candidate:
    """One search's result: the variables, branches, the kinematic objective and whether every
    constraint holds (the fitted targets within tolerance, the inequalities >= 0)."""

    x: tuple[float, ...]
    branches: tuple[int, int, int]
    objective: float
    feasible: bool
    violation: float


EQUALITY_TOLERANCE = 0.1
"""An equality counts as met within this many of its units (0.01 mm of stroke, 0.02 % of the force)."""
INEQUALITY_TOLERANCE = 1e-6
"""An inequality counts as met down to this below zero (1 mN, 1e-5°: the optimiser's rounding)."""


def _candidate(proto: Prototype, x, branches, targets: SearchTargets) -> Candidate:
    found = _figures_at(proto, x, branches)
    if found is None:
        return Candidate(tuple(map(float, x)), tuple(branches), math.inf, False, math.inf)
    f = found[1]
    eq, ineq = equality_residuals(f, found[0], targets), inequality_margins(f, targets)
    violation = float(max(np.max(np.abs(eq)) - EQUALITY_TOLERANCE, -np.min(ineq) - INEQUALITY_TOLERANCE, 0.0))
    return Candidate(tuple(map(float, x)), tuple(branches), float(np.sum(kinematic_residuals(f, proto.motor.stroke_max_m) ** 2)),
                     violation == 0.0, violation)


def _search_from(proto: Prototype, x0, branches, targets: SearchTargets, max_evaluations: int,
                 max_iterations: int) -> Candidate:
    """From one start: least squares (trust region) on targets, goals and penalties, then SLSQP on the
    kinematic goals with the fitted targets as equalities and the sizing and the transmission floor
    as inequalities; a task for the executor. The better of the two results is returned."""
    from scipy.optimize import minimize

    with _one_blas_thread():
        res = least_squares(lambda x: _residuals_at(proto, x, branches, targets), np.asarray(x0, dtype=float),
                            method="trf", x_scale=X_SCALE, diff_step=1e-6, max_nfev=max_evaluations)
        first = _candidate(proto, res.x, branches, targets)
        memo: dict = {}

        def figures(u):
            """SLSQP asks for the objective and each constraint, and their finite differences, at the
            same points: each point is evaluated once."""
            key = tuple(u)
            if key not in memo:
                if len(memo) > 64:
                    memo.clear()
                memo[key] = _figures_at(proto, u * X_SCALE, branches)
            return memo[key]

        def objective(u):
            found = figures(u)
            return 1e6 if found is None else float(np.sum(kinematic_residuals(found[1], proto.motor.stroke_max_m) ** 2))

        def equalities(u):
            found = figures(u)
            n = 2 + (targets.half_force_n is not None)
            return np.full(n, FAILED) if found is None else equality_residuals(found[1], found[0], targets)

        def inequalities(u):
            found = figures(u)
            return np.full(4, -FAILED) if found is None else inequality_margins(found[1], targets)

        out = minimize(objective, res.x / X_SCALE, method="SLSQP", options={"maxiter": max_iterations, "eps": 1e-6},
                       constraints=[{"type": "eq", "fun": equalities}, {"type": "ineq", "fun": inequalities}])
        second = _candidate(proto, out.x * X_SCALE, branches, targets)
    return min((first, second), key=_rank)


def _rank(c: Candidate) -> tuple[float, float]:
    """Feasible candidates first, by objective; then by how far they break a constraint."""
    return (0.0, c.objective) if c.feasible else (1.0, c.violation)


@dataclass(frozen=True)
class SizingCheck:
    """The full model's largest extension and retraction over the paper's grid at T_s >= 25 ms [N],
    and the case of each (speed rpm, Δp Pa, start l14, end l14, T_s s)."""

    extension_n: float
    retraction_n: float
    extension_case: tuple
    retraction_case: tuple


def _case_extremes(proto: Prototype, cases: list) -> list[tuple[float, float]]:
    """(largest extension, largest retraction) [N] of each case by the full inverse dynamics, after the
    pressures' start-up (one lobe, as the paper's summaries); a task for the executor."""
    with _one_blas_thread():
        kin = MotorKinematics(proto)
        model = MotorModel(proto, kin, InverseDynamics(kin))
        out = []
        for speed, dp, start, end, ts in cases:
            a = analyse(model, speed, dp, start, end, ts, forces_only=True)
            f = a.actuator_force_n[a.window(a.t_step_s / 2)]
            out.append((float(f.max()), float(-f.min())))
        return out


def sizing_check(proto: Prototype, executor: cf.Executor | None = None,
                 settling_times_s: tuple[float, ...] = SIZED_SETTLING_TIMES_S, tasks: int = 8) -> SizingCheck:
    """The paper's grid of moves at T_s >= 25 ms (both directions, every speed and Δp; they start and
    end at constant displacement) by the full model, in `tasks` tasks on the executor: the forces the
    paper's sizing must hold."""
    run = executor.submit if executor is not None else _inline
    m = proto.motor
    cases = [(speed, dp, start, end, ts) for ts in settling_times_s for speed in GRID_SPEEDS_RPM for dp in GRID_PRESSURES_PA
             for start, end in ((m.l14_full_m, m.l14_half_m), (m.l14_half_m, m.l14_full_m))]
    jobs = [run(_case_extremes, proto, cases[i::tasks]) for i in range(tasks)]
    results = [job.result() for job in jobs]
    extremes = {case: value for i, part in enumerate(results) for case, value in zip(cases[i::tasks], part)}
    ext_case = max(extremes, key=lambda c: extremes[c][0])
    ret_case = max(extremes, key=lambda c: extremes[c][1])
    return SizingCheck(extremes[ext_case][0], extremes[ret_case][1], ext_case, ret_case)


@dataclass(frozen=True)
class Identification:
    """The identified geometry and how it meets its targets."""

    proto: Prototype
    figures: DesignFigures
    holding_force_n: float
    holding_force_peak_n: float
    offsets: ModelOffsets
    objective: float
    candidates: int
    half_holding_force_n: float
    """Mean actuator force at 50 % by the full inverse dynamics, at the target's speed and Δp [N]."""
    sizing: SizingCheck
    """The full model's sizing forces over the grid at T_s >= 25 ms."""
    feasible: bool
    """Whether the full model meets the sizing's bounds and the fitted targets."""
    half_force_target_n: float | None = None


def holding_force_n(proto: Prototype, target: HoldingTarget = HOLDING_TARGET, l14_m: float | None = None,
                    model: MotorModel | None = None) -> tuple[float, float]:
    """Mean and peak-magnitude actuator force at 100 % (or at `l14_m`), the target's speed and Δp,
    by the full inverse dynamics (friction and inertia), after the pressures' start-up (one lobe).
    `model`: the prototype's, if already built (the cam synthesis is most of the cost)."""
    if model is None:
        kin = MotorKinematics(proto)
        model = MotorModel(proto, kin, InverseDynamics(kin))
    a = analyse(model, target.speed_rpm, target.delta_p_pa, proto.motor.l14_full_m if l14_m is None else l14_m,
                forces_only=True)
    f = a.actuator_force_n[a.window(a.t_step_s / 2)]
    return float(np.mean(f)), float(np.max(np.abs(f)))


STUDY_STARTS = (
    # (θ8, θ12 at 100 %, TDC x, TDC y, (fourbar, rocker, coupler)): the force-targeted candidates
    # ft-A, ft-B, ft-C of ../shared/notes/model-identification.md, found by a wider search, and two
    # geometries inside the sizing's bounds from earlier searches (issue 21: one aimed at +3 kN at 50 %).
    (-1.77057, -0.36174, 0.08859, -0.09567, (-1, 1, 1)),
    (1.40211, 2.74480, -0.10349, 0.09651, (-1, 1, 1)),
    (3.51832, 2.48376, -0.07667, 0.03002, (1, -1, 1)),
    (-1.84900, -0.69703, 0.06270, -0.10855, (-1, 1, 1)),
    (3.20588, 4.40029, -0.06554, -0.01169, (-1, 1, 1)),
)
"""Starting points besides the parameter file's geometry and the random seeds."""

CORRECTIONS = 3
"""Rounds of correcting the proxies' targets by the full model at most."""


def choose_geometry(proto: Prototype, executor: cf.Executor | None = None, seeds: int = 512, random_starts: int = 2,
                    rng_seed: int = 11, target: HoldingTarget = HOLDING_TARGET, max_evaluations: int = 30,
                    max_iterations: int = 40, half_force_n: float | None = None) -> Identification:
    """Multistart constrained search (see `_search_from`) from the parameter file's geometry, the
    study's candidates and the best random seed of each of the `random_starts` best branch
    combinations; then rounds of checking the best by the full model (the 100 % holding force and
    the grid's moves at T_s 25 ms), moving the proxies' targets by the full model's differences and
    searching again from it, until the full model meets the targets or `CORRECTIONS` rounds are done.

    `executor`: where the seeds, searches and full-model checks run (None: in this process, one BLAS
    thread). `half_force_n`: an optional extra target, the frictionless holding force at 50 %.
    """
    run = executor.submit if executor is not None else _inline
    rng = np.random.default_rng(rng_seed)
    targets = SearchTargets(half_force_n=half_force_n)
    ln = proto.links
    reach = (abs(ln.l4_m - ln.l3_m) + 0.002, ln.l4_m + ln.l3_m - 0.002)
    xs, bs = [], []
    for branches in itertools.product((1, -1), repeat=3):
        for _ in range(seeds // 8):
            xs.append([rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi), rng.uniform(*reach), rng.uniform(-np.pi, np.pi)])
            bs.append(branches)
    batch = max(1, math.ceil(len(xs) / 16))
    jobs = [run(_score_batch, proto, xs[i:i + batch], bs[i:i + batch], targets) for i in range(0, len(xs), batch)]
    scores = [v for job in jobs for v in job.result()]
    starts = [_variables_of(proto)]
    for theta8, theta12, x, y, b in STUDY_STARTS:
        starts.append(_variables_of(with_geometry(proto, theta8_rad=theta8, theta12_full_rad=theta12, tdc_x_m=x, tdc_y_m=y,
                                                  fourbar_branch=b[0], rocker_branch=b[1], coupler_side=b[2])))
    starts += [(xs[i], bs[i]) for i in _best_per_branch(scores, bs, random_starts)]
    jobs = [run(_search_from, proto, x, b, targets, max_evaluations, max_iterations) for x, b in starts]
    best = min((job.result() for job in jobs), key=_rank)
    if not best.violation < FAILED:
        raise ValueError("no assemblable geometry found: widen the search or check Table 1's lengths")
    found = _geometry_from(proto, best.x, best.branches)
    check = _full_model_check(found, executor, target)
    for _ in range(CORRECTIONS):
        if check.feasible:
            break
        targets = targets.corrected(check.offsets)
        again = run(_search_from, proto, best.x, best.branches, targets, max_evaluations // 2, max_iterations).result()
        best = min((_candidate(proto, best.x, best.branches, targets), again), key=_rank)
        found = _geometry_from(proto, best.x, best.branches)
        check = _full_model_check(found, executor, target)
    kin = MotorKinematics(found)
    half_mean, _ = holding_force_n(found, target, proto.motor.l14_half_m, model=MotorModel(found, kin, InverseDynamics(kin)))
    return Identification(found, check.figures, check.holding_force_n, check.holding_force_peak_n, check.offsets,
                          best.objective, len(xs), half_mean, check.sizing, check.feasible, half_force_n)


@dataclass(frozen=True)
class _Check:
    figures: DesignFigures
    holding_force_n: float
    holding_force_peak_n: float
    sizing: SizingCheck
    offsets: ModelOffsets
    feasible: bool


HOLDING_TOLERANCE = 0.001
"""The full model's 100 % holding force must lie within this share of the paper's 1859.6 N (1.9 N)."""


def _full_model_check(found: Prototype, executor, target: HoldingTarget) -> _Check:
    """The full model at a geometry: holding force at 100 %, sizing forces at T_s >= 25 ms, and the
    proxies' differences from them."""
    run = executor.submit if executor is not None else _inline
    holding = run(holding_force_n, found, target)
    sizing = sizing_check(found, executor)
    mean, peak = holding.result()
    f = design_figures(found, target=target)
    offsets = ModelOffsets(mean - f.holding_force_proxy_n, sizing.extension_n - f.extension_proxy_n,
                           sizing.retraction_n - f.retraction_proxy_n)
    feasible = (abs(mean - target.force_n) <= HOLDING_TOLERANCE * abs(target.force_n)
                and sizing.extension_n <= SIZED_EXTENSION_N and sizing.retraction_n <= SIZED_RETRACTION_N
                and abs(f.stroke_half_m - found.motor.stroke_max_m / 2) <= 5e-5)
    return _Check(f, mean, peak, sizing, offsets, feasible)


def _best_per_branch(scores: list[float], branches: list, count: int) -> list[int]:
    """Indices of the best assemblable seed of each of the `count` best branch combinations (diverse starts)."""
    chosen: dict = {}
    for i in np.argsort(scores):
        if scores[i] < FAILED**2 and branches[i] not in chosen:
            chosen[branches[i]] = int(i)
    return list(chosen.values())[:count]


class _Done:
    """A finished computation with the interface of a future."""

    def __init__(self, value):
        self._value = value

    def result(self):
        return self._value


def _inline(fn, *args):
    return _Done(fn(*args))
