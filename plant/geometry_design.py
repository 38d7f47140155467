"""Identification of the geometry the paper leaves open, from Table 1 and the paper's results.

Free: θ8, the ring's angle at 100 % (θ12), the top dead centre T, and the three assembly branches.
Targets taken from the paper (the "fitted" rows of `vdlm-hil paper`, two paper numbers):
  - 6.000 mm stroke at l14 = 0.150 m (Table 1: 50 % displacement); 12 mm at 0.121 m holds by the
    cam's construction;
  - the holding force at 100 %, 40 rpm: −1859.6 N (§3.1), mean over a revolution, signed as a
    retraction (see `HOLDING_TARGET`).
Kinematic goals without a paper number: top and bottom dead centre at their lobe phase at every
displacement (the valve cam is fixed to the shaft), measured as the largest shift, not a mean; the
top dead centre near the 100 % one (small dead volume); every transmission angle between the end
stops at least `TRANSMISSION_BOUND_RAD` from a toggle; and a trapped-oil term: how far the dead
centres move per unit l14 where a step of Eq 7 moves the actuator fastest (the volume a closed valve
window traps changes by A_p·∂s/∂l14·Δl14).

The search scores each candidate with a frictionless virtual-work force, F = −A_p·Σ (p_j − p_case)·
∂s_j/∂l14 with the ports' pressures idealised (p_high on the power stroke), then corrects that
target by the difference to the full inverse dynamics (`plant.analysis.analyse`) at the result.
Candidates are evaluated in batches on any `concurrent.futures.Executor` (a process pool or a dask
cluster), each batch with one BLAS thread (the cam fit's least squares is 25× slower threaded).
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

from plant.analysis import MotorModel, analyse
from plant.cylinder_pressure import stroke_phase
from plant.dam import DamMechanism, dyad_solve
from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import Prototype
from plant.reference_motion import FASTEST_FRACTION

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


def design_figures(proto: Prototype, phase_points: int = PHASE_POINTS, table_points=(34, 256),
                   transmission_points: int = 32, target: HoldingTarget = HOLDING_TARGET) -> DesignFigures:
    """Stroke, dead-centre phases and slopes, transmission and the virtual-work holding force.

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
    return DesignFigures(
        stroke_half_m=float(bottom[4] - top[4]),
        max_phase_shift_deg=float(np.max(np.abs(shift))),
        tdc_drift_rms_m=float(np.sqrt(np.mean((top[:5] - top[0]) ** 2))),
        worst_transmission_deg=float(np.rad2deg(angles.worst())),
        holding_force_proxy_n=float(forces[0]),
        holding_forces_proxy_n=tuple(float(v) for v in forces),
        tdc_slopes=(float(ds[5, i_top[5]]), float(ds[6, i_top[6]])),
        bdc_slopes=(float(ds[5, i_bottom[5]]), float(ds[6, i_bottom[6]])),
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
RESIDUALS = 8
HALF_FORCE_SCALE_N = 100.0
"""The optional 50 % holding-force target's miss is weighed in units of this (0.1 kN)."""


def residuals(proto: Prototype, force_target_n: float = HOLDING_TARGET.force_n,
              half_force_n: float | None = None) -> np.ndarray:
    """The identification's misses as a vector whose squares sum to the objective (dimensionless).

    `half_force_n`: an optional third target, the virtual-work holding force at 50 % (same speed and
    Δp as the 100 % target); without it that entry is 0.
    """
    try:
        f = design_figures(proto)
    except (ValueError, FloatingPointError, ZeroDivisionError):
        return np.full(RESIDUALS, FAILED)
    half_miss = 0.0 if half_force_n is None else (f.holding_forces_proxy_n[-1] - half_force_n) / HALF_FORCE_SCALE_N
    half = proto.motor.stroke_max_m / 2
    shortfall = max(0.0, np.rad2deg(TRANSMISSION_BOUND_RAD) + 2.0 - f.worst_transmission_deg)
    return np.array([
        10.0 * (f.stroke_half_m - half) * 1e3,                       # 0.1 mm of stroke = 1
        (f.holding_force_proxy_n - force_target_n) / (FORCE_SCALE * abs(force_target_n)),
        f.max_phase_shift_deg / PHASE_SCALE_DEG,
        np.sqrt(0.1) * f.tdc_drift_rms_m * 1e3,                      # 3.2 mm rms of TDC drift = 1
        np.hypot(np.hypot(*f.tdc_slopes), np.hypot(*f.bdc_slopes)) / TRAPPED_OIL_SCALE,
        shortfall,                                                   # 1° below bound + 2° margin = 1
        10.0 * max(0.0, f.max_phase_shift_deg - PHASE_LIMIT_DEG),    # 0.1° over the limit = 1
        half_miss,
    ])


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


def _residuals_at(proto, x, branches, force_target_n, half_force_n) -> np.ndarray:
    try:
        trial = _geometry_from(proto, x, branches)
    except ValueError:
        return np.full(RESIDUALS, FAILED)
    return residuals(trial, force_target_n, half_force_n)


def _one_blas_thread() -> threadpool_limits:
    return threadpool_limits(limits=1)


def _score_batch(proto: Prototype, xs: list, branches: list, force_target_n: float, half_force_n) -> list[float]:
    """Objective (sum of squared residuals) of each seed; a task for the executor."""
    with _one_blas_thread():
        return [float(np.sum(_residuals_at(proto, x, b, force_target_n, half_force_n) ** 2)) for x, b in zip(xs, branches)]


def _least_squares(proto: Prototype, x0, branches, force_target_n: float, half_force_n, max_evaluations: int) -> tuple[float, list, tuple]:
    """Least squares (trust region) from one seed; a task for the executor."""
    with _one_blas_thread():
        res = least_squares(lambda x: _residuals_at(proto, x, branches, force_target_n, half_force_n), np.asarray(x0, dtype=float),
                            method="trf", x_scale=[0.1, 0.1, 0.002, 0.1], diff_step=1e-6, max_nfev=max_evaluations)
        return float(2.0 * res.cost), [float(v) for v in res.x], tuple(branches)


@dataclass(frozen=True)
class Identification:
    """The identified geometry and how it meets its targets."""

    proto: Prototype
    figures: DesignFigures
    holding_force_n: float
    holding_force_peak_n: float
    proxy_offset_n: float
    objective: float
    candidates: int
    half_holding_force_n: float
    """Mean actuator force at 50 % by the full inverse dynamics, at the target's speed and Δp [N]."""
    half_force_target_n: float | None = None


def holding_force_n(proto: Prototype, target: HoldingTarget = HOLDING_TARGET, l14_m: float | None = None,
                    model: MotorModel | None = None) -> tuple[float, float]:
    """Mean and peak-magnitude actuator force at 100 % (or at `l14_m`), the target's speed and Δp,
    by the full inverse dynamics (friction and inertia), after the pressures' start-up (one lobe).
    `model`: the prototype's, if already built (the cam synthesis is most of the cost)."""
    if model is None:
        kin = MotorKinematics(proto)
        model = MotorModel(proto, kin, InverseDynamics(kin))
    a = analyse(model, target.speed_rpm, target.delta_p_pa, proto.motor.l14_full_m if l14_m is None else l14_m)
    f = a.actuator_force_n[a.window(a.t_step_s / 2)]
    return float(np.mean(f)), float(np.max(np.abs(f)))


STUDY_STARTS = (
    # (θ8, θ12 at 100 %, TDC x, TDC y, (fourbar, rocker, coupler)): the force-targeted candidates
    # ft-A, ft-B, ft-C of ../shared/notes/model-identification.md, found by a wider search.
    (-1.77057, -0.36174, 0.08859, -0.09567, (-1, 1, 1)),
    (1.40211, 2.74480, -0.10349, 0.09651, (-1, 1, 1)),
    (3.51832, 2.48376, -0.07667, 0.03002, (1, -1, 1)),
)
"""Starting points besides the parameter file's geometry and the random seeds."""


def choose_geometry(proto: Prototype, executor: cf.Executor | None = None, seeds: int = 512, random_starts: int = 2,
                    rng_seed: int = 11, target: HoldingTarget = HOLDING_TARGET,
                    max_evaluations: int = 40, half_force_n: float | None = None) -> Identification:
    """Least squares from the parameter file's geometry, the study's candidates and the best random
    seed of each of the `random_starts` best branch combinations; then one correction of the force
    target by the full inverse dynamics and a last refinement of the best result.

    `executor`: where the seeds and refinements run (None: in this process, one BLAS thread).
    `half_force_n`: an optional third target, the frictionless holding force at 50 % (not a paper
    number: the paper gives none; a study of what the linkage can reach, see `residuals`).
    """
    run = executor.submit if executor is not None else _inline
    rng = np.random.default_rng(rng_seed)
    ln = proto.links
    reach = (abs(ln.l4_m - ln.l3_m) + 0.002, ln.l4_m + ln.l3_m - 0.002)
    xs, bs = [], []
    for branches in itertools.product((1, -1), repeat=3):
        for _ in range(seeds // 8):
            xs.append([rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi), rng.uniform(*reach), rng.uniform(-np.pi, np.pi)])
            bs.append(branches)
    batch = max(1, math.ceil(len(xs) / 16))
    jobs = [run(_score_batch, proto, xs[i:i + batch], bs[i:i + batch], target.force_n, half_force_n)
            for i in range(0, len(xs), batch)]
    scores = [v for job in jobs for v in job.result()]
    starts = [_variables_of(proto)]
    for theta8, theta12, x, y, b in STUDY_STARTS:
        starts.append(_variables_of(with_geometry(proto, theta8_rad=theta8, theta12_full_rad=theta12, tdc_x_m=x, tdc_y_m=y,
                                                  fourbar_branch=b[0], rocker_branch=b[1], coupler_side=b[2])))
    starts += [(xs[i], bs[i]) for i in _best_per_branch(scores, bs, random_starts)]
    jobs = [run(_least_squares, proto, x, b, target.force_n, half_force_n, max_evaluations) for x, b in starts]
    best = min((job.result() for job in jobs), key=lambda r: r[0])
    if not best[0] < FAILED**2:
        raise ValueError("no assemblable geometry found: widen the search or check Table 1's lengths")
    # The proxy omits friction and inertia: move its target by the full model's difference, refine again.
    found = _geometry_from(proto, best[1], best[2])
    mean, _ = holding_force_n(found, target)
    offset = mean - design_figures(found, target=target).holding_force_proxy_n
    best = _least_squares(proto, best[1], best[2], target.force_n - offset, half_force_n, max_evaluations // 2)
    found = _geometry_from(proto, best[1], best[2])
    kin = MotorKinematics(found)
    model = MotorModel(found, kin, InverseDynamics(kin))
    mean, peak = holding_force_n(found, target, model=model)
    half_mean, _ = holding_force_n(found, target, proto.motor.l14_half_m, model=model)
    return Identification(found, design_figures(found, target=target), mean, peak, offset, best[0], len(xs),
                          half_mean, half_force_n)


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
