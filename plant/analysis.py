"""The analysis API of the paper's §2.5: the motor at a shaft speed and pressure difference, at
constant displacement or adjusting between two displacements with a settling time.

One call solves the kinematics, integrates the cylinder pressures and solves the balances four
times (with/without inertia × with/without friction), so that the paper's Fig 9 comparisons come
from one place. Physics only: arrays in, a result with named fields out.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plant.cylinder_pressure import integrate_pressures
from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import DEFAULT_PARAMETER_FILE, Prototype, load_prototype
from plant.reference_motion import constant_motion, step_motion

DEFAULT_DT_S = 5e-5
"""Output grid of an analysis: 20 kHz resolves the force peaks (35 per revolution at 148 rpm = 86 Hz)."""


def rpm_to_rad_s(rpm: float, clockwise: bool = True) -> float:
    """Shaft speed in rad/s, counter-clockwise positive; the paper motors clockwise."""
    return (-1.0 if clockwise else 1.0) * rpm * 2.0 * math.pi / 60.0


@dataclass(frozen=True)
class MotorModel:
    """The prototype's kinematic and dynamic model, built once and reused by every analysis."""

    proto: Prototype
    kin: MotorKinematics
    dyn: InverseDynamics

    @classmethod
    def load(cls, path: str | Path = DEFAULT_PARAMETER_FILE) -> "MotorModel":
        proto = load_prototype(path)
        kin = MotorKinematics(proto)
        return cls(proto, kin, InverseDynamics(kin))

    def l14_at(self, fraction: float) -> float:
        """Actuator length [m] giving a fractional displacement (0.5 … 1.0), by bisection on the stroke."""
        m = self.proto.motor
        lo, hi = m.l14_full_m, m.l14_half_m
        if math.isclose(fraction, 1.0):
            return lo
        if math.isclose(fraction, 0.5):
            return hi
        if not 0.5 < fraction < 1.0:
            raise ValueError(f"fractional displacement must lie in [0.5, 1.0], got {fraction!r}")
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.kin.fractional_displacement(mid)[0] > fraction else (lo, mid)
        return 0.5 * (lo + hi)


@dataclass(frozen=True)
class Analysis:
    """Time series of one analysis; forces [N] (positive = extension, all actuators together),
    torques [N·m] (negative when motoring clockwise), pressures [Pa] absolute, flows [m³/s].

    Arrays over time are (steps,); per cylinder (modules, steps).
    """

    speed_rpm: float
    delta_p_pa: float
    settling_time_s: float | None
    l14_start_m: float
    l14_end_m: float
    t_step_s: float
    t_s: np.ndarray
    cam_angle_rad: np.ndarray
    l14_m: np.ndarray
    l14_dot_m_s: np.ndarray
    piston_s_m: np.ndarray
    cylinder_pressure_pa: np.ndarray
    actuator_force_n: np.ndarray
    actuator_force_no_friction_n: np.ndarray
    actuator_force_no_inertia_n: np.ndarray
    actuator_force_pressure_only_n: np.ndarray
    actuator_band_n: np.ndarray
    shaft_torque_n_m: np.ndarray
    module_torque_n_m: np.ndarray
    ideal_torque_n_m: np.ndarray
    cam_force_n: np.ndarray
    joint_forces_n: dict = field(repr=False)
    actuator_flow_m3_s: np.ndarray = field(repr=False)
    friction_iterations: int = 0

    def window(self, start_s: float) -> np.ndarray:
        """Mask of the steps from `start_s` on (to skip the pressures' start-up transient)."""
        return self.t_s >= start_s


