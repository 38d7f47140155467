"""The model beside the rig during a run: residuals of the measurements against each other and against
the model, and the residual alarms that watch them.

It works on the loop's records as the recorder drains them (`Twin.process`, a batch at a time, its
state carried from batch to batch), off the loop's critical path: in the logger process of a
real-time run, in the recorder's thread otherwise (`vdlm_hil.recording.recorder`). What it decides
reaches the loop's safety as `residual:<what>` alarms (`vdlm_hil.run.safety`).

Residuals (measured − predicted, SI units), each a mean over `WINDOW_S` to take the sensors' noise:

- `cap_pair_pa`, `rod_pair_pa`: actuator 1's cap (rod) pressure − actuator 2's. Both actuators hang
  on the same valve ports through equal hoses: the same pressure, read by two transducers.
- `stroke_m`: the Hall stroke − the stroke the LVDT's piston travel implies at the measured shaft
  angle (the kinematic tables, `plant.dam_dynamics.pistons_at`): (s_LVDT − s(l14_Hall, θ)) / ∂s/∂l14,
  only where |∂s/∂l14| ≥ `MIN_PISTON_PER_L14` (near the top dead centre the piston barely sees the
  linkage; NaN there).
- `cap_flow_m3_s`, `rod_flow_m3_s`: each chamber's oil balance over `FLOW_WINDOW_S`: the volume the
  measured motion and the pressures' compression took (A·Δx + V/beta·Δp) − the volume the valve gave
  at the recorded commands and measured pressures (the valve's flow equation,
  `plant.servo_hydraulics._valve_flows`, the spool following the command with the lag 2ζ/ωn). A
  leak across the pistons and a shifted valve null both break it; a healthy rig's is noise. Time is
  the DAQ's (`daq_t_s`): each command holds from its reading to the next, so the deadlines an overrun
  skips count where the rig ran on through them (a rig node) and not where the loop steps the rig
  (sim). Only windows whose ends both hold fresh readings of the balance's channels, 25–100 ms of the
  DAQ's time apart, with no more than `FLOW_MAX_HOLE` records in a row without them, are judged: a held
  reading is older than its record (compare leaves it out too), and a link that holds the readings back
  holds the commands back as well. Nor where the Hall places the actuator within its accuracy of an end
  stop (the stop takes the motion; the force residual leaves it out alike).

- `force_n` (`ForceBalance`): the actuators' force from the measured cap and rod pressures
  (`plant.servo_hydraulics.actuator_force_n`, the loop's) − the force the linkage needs at the
  measured state, as `vdlm-hil compare` forms it: the Hall stroke and the shaft angle smoothed with
  its centred filter (`vdlm_hil.compare.model.smoothing_kernels`; so the residual of record k is that
  of the sample half the filter's window before it, 10 ms), the five cylinders' pressures by Eq 12
  (`plant.cylinder_pressure.integrate_pressures`) at the Δp the campaign step holds, carried from batch
  to batch (from the last formed sample's pressures; each batch restarts only the integrator's
  two-step history, 0.03 N), the DAM's load tables (`DamLoadMaps.load`: M·l̈14 + the rest, the
  middle of the friction band) and the model's nominal friction: where the smoothed Hall moves faster
  than its noise can make it, the band's half-width (`friction_half_band_n`, on every
  FRICTION_SUBSAMPLE-th sample, held between) against the motion; a still DAM rests anywhere in its
  band, 0 expected. A mean over `FORCE_WINDOW_S`; not formed for SETTLE_LOBES lobe periods after the
  pressures start (compare's start-up), where the Hall places the actuator within its accuracy of an
  end stop, or without the campaign's Δp (`operating_points`). The pistons' travel and speed come
  from the load tables' kinematics (`pistons_at`, the rig's) rather than the linkage solver compare
  runs: the same kinematics (the default run's largest residual per half second against its limit
  alike to two decimals), the force residual's cost 40 % less (measured). A binding DAM (`stick`)
  shows where the DAM must move: its force leaves the band.

Not covered: the cylinder pressure and the shaft encoder (no redundancy without that model).

Thresholds (`thresholds`) come from the datasheets (`vdlm_hil.model_uncertainty.Transducers`, the
source of compare's bands) and the parameter file, the force's from the model's own uncertainty at
each state: the transducers' accuracy on the areas plus the window's mean friction band half-width
(the absolute part of the run's mean force criterion, `mean_force_limit_n`: a DAM held at either
edge of its band reads that far off the middle); an alarm trips when |residual| has exceeded its
threshold for `PERSISTENCE_S` in a row and clears when it has stayed below `CLEAR_FRACTION` of it
as long.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from drivers.daq import CHANNELS
from plant.cylinder_pressure import bulk_modulus, fluid_state, integrate_pressures
from plant.dam_dynamics import DamLoadMaps, pistons_at
from plant.kinematics import MotorKinematics
from plant.parameters import Prototype
from plant.servo_hydraulics import ServoCircuit, _valve_flows, actuator_force_n
from vdlm_hil.compare.model import (FRICTION_SUBSAMPLE, PRESSURE_MAX_STEP_S, PRESSURE_STEP_RAD, CompareModel,
                                    actuator_areas_m2, smoothing_kernels)
from vdlm_hil.compare.scoring import SETTLE_LOBES
from vdlm_hil.model_uncertainty import Transducers, friction_half_band_n, stop_contact

RESIDUALS = ("cap_pair_pa", "rod_pair_pa", "stroke_m", "cap_flow_m3_s", "rod_flow_m3_s", "force_n")
_UNITS = ("Pa", "Pa", "m", "m^3/s", "m^3/s", "N")
LIMITS = ("cap_pair_limit_pa", "rod_pair_limit_pa", "stroke_limit_m", "cap_flow_limit_m3_s", "rod_flow_limit_m3_s",
          "force_limit_n")
"""Each residual's limit at each record, e.g. `cap_pair_limit_pa`."""
RESIDUAL_UNITS = dict(zip(RESIDUALS + LIMITS, _UNITS + _UNITS))
RESIDUAL_DTYPE = np.dtype([("period", "i8"), ("t_s", "f8"), *((name, "f8") for name in RESIDUALS + LIMITS),
                           ("alarm_bits", "u4")])
