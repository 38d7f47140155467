"""The model evaluations the identification needs, cheap and vectorised.

At a hold (the DAM still, the shaft at constant speed) the motor is periodic: every cylinder runs
the same pressure cycle shifted by its module's phase, so one cylinder's pressure over one lobe
(Eq 12, integrated from mid power stroke, where the open inlet fixes the pressure, over one cycle
and a little) gives all five. From it:

- the instrumented cylinder's pressure and piston travel over its stroke phase, and ∂s/∂l14 (what
  a dither of the actuator does to the travel);
- the actuator force: the balances with friction (`plant.dynamics.InverseDynamics`) over one force
  period (2·pi/35 of shaft angle) with the five cylinders' pressures taken from that cycle, the
  middle of the friction band (the paper's §3.1) and its half-width. Every hold of a problem goes
  through one batched kinematic solve and one batched balance.

Along a move (measured actuator length, shaft angle and their rates) the kinematics, the five
cylinders' pressures (`vdlm_hil.compare.model.measured_pressures`, as compare runs them) and the balances with friction in the direction of
motion give the force the mechanism needs.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from plant.analysis import rpm_to_rad_s
from plant.cylinder_pressure import integrate_pressures, stroke_phase
from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import Prototype
from vdlm_hil.compare.model import PRESSURE_MAX_STEP_S, PRESSURE_STEP_RAD, measured_pressures

PHASE_POINTS = 360
"""Samples of one stroke-phase cycle (1°) for the cylinder's pressure and travel at a hold."""
FORCE_POINTS = 48
"""Samples of one force period (2·pi/35 of shaft angle, 0.2° each): the mean force within 5 N of 480
samples (at 100 %, 22 MPa, where the force has two sharp maxima per period; within 1 N elsewhere)."""
START_PHASE_RAD = math.pi / 2
"""A hold's pressure cycle is integrated from mid power stroke, where the open inlet holds the pressure."""
LEAD_IN_RAD = 0.25
"""Stroke phase integrated before the cycle that is kept: the start-up is forgotten within a few degrees."""
KINEMATIC_TABLE = (34, 256)
"""The kinematics' starting-guess table (l14 × phase): the design search's, 20× faster to build than the
default and the same solution (Newton to 1e-13 m either way)."""


@dataclass(frozen=True, eq=False)
class HoldCondition:
    """A hold: the true actuator length [m], shaft speed [rpm], the Δp the load drive held [Pa]."""

    l14_m: float
    speed_rpm: float
    delta_p_pa: float
    clockwise: bool = True
    motion_m: np.ndarray | None = None  # the DAM's measured periodic motion on the phase grid [m], and
    motion_rate: np.ndarray | None = None  # its stroke-phase derivative [m/rad] (`targets`); None: still


@dataclass(frozen=True)
class HoldPrediction:
    """The model at a hold. Arrays over the instrumented cylinder's stroke phase (`phase_rad`, 0 at
    TDC, rising in time); forces [N] of all actuators, positive extending."""

    phase_rad: np.ndarray
    pressure_pa: np.ndarray
    travel_m: np.ndarray
    travel_per_l14: np.ndarray
    force_n: float
    band_n: float
    peak_extension_n: float  # the largest force + band over the force period (what the actuators must give)
    peak_retraction_n: float  # the smallest force − band (negative: retraction)
    force_period_n: np.ndarray  # the mid-band force over one force period, on `force_period_angles`


@dataclass(frozen=True)
class Trajectory:
    """Measured conditions along a move, smoothed, on one time base (SI units, angles counter-clockwise)."""

    t_s: np.ndarray
    shaft_angle_rad: np.ndarray
    shaft_speed_rad_s: np.ndarray
    shaft_accel_rad_s2: np.ndarray
    l14_m: np.ndarray
    l14_dot_m_s: np.ndarray
    l14_ddot_m_s2: np.ndarray
    delta_p_pa: np.ndarray  # what the load drive held, per sample (a step between campaign steps)


def kinematics(proto: Prototype) -> MotorKinematics:
    """The prototype's kinematics for the identification (a coarse starting-guess table)."""
    return MotorKinematics(proto, table_points=KINEMATIC_TABLE)


def retarget(kin: MotorKinematics, proto: Prototype) -> MotorKinematics:
    """`kin` serving a prototype that differs only outside the kinematics (friction, hydraulics): the cam
    and guess tables are kept, `proto` replaces the parameters the balances and pressures read."""
    same = (proto.motor, proto.links, proto.geometry, proto.cam) == (kin.proto.motor, kin.proto.links, kin.proto.geometry,
                                                                     kin.proto.cam)
    if not same:
        raise ValueError("retarget: the kinematic parameters differ; build new kinematics")
    view = copy.copy(kin)
    view.proto = proto
    return view


def _one_cylinder(proto: Prototype) -> Prototype:
    """The prototype with one cylinder: `integrate_pressures` then integrates the instrumented one only."""
    return dataclasses.replace(proto, motor=dataclasses.replace(proto.motor, n_pistons=1))