def analyse(
    model: MotorModel,
    speed_rpm: float,
    delta_p_pa: float,
    l14_start_m: float,
    l14_end_m: float | None = None,
    settling_time_s: float | None = None,
    duration_s: float | None = None,
    dt_s: float = DEFAULT_DT_S,
    clockwise: bool = True,
    forces_only: bool = False,
) -> Analysis:
    """Constant displacement (`l14_end_m` None) or an adjustment l14_start → l14_end with the
    critically damped reference motion (Eq 7) settling in `settling_time_s`.

    The adjustment starts after two lobe periods (the pressures forget their initial guess within
    one stroke); by default the run lasts until one lobe period after the settling time, or one
    revolution plus the start-up at constant displacement. `forces_only`: the actuator force with
    and without inertia alone (what a sweep's summary needs, in half the time): the two frictionless
    variants are then NaN, and so are the joint forces and torques where the DAM is still.
    """
    if speed_rpm <= 0 or delta_p_pa <= 0:
        raise ValueError(f"speed_rpm and delta_p_pa must be > 0, got {speed_rpm!r}, {delta_p_pa!r}")
    omega = rpm_to_rad_s(speed_rpm, clockwise)
    lobe_s = 2 * math.pi / model.proto.motor.n_lobes / abs(omega)
    t_step = 2 * lobe_s
    if l14_end_m is None:
        l14_end_m = l14_start_m
        duration_s = duration_s or (t_step + 2 * math.pi / abs(omega))
    else:
        if settling_time_s is None or settling_time_s <= 0:
            raise ValueError("an adjustment needs settling_time_s > 0")
        duration_s = duration_s or (t_step + settling_time_s + lobe_s)
    t = np.arange(0.0, duration_s + 0.5 * dt_s, dt_s)
    if settling_time_s is None or l14_end_m == l14_start_m:
        motion = constant_motion(t, l14_start_m)
    else:
        motion = step_motion(t, l14_start_m, l14_end_m, settling_time_s, t_step, model.proto.cam.tolerance_fraction)
    cam = omega * t
    state = model.kin.solve(cam, motion.l14_m, motion.l14_dot_m_s, motion.l14_ddot_m_s2, omega)
    p_low = model.proto.cylinder.low_pressure_pa
    pressures = integrate_pressures(
        model.proto, t, state.linkage.s, state.linkage.s_dot, cam, -1 if clockwise else 1, p_low + delta_p_pa, p_low
    )
    p = pressures.pressure_pa
    full = model.dyn.solve(state, p, friction=True, inertia=True, joints=not forces_only)
    no_inertia = model.dyn.solve(state, p, friction=True, inertia=False, joints=not forces_only)
    if forces_only:
        no_friction = pressure_only = dataclasses.replace(full, actuator_force_n=np.full_like(t, np.nan))
    else:
        no_friction = model.dyn.solve(state, p, friction=False, inertia=True)
        pressure_only = model.dyn.solve(state, p, friction=False, inertia=False)
    return Analysis(
        speed_rpm=speed_rpm, delta_p_pa=delta_p_pa, settling_time_s=settling_time_s,
        l14_start_m=l14_start_m, l14_end_m=l14_end_m, t_step_s=t_step, t_s=t, cam_angle_rad=cam,
        l14_m=motion.l14_m, l14_dot_m_s=motion.l14_dot_m_s, piston_s_m=state.linkage.s, cylinder_pressure_pa=p,
        actuator_force_n=full.actuator_force_n, actuator_force_no_friction_n=no_friction.actuator_force_n,
        actuator_force_no_inertia_n=no_inertia.actuator_force_n,
        actuator_force_pressure_only_n=pressure_only.actuator_force_n, actuator_band_n=full.actuator_band_n,
        shaft_torque_n_m=full.shaft_torque_n_m, module_torque_n_m=full.module_torque_n_m,
        ideal_torque_n_m=full.ideal_torque_n_m, cam_force_n=full.cam_force_n, joint_forces_n=full.joint_forces_n,
        actuator_flow_m3_s=actuator_flow(model.proto, motion.l14_dot_m_s),
        friction_iterations=max(full.friction_iterations, no_inertia.friction_iterations),
    )


def actuator_flow(proto: Prototype, l14_dot_m_s: np.ndarray) -> np.ndarray:
    """Flow the servo valve must supply to all actuators [m³/s]: cap side when extending, rod side
    (annulus) when retracting."""
    d = proto.dynamics
    cap, annulus = d.actuator_cap_area_m2, d.actuator_rod_area_m2
    area = np.where(l14_dot_m_s >= 0, cap, annulus)
    return d.n_actuators * area * np.abs(l14_dot_m_s)
