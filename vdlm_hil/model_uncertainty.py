"""How far a healthy rig's measurements may lie from the model's predictions, computed for the
parameters in use: one source for the run's judge (the mean force criterion), `vdlm-hil compare`
(its signals' bands) and a live twin's thresholds. Nothing here is fitted to one parameter file:
each part comes from the datasheets ([sensors]), the parameter file, or the model's own state at
that operating point.

- Transducers (`Transducers`): the datasheet accuracies; the force's is that of the four actuator
  transducers on their areas.
- The DAM's friction (`friction_half_band_n`): the model predicts the middle of the friction band
  (the paper's §3.1); a DAM that sticks or slides reads up to the band's half-width off it, the
  model's at that operating point (inverse dynamics with friction, the DAM still), on average over
  a hold, and sample by sample up to `FRICTION_SWING` half-widths (a reversal flips the friction
  across the whole band). A rig whose friction differs from the file's is what `vdlm-hil identify`
  brings the file to.
- The chambers' response (`ChamberResponse`): the actuators' cap and rod chambers with their hoses
  are oil springs (the oil–air bulk modulus at their pressures) carrying the DAM's effective mass.
  The measured force, the chambers' pressure force, follows a change of the load within their
  period and may overshoot it by up to the change (a second-order response, undamped at worst); it
  rings down as Coulomb friction damps a mass on a spring, by four times the friction per cycle
  (`PredictionUncertainty.ring_down_s`).
- The DAM's position at the millisecond scale (`PredictionUncertainty.position_m`): the model takes
  the DAM's position from the Hall reading, smoothed (`vdlm_hil.compare.model.smooth`); what it
  cannot see is the reading's noise left by the smoothing (at the file's sigma bound), the change of
  the Hall's own error over the DAM's travel, and the DAM's deflection on its springs under the
  load's fast part (what the smoothing takes from the model's force), faster than the smoothing.
- Trapped oil (`shut_pressure_per_travel`): a cylinder whose ports are shut is a stiff spring: its
  pressure rises by beta·A_p/V per metre of piston travel (Eq 12 without flow), by beta·|P|/V per
  metre of the DAM (P = −A_p·∂s/∂l14, its pressure coefficient), and it holds the DAM with
  k = beta·P²/V beside the oil springs. What the model cannot see of the DAM's position since the
  ports shut moves the pressure by that much, and the actuator force by |P| times it. How far shut
  a cylinder is: its pressure's rate of return beta·G/V (G the ports' conductance; the check valves
  bound the pressure one way only and do not count) against the oil springs' frequency.
- Valve edges (`VALVE_EDGE_RAD`): the valve plate's timing is assumed ([cylinder]); its edges may lie
  this much shaft angle earlier or later, and the cylinder pressure's rises and falls with them.
- End stops (`stop_contact`): where the Hall places the actuator within its accuracy (and the DAM's
  deflection) of an end stop, the stop may hold the DAM with a force the model, a free DAM, does not
  know, and release it into the chambers' ringing: the force is not judged there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from plant.cylinder_pressure import bulk_modulus, orifice_flow, stroke_phase, valve_areas
from plant.parameters import Prototype
from plant.servo_hydraulics import ServoCircuit

FRICTION_SWING = 2.0
"""Per sample, the measured force may lie this many band half-widths off the model's mid-band force:
a DAM that reverses (a limit cycle in a hold, the end of a move) flips its friction from one edge of
the band to the other, a step of the whole width, which the chambers follow through the oil springs
like a step of the load, past the new edge before friction damps it. A mean over a hold lies within
one half-width (`mean_force_limit_n`)."""
VALVE_EDGE_RAD = math.radians(1.0)
"""Tolerance of the cylinder's valve edges in shaft angle (the timing is assumed, `[cylinder]`)."""
CONDUCTANCE_STEP_PA = 100.0
"""Pressure step of the central difference that gives a port's conductance (a hundredth of the
orifice's laminar transition, 1e4 Pa)."""