"""One record per loop record: its period and time, each residual and its limit, and the residual
alarms active (bit k: RESIDUALS[k]); logged as `/residual/twin` (run.mcap) and `/residual/<name>` (run.rrd)."""
ALARM_NAMES = ("residual:cap_pair", "residual:rod_pair", "residual:stroke", "residual:cap_flow", "residual:rod_flow",
               "residual:force")
"""The alarms' names, one per residual (in the events, the console, summary.json, report.html)."""
WINDOW_S = 0.02
"""Mean of the pair and stroke residuals: 20 samples at 1 kHz take the transducers' noise to a fifth."""
FLOW_WINDOW_S = 0.05
"""The oil balance's window: the Hall's 25 µm steps and noise over 50 ms are ~0.8 mm/s of speed."""
PERSISTENCE_S = 0.05
CLEAR_FRACTION = 0.8
MIN_PISTON_PER_L14 = 0.1
"""The stroke residual is formed where the piston moves at least 0.1 mm per mm of the actuator."""
VALVE_FLOW_TOLERANCE = 0.2
"""The valve's flow gain within ±10 % of its rating (assumed: a usual servo valve's tolerance), and as much again for
what the first-order lag misses of the spool in the fastest moves (the default campaign's moves reach 0.9 of a
10 % band: measured)."""
FORCE_WINDOW_S = 0.1
"""Mean of the force residual: half a lobe period at 40 rpm (the load's ripple), the DAM's stick–slip and the
chambers' ringing (a few ms) averaged; a healthy default run's mean stays within 0.64 of its limit (measured)."""
_BALANCE_BITS = sum(1 << CHANNELS.index(name) for name in (
    "actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa", "actuator_stroke_m"))
"""The channels the oil balance reads: a window is judged only where all of them are fresh at both its ends."""
FLOW_MAX_HOLE = 3
"""The most records in a row without fresh readings of the balance's channels that a judged window may hold.
Under the load generator the rig node's frames come every other period (a hole of 1); a link that holds them
back for longer (10–40 ms, seen across processes under load) holds the valve commands back by as long, which
the balance, timing the commands on the readings' clock, would read as tens of l/min."""
L14_STEP_M = 2e-4
"""The one-sided difference of ∂s/∂l14 (the kinematics are smooth: compare's step)."""


@njit(cache=True)
def _valve_rates(spool, u_before, cap, rod, u, hold_before, lag, ps, pt, gain, leak, transition, out_cap, out_rod):
    """Flow into the cap and rod chambers [m³/s] at each sample: the spool follows the commands with a
    first-order lag, command k-1 held for `hold_before[k]` before sample k (`spool` and the last command carried
    in; the spool at the last sample returned)."""
    scratch = np.zeros(4)
    for k in range(u.size):
        h = hold_before[k]
        spool += h / (lag + h) * (u_before - spool)
        _valve_flows(spool, cap[k], rod[k], ps, pt, gain, leak, transition, scratch)
        out_cap[k], out_rod[k] = scratch[2], scratch[3]
        u_before = u[k]
    return spool


