"""The simulated test stand: the motor turning at a held speed and pressure difference, the DAM as
one degree of freedom driven by the servo-hydraulic circuit, and the stand's sensors.

The caller owns time: `step(valve_command, dt_s)` advances the true state in substeps; `sensors()`
gives the raw readings with their timestamp; `truth()` the true state, for tests.

Each substep: servo valve and actuator chambers (`plant.servo_hydraulics`) → hydraulic force;
the DAM's required force M·l̈ + rest from the tabulated balances (`plant.dam_dynamics`, with the
five cylinders' pressures); DAM friction with stick (Karnopp): the actuator's O-rings (Eq 41) plus
pin friction taken proportional to the load, its ratio measured on the inverse model (Eq 39) at
construction; semi-implicit Euler on l14 with inelastic end stops; then the cylinder pressures by
one backward-Euler step (Eq 12) at the new state (piston travel and speed from the same tables).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.cylinder_pressure import pressure_step, stroke_phase
from plant.dam_dynamics import DamLoadMaps
from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import Prototype
from plant.sensors import Readings, SensorSuite, Truth
from plant.servo_hydraulics import ServoCircuit, initial_state

STICK_SPEED_M_S = 1e-5
"""Below this actuator speed the DAM sticks if friction can hold the net force."""
DEFAULT_SUBSTEP_S = 1e-4
"""Substep: a tenth of the actuators' oil-spring period (~3 ms at 340 Hz) over 2·pi."""


@dataclass(frozen=True)
class RigState:
    """True state of the rig at one instant, SI units, pressures absolute."""

    t_s: float
    cam_angle_rad: float
    l14_m: float
    l14_dot_m_s: float
    l14_ddot_m_s2: float
    cap_pressure_pa: float
    rod_pressure_pa: float
    spool: float
    hydraulic_force_n: float
    friction_force_n: float
    stuck: bool
    cylinder_pressure_pa: np.ndarray
    piston_s_m: np.ndarray