@dataclass(frozen=True)
class Transducers:
    """Datasheet accuracy of each measurement ([sensors]), SI units."""

    lvdt_m: float
    hall_m: float  # calibrated accuracy of the actuator's position
    hall_accuracy_fs: float  # the same, a fraction of its full scale
    hall_noise_m: float  # rms of one reading: noise and the step quantisation together
    noise_bound_sigmas: float  # the parameter file's bound on the noise, in rms values
    encoder_rad: float  # accuracy plus half a count
    cylinder_pa: float
    actuator_pa: float
    force_n: float  # the four actuator transducers on their areas (cap and rod of each actuator)

    @classmethod
    def from_prototype(cls, proto: Prototype) -> "Transducers":
        s, d = proto.sensors, proto.dynamics
        act_pa = s.actuator_pressure_accuracy_fs * s.actuator_pressure_range_pa
        noise = s.hall_noise_fs * s.hall_range_m
        return cls(
            lvdt_m=s.lvdt_accuracy_fs * s.lvdt_range_m, hall_m=s.hall_accuracy_fs * s.hall_range_m,
            hall_accuracy_fs=s.hall_accuracy_fs,
            hall_noise_m=math.sqrt(noise**2 + s.hall_resolution_m**2 / 12.0), noise_bound_sigmas=s.noise_bound_sigmas,
            encoder_rad=s.encoder_accuracy_rad + math.pi / s.encoder_counts_per_rev,
            cylinder_pa=s.cylinder_pressure_accuracy_fs * s.cylinder_pressure_range_pa, actuator_pa=act_pa,
            force_n=d.n_actuators * act_pa * (d.actuator_cap_area_m2 + d.actuator_rod_area_m2))


# ---------------------------------------------------------------------------------- friction
def friction_half_band_n(kin, dyn, cam_angle_rad, l14_m, cam_speed_rad_s, pressure_pa, every: int = 1) -> np.ndarray:
    """The model's friction band half-width [N] with the DAM still at each state (inverse dynamics
    with friction), solved on every `every`th sample and interpolated between (it follows the load)."""
    n = np.size(cam_angle_rad)
    idx = np.unique(np.append(np.arange(0, n, every), n - 1))
    still = kin.solve(np.asarray(cam_angle_rad)[idx], np.asarray(l14_m)[idx], 0.0, 0.0, np.asarray(cam_speed_rad_s)[idx])
    band = dyn.solve(still, np.asarray(pressure_pa)[:, idx]).actuator_band_n
    return np.interp(np.arange(n), idx, band)


def mean_force_limit_n(relative: float, model_force_n: float, half_band_n: float, transducers: Transducers) -> dict:
    """The limit of |measured − model| mean actuator force over a hold [N]: the campaign's relative
    part of the model's force, plus an absolute part that holds where the force is small: the
    model's friction band half-width at that operating point (a DAM held at either edge of its band
    reads that much off the mid-band force) and the transducers' accuracy. Trapped oil and the
    chambers' response average out over a hold."""
    friction = float(half_band_n)
    absolute = friction + transducers.force_n
    return {"limit_n": relative * abs(model_force_n) + absolute, "relative": relative, "absolute_n": absolute,
            "friction_n": friction, "transducers_n": transducers.force_n}


# ---------------------------------------------------------------------------------- the chambers
@dataclass(frozen=True)
class ChamberResponse:
    """The actuators' oil springs with the DAM's effective mass, per sample."""

    stiffness_n_m: np.ndarray  # all actuators' chambers together: beta·(A_cap²/V_cap + A_rod²/V_rod)
    natural_frequency_rad_s: np.ndarray

    @property
    def period_s(self) -> np.ndarray:
        return 2 * math.pi / self.natural_frequency_rad_s


def chamber_response(proto: Prototype, l14_m, cap_pressure_pa, rod_pressure_pa, mass_kg) -> ChamberResponse:
    """Oil-spring stiffness and natural frequency of the DAM on its actuators at actuator lengths and
    chamber pressures (absolute; the chambers hold at least the tank's pressure)."""
    c = ServoCircuit.from_prototype(proto)
    v_cap, v_rod = c.volumes_m3(np.asarray(l14_m, dtype=float))
    cap = bulk_modulus(np.maximum(cap_pressure_pa, c.tank_pa), proto.cylinder)
    rod = bulk_modulus(np.maximum(rod_pressure_pa, c.tank_pa), proto.cylinder)
    k = cap * c.cap_area_m2**2 / v_cap + rod * c.rod_area_m2**2 / v_rod
    return ChamberResponse(k, np.sqrt(k / np.asarray(mass_kg, dtype=float)))


