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
The substeps of one `step` run in one compiled call (`plant.rig_kernel`).

`as_built` (`plant.parameters.AsBuilt`) makes this unit differ from the nominal model: per-lobe
lift errors, a stroke lengthened by a yielding linkage, other friction. Nominal by default.

Plant faults (`set_plant_faults`, the fault layers' `leak`, `stick`, `valve_null`) change the rig while
it runs, outside the compiled kernel: the valve's null shift is added to the command at the valve's
input, the DAM's friction is scaled in the constants the kernel is passed, and the leakage across the
actuators' pistons is one step after the kernel's substeps (`ServoCircuit.leak_across_pistons`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.cylinder_pressure import check_valves, stroke_phase
from plant.dam_dynamics import DamLoadMaps, pistons_at
from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import AsBuilt, ParameterError, Prototype
from plant import rig_kernel as rk
from plant.rig_kernel import A, CAM, FRICTION, L14, LOAD, OK, STUCK, T, V, advance, state_slices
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
    load_force_n: float  # what the mechanism needs from the actuators, DAM friction aside: M·l̈14 + rest
    cylinder_pressure_pa: np.ndarray
    piston_s_m: np.ndarray


class Rig:
    """The simulated rig; see the module docstring."""

    def __init__(self, proto: Prototype, speed_rpm: float = 40.0, delta_p_pa: float = 5e6, l14_m: float | None = None,
                 seed: int = 0, clockwise: bool = True, kin: MotorKinematics | None = None,
                 substep_s: float = DEFAULT_SUBSTEP_S, as_built: AsBuilt | None = None):
        self.proto = proto
        self.kin = kin or MotorKinematics(proto)
        self.maps = DamLoadMaps(self.kin)
        self.circuit = ServoCircuit.from_prototype(proto)
        self.suite = SensorSuite(proto.sensors, seed)
        self.as_built = as_built or AsBuilt()
        self.lift_factor = self._lift_factor(self.as_built)
        self.rotation = -1 if clockwise else 1
        self.p_low = proto.cylinder.low_pressure_pa
        self.set_operating_point(speed_rpm, delta_p_pa)
        self.substep_s = substep_s
        self.locked = False
        """True pins the DAM where it is, as a locking pin on the stand would for constant-displacement
        reference runs: the mechanism's force (`load_force_n`) is then the inverse model's."""
        seal_n, pin_ratio = self._friction_model(delta_p_pa)
        self.seal_n, self.pin_ratio = seal_n * self.as_built.friction_scale, pin_ratio * self.as_built.friction_scale
        n = self.kin.n_modules
        self._slices = state_slices(n)
        self.state = np.zeros(self._slices["coef"].stop)
        """The whole true state in one array (the kernel's); `dam`, `servo`, `cylinder_p`, `piston_s`,
        `piston_v` and `coef` are views of its parts (properties, so that a copy of the rig stays whole)."""
        self.dam[L14] = proto.motor.l14_full_m if l14_m is None else l14_m
        self.dam[STUCK] = 1.0
        phase = stroke_phase(np.array([0.0]), n, self.kin.n_lobes, self.rotation)[:, 0]
        self.cylinder_p[:] = np.where(np.sin(phase) > 0, self.p_high, self.p_low)
        self.servo[:] = initial_state(self.circuit)
        self.friction_factor, self.valve_null, self.piston_leak_m3_s_pa = 1.0, 0.0, 0.0  # no plant fault
        self._args = self._kernel_args()
        self.servo[:] = self._balanced_chambers()

    def _lift_factor(self, as_built: AsBuilt) -> np.ndarray:
        errors = np.asarray(as_built.lobe_lift_errors or (0.0,) * self.kin.n_lobes, dtype=float)
        if errors.size != self.kin.n_lobes:
            where = as_built.source or "as_built"
            raise ParameterError(f"{where} lobe_lift_errors: needs {self.kin.n_lobes} values (one per lobe), got {errors.size}")
        return (1.0 + errors) * (1.0 + as_built.stroke_lengthening)

    def _balanced_chambers(self) -> np.ndarray:
        """Spool centred, the chambers balancing the initial load (the rod side mid-way where the cap side
        can take the rest): the DAM starts at rest wherever the servo can hold it."""
        c, m = self.circuit, self.maps
        pistons_at(self.l14, 0.0, self.cam, self.omega, m.l14_grid, self.kin.lobe_period, self.kin.module_angles,
                   self.lift_factor, m.piston_s, m.piston_s_per_rad, m.pressure_coefficient, m.area_m2, self.piston_s,
                   self.piston_v, self.coef)
        still = np.full((self.kin.n_modules, 1), m.case_pa)
        rest = float(m.load([self.l14], 0.0, self.cam, self.omega, still).rest_n[0]) + self.coef @ (self.cylinder_p - m.case_pa)
        rod = 0.5 * (c.supply_pa + c.tank_pa)
        cap = (rest + rod * c.rod_area_m2) / c.cap_area_m2
        if not c.tank_pa <= cap <= c.supply_pa:  # the cap side at its limit, the rod side takes the rest
            cap = min(max(cap, c.tank_pa), c.supply_pa)
            rod = min(max((cap * c.cap_area_m2 - rest) / c.rod_area_m2, c.tank_pa), c.supply_pa)
        return initial_state(c, cap, rod)

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        """Hold a new shaft speed and pressure difference from now on (the load drive is ideal: a step).
        Friction keeps the ratios measured at construction."""
        if not (speed_rpm >= 0 and delta_p_pa >= 0):
            raise ValueError(f"speed_rpm and delta_p_pa must be >= 0, got {speed_rpm!r}, {delta_p_pa!r}")
        self.omega = float(self.rotation * speed_rpm * 2 * math.pi / 60)
        self.speed_rpm, self.delta_p_pa = float(speed_rpm), float(delta_p_pa)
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

    def _kernel_args(self) -> tuple:
        """The kernel's constants, tables and geometry (see `plant.rig_kernel.advance`)."""
        c, m, cyl = self.circuit, self.maps, self.proto.cylinder
        lo, hi = self.kin.l14_range_m
        k = np.zeros(rk.CONSTANTS)
        for index, value in (
            (rk.PS, c.supply_pa), (rk.PT, c.tank_pa), (rk.GAIN, c.gain), (rk.WN, c.wn), (rk.ZETA, c.zeta),
            (rk.LEAK, c.leakage), (rk.A_CAP, c.cap_area_m2), (rk.A_ROD, c.rod_area_m2), (rk.RETRACTED, c.retracted_l14_m),
            (rk.STROKE, c.stroke_m), (rk.V_CAP0, c.cap_dead_m3), (rk.V_ROD0, c.rod_dead_m3),
            (rk.TRANSITION_SERVO, c.transition_pa), (rk.PERIOD, m.period), (rk.LOBE, self.kin.lobe_period),
            (rk.AREA, m.area_m2), (rk.CASE_PA, m.case_pa), (rk.SEAL_N, self.seal_n * self.friction_factor), (rk.PIN_RATIO, self.pin_ratio * self.friction_factor),
            (rk.STICK_SPEED, STICK_SPEED_M_S), (rk.LO, lo), (rk.HI, hi), (rk.DEAD, cyl.dead_volume_m3),
            (rk.ORIFICE_GAIN, cyl.discharge_coefficient * math.sqrt(2.0 / cyl.density_kg_m3)),
            (rk.IN_MAX, cyl.inlet_area_max_m2), (rk.OUT_MAX, cyl.outlet_area_max_m2), (rk.IN_OPEN, cyl.inlet_open_rad),
            (rk.IN_CLOSE, cyl.inlet_close_rad), (rk.OUT_OPEN, cyl.outlet_open_rad), (rk.OUT_CLOSE, cyl.outlet_close_rad),
            (rk.RAMP, cyl.valve_ramp_rad), (rk.AIR, cyl.air_fraction), (rk.P_REF, cyl.reference_pressure_pa),
            (rk.OIL, cyl.oil_bulk_modulus_pa), (rk.POLY, cyl.polytropic_index), (rk.TRANSITION, cyl.laminar_transition_pa),
            (rk.K_CHECK, check_valves(cyl)[0]), (rk.CRACK, check_valves(cyl)[1]),
        ):
            k[index] = value
        loads = np.stack([m.mass, m.c_ll, m.c_lw, m.c_ww])
        pistons = np.stack([m.pressure_coefficient, m.piston_s, m.piston_s_per_rad])
        return k, m.l14_grid, self.kin.module_angles, self.lift_factor, loads, pistons

    def advance_substeps(self, n: int, h_s: float, command: float) -> None:
        """n substeps of h_s seconds at one valve command (the compiled kernel)."""
        status = advance(n, h_s, command, self.state, *self._args, self.locked, self.omega, self.rotation, self.p_high,
                         self.p_low)
        if status != OK:
            raise RuntimeError(f"rig at t = {self.t:.6f} s: a cylinder pressure step found no solution")

    def set_plant_faults(self, friction_factor: float = 1.0, valve_null: float = 0.0, piston_leak_m3_s_pa: float = 0.0) -> None:
        """Plant faults from now on (module docstring); the defaults are the healthy rig."""
        if friction_factor != self.friction_factor:
            self.friction_factor = float(friction_factor)
            self._args = self._kernel_args()
        self.valve_null, self.piston_leak_m3_s_pa = float(valve_null), float(piston_leak_m3_s_pa)

    def step(self, valve_command: float, dt_s: float) -> None:
        """Advance the true state by dt_s [s] with the servo valve commanded to valve_command (-1 … 1)."""
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        n = max(1, int(math.ceil(dt_s / self.substep_s - 1e-9)))
        command = min(max(float(valve_command), -1.0), 1.0)
        self.advance_substeps(n, dt_s / n, min(max(command + self.valve_null, -1.0), 1.0))
        if self.piston_leak_m3_s_pa:
            self.circuit.leak_across_pistons(self.servo, self.l14, self.piston_leak_m3_s_pa, dt_s)

    dam = property(lambda self: self.state[self._slices["dam"]], doc="the DAM's fields (plant.rig_kernel.DAM_FIELDS)")
    servo = property(lambda self: self.state[self._slices["servo"]], doc="spool, spool rate, cap and rod pressure")
    cylinder_p = property(lambda self: self.state[self._slices["cylinder_p"]], doc="cylinder pressures [Pa]")
    piston_s = property(lambda self: self.state[self._slices["piston_s"]], doc="piston travel [m]")
    piston_v = property(lambda self: self.state[self._slices["piston_v"]], doc="piston speed [m/s]")
    coef = property(lambda self: self.state[self._slices["coef"]], doc="pressure coefficients -A_p·∂s/∂l14 [m²]")
    t = property(lambda self: float(self.dam[T]), doc="time [s]")
    cam = property(lambda self: float(self.dam[CAM]), doc="cam (shaft) angle [rad], unwrapped")
    l14 = property(lambda self: float(self.dam[L14]), doc="actuator length [m]")
    v = property(lambda self: float(self.dam[V]), doc="actuator speed [m/s]")

    def truth(self) -> RigState:
        c = self.circuit
        d = self.dam
        return RigState(self.t, self.cam, self.l14, self.v, float(d[A]), float(self.servo[2]), float(self.servo[3]),
                        float(self.servo[0]), c.force_n(self.servo[2], self.servo[3]), float(d[FRICTION]),
                        bool(d[STUCK]), float(d[LOAD]), self.cylinder_p.copy(), self.piston_s.copy())

    def sensors(self) -> Readings:
        """Raw readings of every sensor at the current time (both actuators see the same chambers)."""
        cap, rod = float(self.servo[2]), float(self.servo[3])
        truth = Truth(cap, rod, cap, rod, float(self.cylinder_p[0]),
                      self.l14 - self.proto.servo.actuator_retracted_l14_m, float(self.piston_s[0]), self.cam)
        return self.suite.read(self.t, truth)