class Rig:
    """The simulated rig; see the module docstring."""

    def __init__(self, proto: Prototype, speed_rpm: float = 40.0, delta_p_pa: float = 5e6, l14_m: float | None = None,
                 seed: int = 0, clockwise: bool = True, kin: MotorKinematics | None = None,
                 substep_s: float = DEFAULT_SUBSTEP_S):
        self.proto = proto
        self.kin = kin or MotorKinematics(proto)
        self.maps = DamLoadMaps(self.kin)
        self.circuit = ServoCircuit.from_prototype(proto)
        self.suite = SensorSuite(proto.sensors, seed)
        self.omega = (-1.0 if clockwise else 1.0) * speed_rpm * 2 * math.pi / 60
        self.rotation = -1 if clockwise else 1
        self.p_low = proto.cylinder.low_pressure_pa
        self.p_high = self.p_low + delta_p_pa
        self.substep_s = substep_s
        self.t = 0.0
        self.cam = 0.0
        self.l14 = proto.motor.l14_full_m if l14_m is None else l14_m
        self.v = 0.0
        self.a = 0.0
        self.seal_n, self.pin_ratio = self._friction_model(delta_p_pa)
        phase = stroke_phase(np.array([self.cam]), self.kin.n_modules, self.kin.n_lobes, self.rotation)[:, 0]
        self.cylinder_p = np.where(np.sin(phase) > 0, self.p_high, self.p_low)
        self.piston_s = self.kin.solve(self.cam, self.l14).linkage.s[:, 0]
        load = self._load()
        # Chambers start balancing the initial load (rod side mid-way), so the DAM starts at rest.
        rod = 0.5 * (self.circuit.supply_pa + self.circuit.tank_pa)
        cap = (load.rest_n[0] + rod * self.circuit.rod_area_m2) / self.circuit.cap_area_m2
        cap = min(max(cap, self.circuit.tank_pa), self.circuit.supply_pa)
        self.servo = initial_state(self.circuit, cap, rod)
        self.friction = 0.0
        self.stuck = True

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        """Hold a new shaft speed and pressure difference from now on (the load drive is ideal: a step).
        Friction keeps the ratios measured at construction."""
        if not (speed_rpm >= 0 and delta_p_pa >= 0):
            raise ValueError(f"speed_rpm and delta_p_pa must be >= 0, got {speed_rpm!r}, {delta_p_pa!r}")
        self.omega = float(self.rotation * speed_rpm * 2 * math.pi / 60)
        self.p_high = self.p_low + float(delta_p_pa)

    def _friction_model(self, delta_p_pa):
        """O-ring force of the actuators and the ratio of DAM pin friction to load, from the inverse
        model at 100 % and 50 % over one lobe (the half-width of its friction band, seals removed)."""
        dyn = InverseDynamics(self.kin)
        cam = -np.arange(64) * self.kin.lobe_period / 64
        phase = stroke_phase(cam, self.kin.n_modules, self.kin.n_lobes, self.rotation)
        pressure = np.where(np.sin(phase) > 0, self.p_low + delta_p_pa, self.p_low)
        band, load = [], []
        for l14 in (self.proto.motor.l14_full_m, self.proto.motor.l14_half_m):
            st = self.kin.solve(cam, l14, 0.0, 0.0, self.omega)
            bal = dyn.solve(st, pressure)
            band.append(bal.actuator_band_n - dyn.actuator_seal_n)
            load.append(np.abs(dyn.solve(st, pressure, friction=False).actuator_force_n))
        return dyn.actuator_seal_n, float(np.mean(band) / np.mean(load))

    def _load(self):
        return self.maps.load(np.array([self.l14]), np.array([self.v]), np.array([self.cam]), np.array([self.omega]),
                              self.cylinder_p[:, None])

    def step(self, valve_command: float, dt_s: float) -> None:
        """Advance the true state by dt_s [s] with the servo valve commanded to valve_command (-1 … 1)."""
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        n = max(1, int(math.ceil(dt_s / self.substep_s - 1e-9)))
        h = dt_s / n
        for _ in range(n):
            self._substep(float(valve_command), h)

    def _substep(self, command, h):
        c = self.circuit
        c.step(self.servo, command, self.l14, self.v, h, substeps=1)
        hydraulic = c.force_n(self.servo[2], self.servo[3])
        load = self._load()
        mass, rest = float(load.mass_kg[0]), float(load.rest_n[0])
        net = hydraulic - rest
        limit = self.seal_n + self.pin_ratio * abs(rest)
        if abs(self.v) < STICK_SPEED_M_S and abs(net) <= limit:
            self.v, self.a, self.friction, self.stuck = 0.0, 0.0, net, True
        else:
            direction = math.copysign(1.0, self.v if abs(self.v) >= STICK_SPEED_M_S else net)
            self.friction = -direction * limit
            self.a = (net + self.friction) / mass
            v_new = self.v + self.a * h
            if self.v != 0.0 and v_new * self.v < 0.0:
                v_new = 0.0  # friction stops the DAM; the next substep decides whether it sticks
            self.v, self.stuck = v_new, False
        self.l14 += self.v * h
        lo, hi = self.kin.l14_range_m
        if not lo <= self.l14 <= hi:
            self.l14 = min(max(self.l14, lo), hi)
            self.v = 0.0  # inelastic end stop
        self.t += h
        self.cam += self.omega * h
        self.piston_s, s_dot = self.maps.pistons(self.l14, self.v, self.cam, self.omega)
        phase = stroke_phase(np.array([self.cam]), self.kin.n_modules, self.kin.n_lobes, self.rotation)[:, 0]
        self.cylinder_p = pressure_step(self.proto.cylinder, self.proto.motor.piston_area_m2, self.cylinder_p,
                                        self.piston_s, s_dot, phase, h, self.p_high, self.p_low)

    def truth(self) -> RigState:
        c = self.circuit
        return RigState(self.t, self.cam, self.l14, self.v, self.a, float(self.servo[2]), float(self.servo[3]),
                        float(self.servo[0]), c.force_n(self.servo[2], self.servo[3]), self.friction, self.stuck,
                        self.cylinder_p.copy(), self.piston_s.copy())

    def sensors(self) -> Readings:
        """Raw readings of every sensor at the current time (both actuators see the same chambers)."""
        cap, rod = float(self.servo[2]), float(self.servo[3])
        truth = Truth(cap, rod, cap, rod, float(self.cylinder_p[0]),
                      self.l14 - self.proto.servo.actuator_retracted_l14_m, float(self.piston_s[0]), self.cam)
        return self.suite.read(self.t, truth)