def local_range(signal: np.ndarray, half_window: int) -> np.ndarray:
    """Largest minus smallest value within ±half_window samples of each sample."""
    size = 2 * half_window + 1
    return maximum_filter1d(signal, size, mode="nearest") - minimum_filter1d(signal, size, mode="nearest")


def spread_max(value: np.ndarray, half_window: np.ndarray) -> np.ndarray:
    """At each sample the largest `value[k]` of the samples k whose own ±half_window[k] (samples) reaches it."""
    out = np.zeros_like(value, dtype=float)
    for half in np.unique(half_window):
        mine = np.where(half_window == half, value, -np.inf)
        out = np.maximum(out, maximum_filter1d(mine, 2 * int(half) + 1, mode="nearest"))
    return out


# ---------------------------------------------------------------------------------- trapped oil
def shut_pressure_per_travel(proto: Prototype, pressure_pa, piston_s_m) -> np.ndarray:
    """How much a shut cylinder's pressure rises per metre its piston travels into it [Pa/m]:
    beta(p)·A_p/V, V = V_dead + A_p·s (Eq 12 with no flow through the ports)."""
    cyl = proto.cylinder
    volume = cyl.dead_volume_m3 + proto.motor.piston_area_m2 * np.asarray(piston_s_m, dtype=float)
    return bulk_modulus(pressure_pa, cyl) * proto.motor.piston_area_m2 / volume


# ---------------------------------------------------------------------------------- a prediction's uncertainty
@dataclass(frozen=True)
class PredictionUncertainty:
    """Per sample of a prediction (`vdlm_hil.compare.model.Prediction`), how far a healthy rig's
    measurement may lie from it, by part [SI units]; arrays (samples) or (cylinders, samples)."""

    response: ChamberResponse
    ring_down_s: np.ndarray  # how long the measured force may ring after the load's change at each sample
    position_m: np.ndarray  # the DAM's position at the ms scale (amplitude): the Hall's noise and the fast deflection
    sealed: np.ndarray  # (cylinders, samples): 1 shut, 0 open: 1/sqrt(1 + (beta·G/(omega_n·V))²), G of the ports
    trapped_pa: np.ndarray  # (cylinders, samples): each pressure's uncertainty from the DAM's position while shut
    trapped_force_n: np.ndarray  # the actuator force's, all cylinders together
    friction_n: np.ndarray  # how far friction may carry a sample off the mid-band force: FRICTION_SWING half-widths
    piston_travel_m: np.ndarray  # module 0's travel from the Hall's accuracy and the DAM's position
    stop: np.ndarray  # True where the actuator may rest on an end stop (the force is then not the model's)


