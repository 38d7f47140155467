"""The model re-run under a run's measured conditions, for `vdlm-hil compare`.

Inputs are what the rig measured (shaft angle and speed, the actuator length from the Hall stroke)
and what the campaign held (Δp). The model predicts the instrumented cylinder's piston travel
(module 0) and pressure, and the actuator force the mechanism needs:

- kinematics (`MotorKinematics.solve`) along the measured l14 and shaft angle;
- the five cylinder pressures (`integrate_pressures`, Eq 12) in chunks, each starting from the
  previous chunk's end, so that memory stays bounded on long runs and Δp may change per step; the
  integration step is set by shaft angle (`PRESSURE_STEP_RAD`);
- the force from the DAM load tables (`DamLoadMaps`, the frictionless balances): F = M·l̈14 + rest.
  That is the middle of the friction band, the paper's §3.1 convention; the band's half-width comes
  from the balances with friction (`InverseDynamics`) at the DAM held still, on a subsample.

The Hall stroke is quantised (25 µm) and noisy, the encoder angle counted in 0.1° steps: both are
smoothed by a Savitzky–Golay filter (centred, no lag) that also gives their derivatives.

`simulated_record` produces a run's samples with the run's own loop (`ControlLoop` on the `sim`
backend) under a proportional controller, for tests and benchmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_coeffs, savgol_filter

from plant.cylinder_pressure import DEFAULT_MAX_STEP_S, integrate_pressures
from plant.dam_dynamics import DamLoadMaps
from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import AsBuilt, Prototype
from vdlm_hil.compare.records import CompareError
from vdlm_hil.model_uncertainty import friction_half_band_n
from vdlm_hil.run.estimator import DisplacementMap

SMOOTHING_WINDOW_S = 0.021
"""Savitzky–Golay window for the Hall stroke and the encoder angle: ~20 samples at 1 kHz, a few
quantisation steps of the Hall sensor; the DAM's limit cycle (tens of ms) passes."""
PRESSURE_CHUNK_S = 5.0
"""Cylinder pressures are integrated in chunks of this length (arrays of 5 × 250 000 fine steps)."""
PRESSURE_STEP_RAD = DEFAULT_MAX_STEP_S * 96.0 * 2 * math.pi / 60
"""Shaft angle per integration step of the cylinder pressures: that of the integrator's default step
at 96 rpm, where it is within 15 kPa of converged (plant.cylinder_pressure); at 40 rpm a 48 µs step,
within 18 kPa of the default 20 µs (measured), 2.7× faster."""
PRESSURE_MAX_STEP_S = 1e-4
FRICTION_SUBSAMPLE = 20
"""The friction band is solved on every 20th sample (it follows the load, which varies per lobe)."""


@dataclass(frozen=True)
class ModelInputs:
    """The measured conditions on a uniform time base (arrays of one length, SI units)."""

    t_s: np.ndarray
    shaft_angle_rad: np.ndarray  # counter-clockwise positive, unwrapped
    l14_m: np.ndarray
    delta_p_pa: np.ndarray  # held by the load drive (campaign), per sample

    @property
    def dt_s(self) -> float:
        return float(self.t_s[1] - self.t_s[0])


@dataclass(frozen=True)
class Prediction:
    """What the model predicts on the inputs' time base."""

    t_s: np.ndarray
    shaft_angle_rad: np.ndarray  # smoothed
    shaft_speed_rad_s: np.ndarray
    l14_m: np.ndarray  # smoothed
    l14_dot_m_s: np.ndarray
    l14_ddot_m_s2: np.ndarray
    piston_s_m: np.ndarray  # every module's piston travel (modules, samples); module 0 is instrumented
    piston_per_l14: np.ndarray  # every module's ∂s/∂l14: how an error of the actuator's position moves it
    pressure_pa: np.ndarray  # every module's cylinder pressure (modules, samples), absolute
    mass_kg: np.ndarray  # the DAM's effective mass
    force_n: np.ndarray  # all actuators together, positive extending, mid-band
    friction_band_n: np.ndarray  # half-width of the friction band around force_n

    @property
    def piston_travel_m(self) -> np.ndarray:
        """The instrumented cylinder's (module 0)."""
        return self.piston_s_m[0]

    @property
    def cylinder_pa(self) -> np.ndarray:
        """The instrumented cylinder's (module 0)."""
        return self.pressure_pa[0]


def _window(dt_s: float, window_s: float) -> int:
    """The smoothing's window in samples: odd, at least 5."""
    return max(5, int(round(window_s / dt_s)) | 1)


def smoothing_coefficients(dt_s: float, window_s: float = SMOOTHING_WINDOW_S) -> np.ndarray:
    """The smoothing's weights for its value (centred): what it leaves of the Hall's noise follows from them."""
    return savgol_coeffs(_window(dt_s, window_s), 3)