@dataclass(frozen=True)
class HoldKinematics:
    """The kinematic part of `predict_holds` (what a change of friction or hydraulics leaves alone)."""

    phase: np.ndarray  # (N,) the instrumented cylinder's stroke-phase grid
    travel: np.ndarray  # (holds, N) its travel, rate at the shaft's speed and ∂s/∂l14
    rate: np.ndarray
    slope: np.ndarray
    omega: np.ndarray  # (holds,) shaft speed, counter-clockwise positive
    force_state: object  # MotorState of the five modules over each hold's force period, holds one after another
    stroke: np.ndarray  # (modules, holds·force_points) their stroke phases


def hold_kinematics(kin: MotorKinematics, holds: list[HoldCondition], phase_points: int = PHASE_POINTS,
                    force_points: int = FORCE_POINTS) -> HoldKinematics:
    m = kin.proto.motor
    n = len(holds)
    rotation = np.array([-1 if h.clockwise else 1 for h in holds])
    omega = np.array([rpm_to_rad_s(h.speed_rpm, h.clockwise) for h in holds])
    l14 = np.array([h.l14_m for h in holds])
    # One stroke-phase cycle of the instrumented cylinder from a fifth of it: module j at cam angle θ runs
    # the cycle 2·pi·j'/5 further on (the modules are identical), so five modules cover the whole cycle.
    if phase_points % m.n_pistons:
        raise ValueError(f"phase_points must be a multiple of the {m.n_pistons} pistons, got {phase_points}")
    phase = np.arange(phase_points) * (2 * math.pi / phase_points)
    part = phase_points // m.n_pistons
    cam0 = (rotation[:, None] * phase[None, :part] / m.n_lobes).ravel()
    l14_0 = np.repeat(l14, part)
    moving = kin.solve(cam0, l14_0, 0.0, 0.0, np.repeat(omega, part)).linkage
    per_l14 = kin.solve(cam0, l14_0, 1.0, 0.0, 0.0).linkage.s_dot
    where = np.concatenate([stroke_phase(cam0[i * part:(i + 1) * part], m.n_pistons, m.n_lobes, int(rotation[i]))
                            for i in range(n)], axis=1)
    slot = np.rint(where / (2 * math.pi / phase_points)).astype(int) % phase_points  # (modules, n·part)
    rows = np.repeat(np.arange(n), part)[None, :] * np.ones((m.n_pistons, 1), dtype=int)
    travel, rate, slope = (np.empty((n, phase_points)) for _ in range(3))
    for out, values in ((travel, moving.s), (rate, moving.s_dot), (slope, per_l14)):
        out[rows, slot] = values
    # The five cylinders over one force period, their pressures from the cycle at their own stroke phase.
    cam = force_period_angles(kin.proto, force_points)[None, :] * np.ones((n, 1))
    stroke = np.concatenate([stroke_phase(cam[i], m.n_pistons, m.n_lobes, int(rotation[i])) for i in range(n)], axis=1)
    state = kin.solve(cam.ravel(), np.repeat(l14, force_points), 0.0, 0.0, np.repeat(omega, force_points))
    return HoldKinematics(phase, travel, rate, slope, omega, state, stroke)


def hold_pressures(proto: Prototype, hk: HoldKinematics, holds: list[HoldCondition]) -> np.ndarray:
    """Each hold's periodic pressure cycle on `hk.phase` (holds, N). The DAM's measured motion with the
    ripple moves the cylinder too (∂s/∂l14 of it): the trapped oil follows."""
    travel, rate = hk.travel.copy(), hk.rate.copy()
    for i, h in enumerate(holds):
        if h.motion_m is not None:
            travel[i] += hk.slope[i] * h.motion_m
            rate[i] += hk.slope[i] * h.motion_rate * (proto.motor.n_lobes * abs(hk.omega[i]))
    return np.array([_pressure_cycle(proto, hk.phase, travel[i], rate[i], hk.omega[i], h.delta_p_pa)
                     for i, h in enumerate(holds)])