def prediction_uncertainty(proto: Prototype, pred, delta_p_pa, cap_pressure_pa, rod_pressure_pa,
                           smoothing_coefficients: np.ndarray) -> PredictionUncertainty:
    """The model's own uncertainty along a prediction (module docstring). `pred` holds the model's
    state per sample (a `vdlm_hil.compare.model.Prediction`: t_s, shaft angle and speed, l14, every
    cylinder's pressure, travel s and ∂s/∂l14, the DAM's effective mass, the force, the friction band);
    `smoothing_coefficients` are those of the filter that gave the model its l14 from the Hall
    reading (its value's, centred)."""
    tr = Transducers.from_prototype(proto)
    cyl, motor = proto.cylinder, proto.motor
    t = np.asarray(pred.t_s)
    dt = float(t[1] - t[0])
    n_samples = t.size
    response = chamber_response(proto, pred.l14_m, cap_pressure_pa, rod_pressure_pa, pred.mass_kg)
    half = int(math.ceil(float(np.max(response.period_s)) / dt))
    c = np.asarray(smoothing_coefficients, dtype=float)
    smoothed_force = np.convolve(pred.force_n, c, mode="same")
    fast_load = local_range(pred.force_n - smoothed_force, half)  # what the smoothing takes from the load, peak to peak
    band = np.asarray(pred.friction_band_n, dtype=float)
    # A change of the load within a period rings in the chambers for that period, then loses 4 × the friction per cycle.
    ring_down = response.period_s * (1.0 + local_range(np.asarray(pred.force_n, dtype=float), half) / (4.0 * band))
    noise = tr.noise_bound_sigmas * tr.hall_noise_m  # one reading's bound

    # The cylinders: how far shut, their springs on the DAM.
    p = np.asarray(pred.pressure_pa, dtype=float)
    p_low = cyl.low_pressure_pa
    p_high = p_low + np.asarray(delta_p_pa, dtype=float)
    forward = stroke_phase(pred.shaft_angle_rad, motor.n_pistons, motor.n_lobes, 1)
    phase = np.where(np.asarray(pred.shaft_speed_rad_s) >= 0, forward, np.mod(-forward, 2 * math.pi))
    a_in, a_out = valve_areas(phase, cyl)

    def inflow(q):  # through the ports; the check valves bound the pressure one way only, so they do not open it
        return orifice_flow(a_in, p_high - q, cyl) - orifice_flow(a_out, q - p_low, cyl)

    h = CONDUCTANCE_STEP_PA
    conductance = (inflow(p - h) - inflow(p + h)) / (2 * h)
    per_travel = shut_pressure_per_travel(proto, p, pred.piston_s_m)
    # beta·G/V = per_travel·G/A_p: the pressure's rate of return per unit error, against the springs' frequency
    sealed = 1.0 / np.sqrt(1.0 + (per_travel * conductance / (motor.piston_area_m2 * response.natural_frequency_rad_s)) ** 2)
    coefficient = motor.piston_area_m2 * np.abs(pred.piston_per_l14)  # |P| = A_p·|∂s/∂l14|
    spring = per_travel * np.abs(pred.piston_per_l14)  # a shut cylinder's pressure per metre of the DAM
    stiffness = response.stiffness_n_m + np.sum(sealed * coefficient * spring, axis=0)  # oil springs + shut cylinders
    deflection = fast_load / stiffness

    # Per cylinder, the change of the model's error in the DAM's position since the cylinder shut:
    # the smoothed Hall noise's change over that time, the Hall's own error over the travel, the deflection.
    pad = np.zeros(c.size)
    change_gain = np.array([np.linalg.norm(np.concatenate([c, pad[:d]]) - np.concatenate([pad[:d], c]))
                            for d in range(c.size + 1)])  # rms of y[k] − y[k − d] per rms of the input noise
    index = np.arange(n_samples)
    l14 = np.asarray(pred.l14_m)
    trapped = np.empty_like(p)
    for j in range(p.shape[0]):
        shut = sealed[j] > 0.5
        since = np.maximum.accumulate(np.where(shut, -1, index)) + 1  # first shut sample of the current run
        samples = np.minimum(np.where(shut, index - since, 0), c.size)
        start = np.minimum(since, n_samples - 1)
        change = (noise * change_gain[samples] + 2 * tr.hall_accuracy_fs * np.abs(l14 - l14[start]) + deflection)
        trapped[j] = spring[j] * change * sealed[j]
    position = noise * np.linalg.norm(c) + fast_load / response.stiffness_n_m
    return PredictionUncertainty(
        response=response, ring_down_s=ring_down, position_m=position, sealed=sealed, trapped_pa=trapped,
        trapped_force_n=np.sum(coefficient * trapped, axis=0), friction_n=FRICTION_SWING * band,
        piston_travel_m=np.abs(pred.piston_per_l14[0]) * (tr.hall_m + position),
        stop=stop_contact(proto, l14, tr.hall_m + position) != 0)


# ---------------------------------------------------------------------------------- end stops
def stop_contact(proto: Prototype, l14_m, margin_m) -> np.ndarray:
    """Per sample +1 where the actuator may rest on its extended end stop ([motor] l14_max_m), −1 on
    its retracted one (l14_min_m), 0 elsewhere: the measured length within `margin_m` of it."""
    l14 = np.asarray(l14_m, dtype=float)
    m = proto.motor
    return np.where(l14 >= m.l14_max_m - margin_m, 1, np.where(l14 <= m.l14_min_m + margin_m, -1, 0))