def smoothing_kernels(dt_s: float, window_s: float = SMOOTHING_WINDOW_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The smoothing's convolution weights for its value, first and second derivative: `smooth` away
    from the record's ends is `np.convolve(x, weights, "valid")` (the live twin's, a batch at a time)."""
    n = _window(dt_s, window_s)
    return tuple(savgol_coeffs(n, 3, deriv=d, delta=dt_s) for d in (0, 1, 2))


def smooth(x: np.ndarray, dt_s: float, window_s: float = SMOOTHING_WINDOW_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value, first and second derivative of a sampled signal by a centred Savitzky–Golay fit (cubic)."""
    n = _window(dt_s, window_s)
    if x.size < n:
        raise CompareError(f"need at least {n} samples ({window_s:g} s) to compare, got {x.size}")
    return tuple(savgol_filter(x, n, 3, deriv=d, delta=dt_s, mode="interp") for d in (0, 1, 2))


class CompareModel:
    """The prototype's model, built once (cam synthesis, load tables) and run on many records."""

    def __init__(self, proto: Prototype, kin: MotorKinematics | None = None, maps: DamLoadMaps | None = None):
        self.proto = proto
        self.kin = kin or MotorKinematics(proto)
        self.maps = maps or DamLoadMaps(self.kin)
        self.dyn = InverseDynamics(self.kin)
        self.map = DisplacementMap(self.kin)

    # ------------------------------------------------------------------ displacement
    def fraction(self, l14_m) -> np.ndarray:
        """Fractional displacement at actuator lengths, from the loop's table (`DisplacementMap`), clamped to the end stops."""
        return np.interp(l14_m, self.map.l14_m, self.map.fraction)

    def l14_at(self, fraction) -> np.ndarray:
        """Actuator length giving a fractional displacement (the table read backwards; stroke falls with l14)."""
        return np.interp(fraction, self.map.fraction[::-1], self.map.l14_m[::-1])

    def retracted_l14_m(self) -> float:
        return self.proto.servo.actuator_retracted_l14_m

    # ------------------------------------------------------------------ the prediction
    def predict(self, inputs: ModelInputs) -> Prediction:
        dt = inputs.dt_s
        angle, omega, alpha = smooth(inputs.shaft_angle_rad, dt)
        lo, hi = self.kin.l14_range_m
        l14, l14_dot, l14_ddot = smooth(inputs.l14_m, dt)
        l14 = np.clip(l14, lo, hi)
        state = self.kin.solve(angle, l14, l14_dot, l14_ddot, omega, alpha)
        s, s_dot = state.linkage.s, state.linkage.s_dot
        pressure = measured_pressures(self.proto, inputs.t_s, s, s_dot, angle, omega, inputs.delta_p_pa)
        load = self.maps.load(l14, l14_dot, angle, omega, pressure)
        band = friction_half_band_n(self.kin, self.dyn, state.cam_angle, state.l14, state.cam_speed, pressure,
                                    FRICTION_SUBSAMPLE)
        return Prediction(
            t_s=inputs.t_s, shaft_angle_rad=angle, shaft_speed_rad_s=omega, l14_m=l14, l14_dot_m_s=l14_dot,
            l14_ddot_m_s2=l14_ddot, piston_s_m=s, piston_per_l14=self._piston_sensitivity(angle, l14, s),
            pressure_pa=pressure, mass_kg=load.mass_kg, force_n=load.force_n(l14_ddot), friction_band_n=band,
        )

    def _piston_sensitivity(self, angle, l14, s, dl_m: float = 2e-4):
        """Every piston's ∂s/∂l14 by a one-sided difference (a 0.2 mm step: the kinematics are smooth)."""
        lo, hi = self.kin.l14_range_m
        step = np.where(l14 + dl_m <= hi, dl_m, -dl_m)
        return (self.kin.solve(angle, l14 + step).linkage.s - s) / step