@njit(cache=True)
def _pistons_along(l14, l14_dot, angle, omega, grid, lobe, module_angles, lift, s_t, s_theta_t, p_t, area, s, s_dot):
    """Every module's piston travel and speed (modules × samples) along measured states (`pistons_at`)."""
    n_mod = module_angles.size
    one_s, one_v, coef = np.empty(n_mod), np.empty(n_mod), np.empty(n_mod)
    for k in range(l14.size):
        pistons_at(l14[k], l14_dot[k], angle[k], omega[k], grid, lobe, module_angles, lift, s_t, s_theta_t, p_t, area,
                   one_s, one_v, coef)
        s[:, k], s_dot[:, k] = one_s, one_v


class ForceBalance:
    """The force residual (module docstring), its state carried from batch to batch: the records'
    last smoothing window, the cylinder pressures at the last formed sample, the friction band's
    last knot, the residual's window. `operating_points[step]` = (speed [rad/s], Δp [Pa]) the load
    drive holds in each campaign step; without them (None) the residual is not formed."""

    def __init__(self, proto: Prototype, period_s: float, kin: MotorKinematics, maps: DamLoadMaps,
                 operating_points=None):
        self.proto, self.period_s = proto, period_s
        self.model = CompareModel(proto, kin, maps)
        self.points = None if operating_points is None else [(float(w), float(dp)) for w, dp in operating_points]
        self.kernels = smoothing_kernels(period_s)
        self.half = self.kernels[0].size // 2
        self.n_window = max(1, int(round(FORCE_WINDOW_S / period_s)))
        tr = Transducers.from_prototype(proto)
        self.transducers_n, self.hall_m = tr.force_n, tr.hall_m
        # The smoothed Hall's speed that its noise alone reaches (the file's sigma bound through the derivative's weights).
        self.still_m_s = tr.noise_bound_sigmas * tr.hall_noise_m * float(np.linalg.norm(self.kernels[1]))
        self.areas = actuator_areas_m2(proto)
        self.lobe_rad = 2 * math.pi / kin.n_lobes
        self._lift = np.ones(kin.n_lobes)  # the nominal cam
        self._inputs: np.ndarray | None = None  # the last records (angle, stroke, pressures, step), for the smoothing
        self._first = 0  # global index of the first of them
        self._formed = 0  # global index of the next sample to form
        self._carry = None  # (t, s, s_dot, angle, pressure, rotation) at the last formed sample, or None
        self._settled_s = math.inf  # the pressures forget their start from this time on
        self._band = math.nan  # the friction band's last knot
        self._raw = np.zeros(0)  # the last window of raw residuals and bands, up to sample `_formed`
        self._band_tail = np.zeros(0)

    def residual(self, records: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The force residual and its limit at these records (the next ones after the previous call's):
        at record k the mean over `FORCE_WINDOW_S` up to the sample `half` before it (the smoothing's centre)."""
        n = len(records)
        total = self._first + (0 if self._inputs is None else len(self._inputs)) + n
        if self.points is None:
            return np.full(n, np.nan), np.full(n, self.transducers_n)
        fields = ("t_s", "shaft_angle_rad", "actuator_stroke_m", "step", "actuator1_cap_pa", "actuator1_rod_pa",
                  "actuator2_cap_pa", "actuator2_rod_pa")
        new = np.empty(n, [(f, records.dtype[f]) for f in fields])
        for f in fields:
            new[f] = records[f]
        both = new if self._inputs is None else np.concatenate([self._inputs, new])
        h = self.half
        start = max(self._formed, self._first + h)  # the first sample with its whole window on the left
        stop = total - h  # … and on the right
        raw, band = np.zeros(0), np.zeros(0)
        if stop > start and len(both) >= 2 * h + 1:
            raw, band = self._form(both, start - self._first, stop - self._first)
            self._formed = stop
        raw = np.concatenate([self._raw, raw])
        band = np.concatenate([self._band_tail, band])
        first_raw = self._formed - raw.size  # global index of raw[0]
        w = self.n_window
        mean = _trailing_mean(raw, w, min_count=w)
        band_mean = _trailing_mean(band, w)
        # Record g (global) carries the window ending at sample g - h.
        at = np.arange(total - n, total) - h - first_raw
        ok = (at >= 0) & (at < raw.size)
        out, limit = np.full(n, np.nan), np.full(n, self.transducers_n)
        out[ok] = mean[at[ok]]
        limit[ok] += np.nan_to_num(band_mean[at[ok]])
        self._raw, self._band_tail = raw[-(w - 1):] if w > 1 else raw[:0], band[-(w - 1):] if w > 1 else band[:0]
        keep = min(len(both), 2 * h + 1)
        self._inputs, self._first = both[-keep:].copy(), total - keep
        return out, limit

    def _form(self, both: np.ndarray, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw residual and friction band at the buffer's samples a … b-1 (each with h samples either side)."""
        h, model = self.half, self.model
        lo, hi = model.kin.l14_range_m
        part = both[a - h:b + h]
        raw, band = np.full(b - a, np.nan), np.full(b - a, np.nan)
        angle_in = part["shaft_angle_rad"]
        l14_in = part["actuator_stroke_m"] + model.retracted_l14_m()
        if not (np.all(np.isfinite(angle_in)) and np.all(np.isfinite(l14_in))):
            self._carry = None  # the pressures start again after the gap
            return raw, band
        angle, omega, alpha = (np.convolve(angle_in, k, "valid") for k in self.kernels)
        l14, l14_dot, l14_ddot = (np.convolve(l14_in, k, "valid") for k in self.kernels)
        l14 = np.clip(l14, lo, hi)
        mine = both[a:b]
        t, step = mine["t_s"], mine["step"].astype(np.int64)
        # Every piston's travel and speed from the load tables' kinematics (as the rig's): the linkage solver's cost spared.
        m = model.maps
        s, s_dot = np.empty((m.kin.n_modules, b - a)), np.empty((m.kin.n_modules, b - a))
        _pistons_along(l14, l14_dot, angle, omega, m.l14_grid, m.kin.lobe_period, m.kin.module_angles, self._lift,
                       m.piston_s, m.piston_s_per_rad, m.pressure_coefficient, m.area_m2, s, s_dot)
        pressure = np.full(s.shape, np.nan)
        rotation = np.where(omega >= 0, 1, -1)
        cuts = np.flatnonzero((np.diff(step) != 0) | (np.diff(rotation) != 0)) + 1
        for i, j in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [b - a]])):
            pressure[:, i:j] = self._pressures(t[i:j], s[:, i:j], s_dot[:, i:j], angle[i:j], omega[i:j], int(step[i]),
                                               int(rotation[i]))
        good = np.all(np.isfinite(pressure), axis=0) & (t >= self._settled_s)
        good &= stop_contact(self.proto, l14, self.hall_m) == 0  # an end stop takes a force the model does not know
        if not np.any(good):
            return raw, band
        load = model.maps.load(l14[good], l14_dot[good], angle[good], omega[good], pressure[:, good])
        needed = load.force_n(l14_ddot[good])
        # The friction band at every FRICTION_SUBSAMPLE-th sample (global index), held to the next.
        index = np.flatnonzero(good)
        knots = index[(index + (self._first + a)) % FRICTION_SUBSAMPLE == 0]
        held = np.full(b - a, np.nan)
        if knots.size:
            held[knots] = friction_half_band_n(model.kin, model.dyn, angle[knots], l14[knots], omega[knots],
                                               pressure[:, knots])
        held[0] = self._band if not math.isfinite(held[0]) else held[0]
        filled = np.maximum.accumulate(np.where(np.isfinite(held), np.arange(b - a), 0))
        held = held[filled]
        self._band = float(held[-1])
        band[good] = held[good]
        a_cap, a_rod = self.areas
        measured = (actuator_force_n(mine["actuator1_cap_pa"], mine["actuator1_rod_pa"], a_cap, a_rod)
                    + actuator_force_n(mine["actuator2_cap_pa"], mine["actuator2_rod_pa"], a_cap, a_rod))[good]
        moving = np.abs(l14_dot[good]) > self.still_m_s
        friction = np.where(moving, np.sign(l14_dot[good]) * band[good], 0.0)  # still: anywhere in the band
        raw[good] = measured - needed - friction
        return raw, band

    def _pressures(self, t, s, s_dot, angle, omega, step, rotation) -> np.ndarray:
        """The five cylinders' pressures (Eq 12) at these samples of one step and one direction, on from
        the last formed sample's (carried, also into a new step's Δp, as `vdlm-hil compare` carries them),
        or, after a gap or a reversal, from the integrator's start (not judged for SETTLE_LOBES lobes).
        Readings that give Eq 12 no volume or no step (the Hall jumping, a piston placed past its dead
        volume between samples) leave the pressures unknown there (NaN) and start them again after."""
        n = t.size
        if not 0 <= step < len(self.points) or not self.points[step][1] > 0:
            self._carry = None
            return np.full(s.shape, np.nan)
        speed, dp = self.points[step]
        carry = self._carry
        if carry is not None and carry[5] == rotation:  # on from the last formed sample (a new step's Δp from there)
            t, angle = np.concatenate([[carry[0]], t]), np.concatenate([[carry[3]], angle])
            s, s_dot = np.hstack([carry[1][:, None], s]), np.hstack([carry[2][:, None], s_dot])
            p_start, skip = carry[4], 1
        elif n < 2:
            return np.full(s.shape, np.nan)  # a lone sample: the next ones start the integration
        else:
            p_start, skip = None, 0
            self._settled_s = float(t[0]) + SETTLE_LOBES * self.lobe_rad / max(abs(float(np.median(omega))), 1e-3)
        p_low = self.proto.cylinder.low_pressure_pa
        try:
            res = integrate_pressures(self.proto, t, s, s_dot, angle, rotation, p_low + dp, p_low, p_start_pa=p_start,
                                      max_step_s=min(PRESSURE_MAX_STEP_S, PRESSURE_STEP_RAD / max(abs(speed), 1e-6)))
        except (ValueError, RuntimeError):  # no volume or no step for Eq 12 on these readings: start again after them
            self._carry = None
            return np.full(s[:, skip:].shape, np.nan)
        p = res.pressure_pa
        self._carry = (float(t[-1]), s[:, -1].copy(), s_dot[:, -1].copy(), float(angle[-1]), p[:, -1].copy(), rotation)
        return p[:, skip:]


@dataclass(frozen=True)
class Thresholds:
    """What each residual of a healthy rig stays within (SI units): `values` the constant part; the stroke's limit adds the LVDT's and the encoder's accuracy through each sample's
    ∂s/∂l14 and ∂s/∂θ, the flows' `VALVE_FLOW_TOLERANCE` of the valve's flow."""

    values: dict
    lvdt_m: float
    encoder_rad: float


def thresholds(proto: Prototype) -> Thresholds:
    """The residual alarms' thresholds for a parameter file (module docstring)."""
    tr = Transducers.from_prototype(proto)
    s = proto.sensors
    noise_pa = s.actuator_pressure_noise_fs * s.actuator_pressure_range_pa
    pair = 2 * tr.actuator_pa + 2 * s.noise_bound_sigmas * noise_pa / math.sqrt(WINDOW_S * 1e3)
    # The Hall's noise and steps at both ends of the window, each at the file's sigma bound.
    hall_dx = 2 * s.noise_bound_sigmas * tr.hall_noise_m
    circuit = ServoCircuit.from_prototype(proto)
    flow_noise = (circuit.cap_area_m2 * hall_dx + _compression_m3_pa(circuit) * 2 * s.noise_bound_sigmas * noise_pa) / FLOW_WINDOW_S
    values = {"cap_pair_pa": pair, "rod_pair_pa": pair, "stroke_m": tr.hall_m + hall_dx,
              "cap_flow_m3_s": flow_noise, "rod_flow_m3_s": flow_noise, "force_n": tr.force_n}
    return Thresholds(values, tr.lvdt_m, tr.encoder_rad)


def _compression_m3_pa(circuit: ServoCircuit) -> float:
    """The largest chamber's V/beta [m³/Pa] (oil only, the stiffest case for a noisy pressure)."""
    v = max(circuit.volumes_m3(circuit.retracted_l14_m)[0], circuit.volumes_m3(circuit.retracted_l14_m + circuit.stroke_m)[0])
    return v * fluid_state(circuit.supply_pa, *circuit.fluid)[1]


class Twin:
    """Residuals and residual alarms over the loop's records, batch by batch (module docstring)."""

    def __init__(self, proto: Prototype, period_s: float, kin: MotorKinematics | None = None, operating_points=None):
        self.proto = proto
        self.kin = kin or MotorKinematics(proto)
        self.maps = DamLoadMaps(self.kin)
        self.force = ForceBalance(proto, period_s, self.kin, self.maps, operating_points)
        self.circuit = c = ServoCircuit.from_prototype(proto)
        self.period_s = period_s
        self.thresholds = thresholds(proto)
        self._hall_m = Transducers.from_prototype(proto).hall_m
        self._limit = np.array([self.thresholds.values[n] for n in RESIDUALS])
        self._n_mean = max(1, int(round(WINDOW_S / period_s)))
        self._n_flow = max(2, int(round(FLOW_WINDOW_S / period_s)))
        self._needed = max(1, int(math.ceil(PERSISTENCE_S / period_s - 1e-9)))
        self._lag_s = 2 * proto.servo.spool_damping_ratio / proto.servo.spool_natural_frequency_rad_s
        self._spool, self._u_last = 0.0, 0.0
        self._valve = (c.supply_pa, c.tank_pa, c.gain, c.leakage, c.transition_pa)
        self._tail: np.ndarray | None = None  # the last records of the previous batch, for the windows
        self._over = np.zeros(len(RESIDUALS), dtype=np.int64)  # samples in a row beyond (or, active, within) the limit
        self.active = np.zeros(len(RESIDUALS), dtype=bool)
        self.since_s = np.full(len(RESIDUALS), math.nan)  # when each active alarm's residual first left its limit
        n = self.kin.n_modules
        self._s, self._sd, self._coef = np.empty(n), np.empty(n), np.empty(n)
        self._lift = np.ones(self.kin.n_lobes)
        lo, hi = self.kin.l14_range_m
        self._l14_lo, self._l14_hi = lo, hi
        self.retracted_l14_m = proto.servo.actuator_retracted_l14_m

    # ------------------------------------------------------------------ the residuals
    def _piston_s(self, l14: float, cam: float) -> float:
        m = self.maps
        pistons_at(l14, 0.0, cam, 0.0, m.l14_grid, self.kin.lobe_period, self.kin.module_angles, self._lift, m.piston_s,
                   m.piston_s_per_rad, m.pressure_coefficient, m.area_m2, self._s, self._sd, self._coef)
        return float(self._s[0])

    def _stroke_residual(self, stroke, lvdt, angle) -> tuple[np.ndarray, np.ndarray]:
        """Hall − the stroke the LVDT implies, and the LVDT's and encoder's share of its limit, per sample."""
        out, extra = np.full(stroke.size, np.nan), np.full(stroke.size, np.nan)
        lo, hi = self._l14_lo, self._l14_hi
        th = self.thresholds
        for k in range(stroke.size):
            l14 = stroke[k] + self.retracted_l14_m
            if not lo <= l14 <= hi - L14_STEP_M or not math.isfinite(lvdt[k] + angle[k]):
                continue
            s0 = self._piston_s(l14, angle[k])
            slope = (self._piston_s(l14 + L14_STEP_M, angle[k]) - s0) / L14_STEP_M
            if abs(slope) >= MIN_PISTON_PER_L14:
                out[k] = -(lvdt[k] - s0) / slope
                per_rad = abs(self._piston_s(l14, angle[k] + 1e-3) - s0) / 1e-3
                extra[k] = (th.lvdt_m + per_rad * th.encoder_rad) / abs(slope)
        return out, extra

    def _judged(self, both: np.ndarray, t_daq: np.ndarray, w: int) -> np.ndarray:
        """Which oil-balance windows (records k-w … k, for k ≥ w) are judged (module docstring): fresh ends,
        no hole longer than `FLOW_MAX_HOLE`, no end stop, 0.5–2 windows of the DAQ's time."""
        fresh = (both["fresh_mask"].astype(np.int64) & _BALANCE_BITS) == _BALANCE_BITS
        stale = np.cumsum(np.concatenate([[0], ~fresh]))
        h = FLOW_MAX_HOLE
        ends = np.zeros(len(both), dtype=bool)  # the record ends more than h in a row without them
        ends[h:] = stale[h + 1:] - stale[:-h - 1] == h + 1
        stopped = stop_contact(self.proto, both["actuator_stroke_m"] + self.retracted_l14_m, self._hall_m) != 0

        def none_within(flags):
            count = np.concatenate([[0], np.cumsum(flags)])
            return count[w + 1:] == count[:-w - 1]

        span = t_daq[w:] - t_daq[:-w]
        return fresh[w:] & fresh[:-w] & none_within(ends) & none_within(stopped) & (span >= 0.5 * FLOW_WINDOW_S) \
            & (span <= 2 * FLOW_WINDOW_S)

    def residuals(self, records: np.ndarray) -> np.ndarray:
        """The residuals of these records (the next ones after the previous call's); their limits per
        sample in `limits` (records × RESIDUALS)."""
        n = len(records)
        out = np.zeros(n, RESIDUAL_DTYPE)
        out["t_s"], out["period"] = records["t_s"], records["period"]
        if n == 0:
            return out
        tail = self._tail
        both = records if tail is None else np.concatenate([tail, records])
        m = len(both) - n
        cap = 0.5 * (both["actuator1_cap_pa"] + both["actuator2_cap_pa"])
        rod = 0.5 * (both["actuator1_rod_pa"] + both["actuator2_rod_pa"])
        raw = {"cap_pair_pa": both["actuator1_cap_pa"] - both["actuator2_cap_pa"],
               "rod_pair_pa": both["actuator1_rod_pa"] - both["actuator2_rod_pa"]}
        stroke_new, extra_new = self._stroke_residual(records["actuator_stroke_m"], records["piston_travel_m"],
                                                      records["shaft_angle_rad"])
        raw["stroke_m"] = np.concatenate([self._stroke_tail, stroke_new]) if tail is not None else stroke_new
        extra = np.concatenate([self._extra_tail, extra_new]) if tail is not None else extra_new
        limits = np.empty((n, len(RESIDUALS)))
        limits[:] = self._limit
        for name in ("cap_pair_pa", "rod_pair_pa", "stroke_m"):
            out[name] = _trailing_mean(raw[name], self._n_mean)[m:]
        limits[:, 2] += _trailing_mean(extra, self._n_mean)[m:]
        # The oil balance on the DAQ's clock (`daq_t_s`): the rig's time between readings, which an overrun's
        # skipped deadlines stretch on a rig that runs on (can) and not on one the loop steps (sim).
        c = self.circuit
        t_daq = both["daq_t_s"].astype(float)
        hold = np.diff(t_daq, append=np.nan)  # command k held from reading k to reading k+1
        hold = np.where(np.isfinite(hold) & (hold >= 0.0), hold, 0.0)
        u = np.nan_to_num(records["valve_command"])
        rate_cap, rate_rod = np.empty(n), np.empty(n)
        self._spool = _valve_rates(self._spool, self._u_last, cap[m:], rod[m:], u,
                                   hold[m - 1:len(both) - 1] if m else np.concatenate([[0.0], hold[:n - 1]]),
                                   self._lag_s, *self._valve, rate_cap, rate_rod)
        self._u_last = float(u[-1])
        rate_cap = np.concatenate([self._rate_tail[0], rate_cap]) if tail is not None else rate_cap
        rate_rod = np.concatenate([self._rate_tail[1], rate_rod]) if tail is not None else rate_rod
        x = both["actuator_stroke_m"]
        w = self._n_flow
        judged = self._judged(both, t_daq, w) if len(both) > w else None
        for name, p, q, area, sign in (("cap_flow_m3_s", cap, rate_cap * hold, c.cap_area_m2, 1.0),
                                       ("rod_flow_m3_s", rod, rate_rod * hold, c.rod_area_m2, -1.0)):
            res = np.full(len(both), np.nan)
            if len(both) > w:
                volume = c.volumes_m3(0.5 * (x[w:] + x[:-w]) + self.retracted_l14_m)[0 if sign > 0 else 1]
                compliance = volume / bulk_modulus(np.maximum(p[w:], 1e4), self.proto.cylinder)
                given = np.cumsum(np.concatenate([[0.0], q]))
                valve = given[w:len(both)] - given[:len(both) - w]  # commands k-w … k-1 delivered into reading k
                taken = sign * area * (x[w:] - x[:-w]) + compliance * (p[w:] - p[:-w])
                span = t_daq[w:] - t_daq[:-w]
                res[w:] = np.where(judged, (taken - valve) / np.where(judged, span, 1.0), np.nan)
                tolerance = np.zeros(len(both))
                tolerance[w:] = VALVE_FLOW_TOLERANCE * np.abs(valve) / np.where(judged, span, w * self.period_s)
                limits[:, RESIDUALS.index(name)] += tolerance[m:]
            out[name] = res[m:]
        keep = min(len(both), max(self._n_mean, self._n_flow) + 1)
        self._tail = both[-keep:].copy()
        self._stroke_tail = raw["stroke_m"][-keep:].copy()
        self._extra_tail = extra[-keep:].copy()
        self._rate_tail = (rate_cap[-keep:].copy(), rate_rod[-keep:].copy())
        j = RESIDUALS.index("force_n")
        out["force_n"], limits[:, j] = self.force.residual(records)
        self.limits = limits
        for j, name in enumerate(LIMITS):
            out[name] = limits[:, j]
        return out

    # ------------------------------------------------------------------ the alarms
    def process(self, records: np.ndarray) -> tuple[np.ndarray, list[tuple]]:
        """Residuals of these records and the alarms' changes: (residual records, [(name, active, t_s,
        since_s, value, limit), …]) in time order."""
        out = self.residuals(records)
        changes = []
        for j, name in enumerate(RESIDUALS):
            r = out[name]
            for k in range(len(out)):
                v = r[k]
                limit = self.limits[k]
                if not math.isfinite(v):
                    continue
                if not self.active[j]:
                    if abs(v) > limit[j]:
                        self._over[j] += 1
                        if self._over[j] == 1:
                            self.since_s[j] = out["t_s"][k]
                        if self._over[j] >= self._needed:
                            self.active[j], self._over[j] = True, 0
                            changes.append((ALARM_NAMES[j], True, float(out["t_s"][k]), float(self.since_s[j]), float(v),
                                            float(limit[j])))
                    else:
                        self._over[j] = 0
                elif abs(v) < CLEAR_FRACTION * limit[j]:
                    self._over[j] += 1
                    if self._over[j] >= self._needed:
                        self.active[j], self._over[j] = False, 0
                        changes.append((ALARM_NAMES[j], False, float(out["t_s"][k]), float(self.since_s[j]), float(v),
                                        float(limit[j])))
                else:
                    self._over[j] = 0
                if self.active[j]:
                    out["alarm_bits"][k] |= 1 << j
        changes.sort(key=lambda c: c[2])
        return out, changes


def _trailing_mean(x: np.ndarray, n: int, min_count: int = 1) -> np.ndarray:
    """Mean of the last n values at each sample (fewer at the start), NaN ignored (NaN where fewer than
    `min_count` are values)."""
    good = np.isfinite(x)
    s = np.cumsum(np.concatenate([[0.0], np.where(good, x, 0.0)]))
    c = np.cumsum(np.concatenate([[0], good.astype(np.int64)]))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(idx - n, 0)
    count = c[idx] - c[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count >= max(min_count, 1), (s[idx] - s[lo]) / np.maximum(count, 1), np.nan)


class TwinStage:
    """The twin inside the recorder's sink group (`vdlm_hil.recording.recorder.SinkGroup`): residuals
    of each batch to the sinks that take them (`write_residuals`), the alarms' changes to `on_alarm`.
    Picklable until `open` (the logger process builds the model there)."""

    def __init__(self, params_file, period_s: float, operating_points=None):
        self.params_file, self.period_s = str(params_file), period_s
        self.operating_points = operating_points
        self.twin: Twin | None = None
        self.on_alarm = None  # called with each change (name, active, t_s, since_s, value, limit)

    def open(self) -> None:
        from plant.parameters import load_prototype

        self.twin = Twin(load_prototype(self.params_file), self.period_s, operating_points=self.operating_points)

    def process(self, samples: np.ndarray) -> np.ndarray:
        residuals, changes = self.twin.process(samples)
        if self.on_alarm is not None:
            for change in changes:
                self.on_alarm(change)
        return residuals


def residual_summary(residuals: np.ndarray, steps: np.ndarray) -> list[dict]:
    """Per step (the loop records' `step`, one per residual record): each residual's largest |value|,
    its limit there and their ratio, and how long its alarm was active [s] (NaN-free: None where the
    residual was never formed)."""
    out = []
    dt = float(np.median(np.diff(residuals["t_s"]))) if len(residuals) > 1 else 0.0
    for step in sorted(int(k) for k in np.unique(steps) if k >= 0):
        r = residuals[steps == step]
        row = {"step": step + 1}
        for j, (name, limit) in enumerate(zip(RESIDUALS, LIMITS)):
            ratio = np.abs(r[name]) / r[limit]
            if not np.any(np.isfinite(ratio)):
                row[name] = None
                continue
            k = int(np.nanargmax(ratio))
            row[name] = {"max_abs": float(abs(r[name][k])), "limit": float(r[limit][k]), "max_ratio": float(ratio[k]),
                         "alarm_s": float(np.sum((r["alarm_bits"] >> j) & 1) * dt), "alarm": ALARM_NAMES[j]}
        out.append(row)
    return out


def operating_points(steps) -> list[tuple[float, float]]:
    """(speed [rad/s], Δp [Pa]) per campaign step (each with `speed_rpm` and `delta_p_pa`): what the
    load drive holds, for the force residual."""
    return [(st.speed_rpm * 2 * math.pi / 60, st.delta_p_pa) for st in steps]


def recompute(records: np.ndarray, proto: Prototype, period_s: float, batch: int = 50, points=None) -> np.ndarray:
    """The residuals the run's twin formed, recomputed from its records (the same batches' worth);
    `points`: the campaign's `operating_points` (without them no force residual)."""
    twin = Twin(proto, period_s, operating_points=points)
    return np.concatenate([twin.process(records[k:k + batch])[0] for k in range(0, max(len(records), 1), batch)]) \
        if len(records) else np.zeros(0, RESIDUAL_DTYPE)


def summary_lines(rows: list[dict]) -> list[str]:
    """The per-step residual summary as text lines (the end of `vdlm-hil compare`)."""
    lines = ["residuals (the twin; largest |residual| / its limit per step, alarm time):"]
    for row in rows:
        parts = []
        for name in RESIDUALS:
            v = row.get(name)
            parts.append(f"{name} —" if v is None else
                         f"{name} {v['max_ratio']:.2f}" + (f" ALARM {v['alarm_s']:.2f} s" if v["alarm_s"] > 0 else ""))
        lines.append(f"  step {row['step']}: " + ", ".join(parts))
    return lines