def hold_forces(kin: MotorKinematics, hk: HoldKinematics, pressure: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mid-band force and the band's half-width over each hold's force period, (holds, force_points)."""
    n = pressure.shape[0]
    cyl_p = np.empty_like(hk.stroke)
    per = hk.stroke.shape[1] // n
    for i in range(n):
        cols = slice(i * per, (i + 1) * per)
        cyl_p[:, cols] = np.interp(hk.stroke[:, cols], hk.phase, pressure[i], period=2 * math.pi)
    balance = InverseDynamics(kin).solve(hk.force_state, cyl_p)
    return balance.actuator_force_n.reshape(n, per), balance.actuator_band_n.reshape(n, per)


def predict_holds(kin: MotorKinematics, holds: list[HoldCondition], phase_points: int = PHASE_POINTS,
                  force_points: int = FORCE_POINTS) -> list[HoldPrediction]:
    """The model at every hold (see the module docstring); `kin.proto` gives every parameter."""
    if not holds:
        return []
    hk = hold_kinematics(kin, holds, phase_points, force_points)
    pressure = hold_pressures(kin.proto, hk, holds)
    force, band = hold_forces(kin, hk, pressure)
    return hold_predictions(hk, pressure, force, band)


def hold_predictions(hk: HoldKinematics, pressure, force, band) -> list[HoldPrediction]:
    return [HoldPrediction(hk.phase, pressure[i], hk.travel[i], hk.slope[i], float(force[i].mean()), float(band[i].mean()),
                           float(np.max(force[i] + band[i])), float(np.min(force[i] - band[i])), force[i])
            for i in range(pressure.shape[0])]


def force_period_angles(proto: Prototype, force_points: int = FORCE_POINTS) -> np.ndarray:
    """Shaft angles [rad] of a hold's force samples: one force period (2·pi/35) from 0, where the first
    cylinder is at top dead centre; the force is periodic in shaft angle with this period."""
    m = proto.motor
    return np.arange(force_points) * (2 * math.pi / (m.n_pistons * m.n_lobes) / force_points)


def _pressure_cycle(proto: Prototype, phase: np.ndarray, travel: np.ndarray, rate: np.ndarray, omega: float,
                    delta_p_pa: float) -> np.ndarray:
    """One cylinder's periodic pressure over the stroke-phase grid `phase` at a hold (Eq 12)."""
    m = proto.motor
    n = phase.size
    step = 2 * math.pi / n
    first = int(round(START_PHASE_RAD / step))
    lead = int(math.ceil(LEAD_IN_RAD / step))
    index = np.arange(first, first + lead + n + 1)
    phase_rate = m.n_lobes * abs(omega)  # stroke phase per second
    t = (index - first) * step / phase_rate
    rotation = 1 if omega > 0 else -1
    angle = rotation * index * step / m.n_lobes
    p_low = proto.cylinder.low_pressure_pa
    res = integrate_pressures(_one_cylinder(proto), t, travel[None, index % n], rate[None, index % n], angle, rotation,
                              p_low + delta_p_pa, p_low,
                              max_step_s=min(PRESSURE_MAX_STEP_S, PRESSURE_STEP_RAD / abs(omega)))
    out = np.empty(n)
    out[index[lead:lead + n] % n] = res.pressure_pa[0, lead:lead + n]
    return out


@dataclass(frozen=True)
class MoveKinematics:
    """The kinematic part of `predict_moves`: every sample's state (for the pressures) and the picked ones'."""

    state: object  # MotorState of every sample of every move, one move after another
    starts: np.ndarray  # first sample of each move in `state`
    picked: object  # MotorState of the samples the forces are wanted at
    at: list  # per move, its samples wanted


_MOVE_FIELDS = ("shaft_angle_rad", "l14_m", "l14_dot_m_s", "l14_ddot_m_s2", "shaft_speed_rad_s", "shaft_accel_rad_s2")


def move_kinematics(kin: MotorKinematics, moves: list[Trajectory], at: list[np.ndarray]) -> MoveKinematics:
    joined = [np.concatenate([getattr(tr, f) for tr in moves]) for f in _MOVE_FIELDS]
    starts = np.cumsum([0] + [tr.t_s.size for tr in moves])
    pick = np.concatenate([a + idx for a, idx in zip(starts, at)])
    return MoveKinematics(kin.solve(*joined), starts, kin.solve(*(x[pick] for x in joined)), at)


def move_pressures(proto: Prototype, moves: list[Trajectory], mk: MoveKinematics) -> np.ndarray:
    """The five cylinders' pressures at the picked samples (modules, picked): each move integrated along
    its whole trajectory (the pressures need its history)."""
    out = []
    for tr, a, idx in zip(moves, mk.starts, mk.at):
        span = slice(a, a + tr.t_s.size)
        out.append(measured_pressures(proto, tr.t_s, mk.state.linkage.s[:, span], mk.state.linkage.s_dot[:, span],
                                      tr.shaft_angle_rad, tr.shaft_speed_rad_s, tr.delta_p_pa)[:, idx])
    return np.concatenate(out, axis=1)


def move_forces(kin: MotorKinematics, mk: MoveKinematics, pressure: np.ndarray) -> list[np.ndarray]:
    """The force with friction in the direction of motion at each move's picked samples."""
    force = InverseDynamics(kin).solve(mk.picked, pressure).actuator_force_n
    bounds = np.cumsum([0] + [idx.size for idx in mk.at])
    return [force[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def predict_moves(kin: MotorKinematics, moves: list[Trajectory], at: list[np.ndarray]) -> list[np.ndarray]:
    """The actuator force [N] the mechanism needs along measured moves (friction in the direction of
    motion, the middle of the band where the DAM stands) at the samples `at[i]` of each move: one
    batched kinematic solve and one batched balance; each move's five cylinder pressures integrated
    along its whole trajectory."""
    if not moves:
        return []
    mk = move_kinematics(kin, moves, at)
    return move_forces(kin, mk, move_pressures(kin.proto, moves, mk))


def predict_trajectory(kin: MotorKinematics, traj: Trajectory) -> np.ndarray:
    """The actuator force [N] the mechanism needs at every sample of one measured (or planned) move."""
    return predict_moves(kin, [traj], [np.arange(traj.t_s.size)])[0]