def measured_pressures(proto: Prototype, t, s, s_dot, angle, omega, delta_p) -> np.ndarray:
    """Eq 12 for the five cylinders along measured conditions (arrays on `t`; `omega` and `delta_p` per
    sample), in chunks split where Δp or the direction changes, each chunk starting from the previous
    one's end, so memory stays bounded and a Δp step of the load drive carries the pressures over."""
    p_low = proto.cylinder.low_pressure_pa
    rotation = np.where(omega >= 0, 1, -1)
    change = np.flatnonzero((np.diff(delta_p) != 0) | (np.diff(rotation) != 0)) + 1
    per_chunk = max(2, int(PRESSURE_CHUNK_S / (t[1] - t[0])))
    bounds = sorted(set(change.tolist()) | set(range(0, t.size, per_chunk)) | {t.size})
    out = np.empty_like(s)
    p_start = None
    for a, b in zip(bounds[:-1], bounds[1:]):
        # Each chunk overlaps the next by one sample, so the pressures carry over.
        end = min(b + 1, t.size)
        if end - a < 2:
            out[:, a:end] = out[:, a - 1:a] if p_start is None else p_start[:, None]
            continue
        if not delta_p[a] > 0:
            raise CompareError(f"Δp must be > 0 at t = {t[a]:.3f} s, got {delta_p[a]!r} Pa")
        speed = max(float(np.max(np.abs(omega[a:end]))), 1e-6)
        res = integrate_pressures(proto, t[a:end], s[:, a:end], s_dot[:, a:end], angle[a:end], int(rotation[a]),
                                  p_low + float(delta_p[a]), p_low, p_start_pa=p_start,
                                  max_step_s=min(PRESSURE_MAX_STEP_S, PRESSURE_STEP_RAD / speed))
        out[:, a:end] = res.pressure_pa
        p_start = res.pressure_pa[:, -1]
    return out


# ---------------------------------------------------------------------------------- a simulated run
@dataclass(frozen=True)
class SimStep:
    """One campaign step of a simulated run."""

    speed_rpm: float
    delta_p_pa: float
    displacement: float  # fractional setpoint, 0.5 … 1
    duration_s: float


def actuator_areas_m2(proto: Prototype) -> tuple[float, float]:
    """Cap and rod (annulus) area of one actuator [m²]."""
    return proto.dynamics.actuator_cap_area_m2, proto.dynamics.actuator_rod_area_m2


def simulated_record(model: CompareModel, steps: list[SimStep], seed: int = 0, as_built: AsBuilt | None = None,
                     gain_per_m: float = 150.0, period_s: float = 1e-3, clockwise: bool = True):
    """A run on the simulated rig: the run's own loop (`ControlLoop`) on the `sim` backend, with a
    proportional controller on the Hall position (`gain_per_m` per metre of l14 error, no integral)
    and the standard alarms: (records of SAMPLE_DTYPE, events, metadata)."""
    from drivers.daq import Readiness, Status
    from drivers.sim import SimDaq
    from plant.rig import Rig
    from vdlm_hil.parameter_file import sha256
    from vdlm_hil.run.controller import PiController, PiGains, hold_reference
    from vdlm_hil.run.estimator import Estimator
    from vdlm_hil.run.loop import ControlLoop, LoopConfig, Outcome
    from vdlm_hil.run.safety import CONTROL_CHANNELS, Safety, SafetyConfig
    from vdlm_hil.run.samples import Event, EventKind, EventLog, SampleRing

    proto = model.proto
    first = steps[0]
    rig = Rig(proto, first.speed_rpm, first.delta_p_pa, float(model.l14_at(first.displacement)), seed=seed,
              clockwise=clockwise, kin=model.kin, as_built=as_built)
    counts = [int(round(st.duration_s / period_s)) for st in steps]
    est = Estimator(model.kin, model.map)
    events, ring = EventLog(), SampleRing(sum(counts) + 1)
    safety = Safety(SafetyConfig(), est, events, period_s)
    daq = SimDaq(rig, period_s)
    loop = ControlLoop(daq, est, safety, PiController(PiGains(gain_per_m, 0.0), period_s), ring, events,
                       LoopConfig(period_s))
    with daq:
        if daq.activate(Readiness(CONTROL_CHANNELS)) is not Status.SUCCESS:
            raise RuntimeError(f"the simulated rig did not start: {daq.reason}")
        for index, (st, n) in enumerate(zip(steps, counts)):
            daq.set_operating_point(st.speed_rpm, st.delta_p_pa)
            events.append(Event(loop.k * period_s, EventKind.PHASE, f"step {index}: {st.speed_rpm:g} rpm, "
                                f"{st.delta_p_pa:g} Pa, {st.displacement:g}", step=index))
            result = loop.run_step(hold_reference(float(model.l14_at(st.displacement)), n), index)
            if result.outcome is not Outcome.COMPLETED:
                break
    events.append(Event(loop.k * period_s, EventKind.STOP, str(result)))
    metadata = {
        "backend": "sim", "seed": seed, "parameters": str(proto.source), "parameters_sha256": sha256(proto.source),
        "clockwise": clockwise,
        "as_built": None if as_built is None else {"lobe_lift_errors": list(as_built.lobe_lift_errors),
                                                    "stroke_lengthening": as_built.stroke_lengthening,
                                                    "friction_scale": as_built.friction_scale},
        "campaign": {"steps": [{"speed_rpm": st.speed_rpm, "delta_p_pa": st.delta_p_pa, "displacement": st.displacement,
                                "duration_s": st.duration_s} for st in steps]},
    }
    return ring.buffer[:ring.count].copy(), events.all(), metadata
