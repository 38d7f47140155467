"""Measurements against the model: `vdlm-hil compare`.

A `Record` is what was measured, on its own time base, SI units: a run's samples (SAMPLE_DTYPE) with
the campaign that held Δp and speed, or an external CSV (`vdlm_hil.compare.csv_input`). `compare` re-runs
the model under the measured conditions (`vdlm_hil.compare.model`), aligns, resamples and scores:

- Common base: a uniform grid at the record's median sample period; channels interpolated linearly.
- Alignment: the model runs on the measured shaft angle where there is one (aligned by angle);
  without one it assumes the shaft at angle 0 at the record's start, turning at the campaign's
  speed. Either way a lag τ (measured(t) ≈ model(t − τ)) is then sought by normalised
  cross-correlation of a reference signal (piston travel, else cylinder pressure, else force) within
  ±half a lobe period: the signals repeat every lobe, so without an angle τ is only known modulo
  the lobe period. The correlation at the peak is the confidence; below `MIN_CONFIDENCE` the
  record is reported as not aligned and no lag is applied.
- Per signal: mean difference (absolute and % of the model's RMS value: its mean where it keeps
  one sign, and still meaningful where it changes sign), peak difference (absolute and % of the
  model's peak), RMSE, NRMSE (RMSE over the
  model's range), max error, correlation; per revolution and per cam lobe (the lobe facing the
  instrumented cylinder, module 0); a tolerance band in the Simulink Data Inspector's sense:
  tolerance = max(abs + the model's own uncertainty at that sample, rel·|model|), widened in time
  by ±time (the band's upper edge is the largest model + tolerance within ±time of a sample, the
  lower the smallest; for the force also the model's range within ±time, `Tolerance.overshoot`,
  for as long as friction takes to damp it, `Tolerance.ring_s`); the default parts are those of
  `vdlm_hil.model_uncertainty` for the parameter file in use (`default_tolerances`); and a spike check:
  a measured sample is a spike when it steps away from the previous sample and back at the next
  (the two steps of opposite sign), each step larger than `SPIKE_FACTOR` times the model's largest
  step from one sample to the next within ±time, plus twice the tolerance (the error of two
  samples). A steep measured edge steps once, a spike twice. The widening lets a steep edge come a little
  early or late; on a steep model peak it would also swallow a spike in the measurement, which the
  spike check catches. It looks at one-sample glitches (a DAQ's bad sample); an excursion two or
  more samples wide is judged by the band alone. A signal passes when every compared sample lies inside the band
  and no step is a spike. Beside the verdict stands the peak difference (largest |measured −
  model| at one time, without the widening) and exact counts of the samples outside.
- Only measurements against the model's prediction of them are compared: the displacement
  against its setpoint is the controller's tracking (`vdlm-hil run` judges it per step), not a
  model comparison. The displacement is checked by an independent measurement: the instrumented
  cylinder's piston travel (LVDT) against the model's travel at the Hall's actuator length, whose
  per-lobe range is the stroke, hence the displacement.
- The first two lobe periods are left out: the model's cylinder pressures start from a guess and
  forget it within one stroke (`plant.analysis` does the same); so is the last smoothing window.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d
from scipy.signal import correlate

from plant.servo_hydraulics import actuator_force_n
from vdlm_hil.compare.model import (SMOOTHING_WINDOW_S, CompareModel, ModelInputs, Prediction, actuator_areas_m2,
                                    smoothing_coefficients)
from vdlm_hil.compare.records import CompareError, Record
from vdlm_hil.model_uncertainty import (FRICTION_SWING, VALVE_EDGE_RAD, Transducers, local_range, prediction_uncertainty,
                                        spread_max)
from vdlm_hil.parameter_file import identity

SIGNALS = ("piston_travel_m", "cylinder_pa", "force_n")
"""Compared signals, in the rows of the paper's Fig 8 (the cap/rod pressures' row has no model of its
own; the displacement's row shows the controller's tracking, judged by `vdlm-hil run`, not here)."""
UNITS = {"piston_travel_m": "m", "cylinder_pa": "Pa", "force_n": "N"}
REFERENCE_SIGNALS = ("piston_travel_m", "cylinder_pa", "force_n")
MIN_CONFIDENCE = 0.7
"""Peak normalised correlation below which an alignment is not trusted (a lobe-periodic signal
against its model correlates > 0.95; noise against it a few hundredths)."""
SETTLE_LOBES = 2
SPIKE_FACTOR = 1.0
"""A spike's two steps must each exceed this times the model's largest step within ±time (plus twice
the tolerance). Measured on the default run: no pair of opposite measured steps of the cylinder
pressure comes within 0.31 MPa of that allowance (nor in runs at 100, 75 and 50 % of
`simulated_record`); a 20 MPa one-sample spike on the model's largest peak exceeds it by 3.2 MPa."""
LOBE_PERIODIC_SIGMAS = 4.0
"""A per-lobe difference counts as lobe-periodic when the lobes' means differ by more than this many
standard errors of the revolution-to-revolution scatter, and by more than a tenth of the tolerance."""



@dataclass(frozen=True)
class Tolerance:
    """A Simulink Data Inspector tolerance: absolute [signal unit], relative [1], time [s]; `why` says
    where it comes from. The model's own uncertainty adds a width per sample (`model`), and an end
    stop may open the band on one side (`stop`): see `vdlm_hil.model_uncertainty`."""

    abs: float
    rel: float = 0.0
    time_s: float = 0.0
    why: str = ""
    overshoot: float = 0.0
    """Share of the model's own range within ±time added to both edges: a measurement that follows
    the model through a second-order element may overshoot a step by up to this share of it (1:
    undamped). 0 where the measurement follows without one."""
    ring_s: np.ndarray | None = field(default=None, repr=False, compare=False)
    """Per sample, how long the overshoot of the model's change there may last (it reaches the samples
    within ±ring_s of it); None: ±time."""
    model: np.ndarray | None = field(default=None, repr=False, compare=False)
    """Width the model's own uncertainty adds to `abs` at each sample [signal unit], or None."""
    stop: np.ndarray | None = field(default=None, repr=False, compare=False)
    """Per sample True where the actuator may rest on an end stop, which takes a force the model (a free
    DAM) does not know, and releases it into the chambers' ringing when the DAM leaves: the band is open
    there (both edges infinite), and the samples are counted as not judged. None: nowhere."""

    def width(self, model_sig: np.ndarray) -> np.ndarray:
        """Half-width of the band at each sample before the time widening: max(abs + model, rel·|model|)."""
        plain = self.abs if self.model is None else self.abs + self.model
        return np.maximum(plain, self.rel * np.abs(model_sig))

    def to_dict(self) -> dict:
        """For compare.json: the scalars, the model's width summarised (largest, median), the samples an end stop opens."""
        model = self.model if self.model is not None else np.zeros(1)
        return {"abs": self.abs, "rel": self.rel, "time_s": self.time_s, "why": self.why, "overshoot": self.overshoot,
                "model_max": float(np.max(model)), "model_median": float(np.median(model)),
                "stop_samples": 0 if self.stop is None else int(np.count_nonzero(self.stop))}  # before the time widening


@dataclass(frozen=True)
class Alignment:
    method: str  # "shaft angle" or "cross-correlation"
    reference: str
    lag_s: float
    confidence: float  # peak normalised correlation
    aligned: bool
    modulo_s: float | None  # the lag is only known modulo this (no shaft angle), else None
    note: str


@dataclass
class SignalResult:
    name: str
    unit: str
    n: int
    mean_measured: float
    mean_model: float
    mean_diff: float
    mean_diff_pct: float
    peak_measured: float
    peak_model: float
    peak_diff: float
    peak_diff_pct: float
    rmse: float
    nrmse: float
    max_error: float
    max_error_t_s: float
    correlation: float
    tolerance: Tolerance
    outside_fraction: float
    n_outside: int  # compared samples outside the band
    worst_excess: float  # largest distance outside the band [unit], 0 when inside
    n_spikes: int  # samples standing out from their neighbours more than the model allows (module docstring)
    worst_spike: float  # largest excess of a step over what the model allows [unit], 0 when none
    worst_spike_t_s: float | None
    band_passed: bool
    spike_passed: bool
    passed: bool
    per_revolution: list[dict]
    per_lobe: list[dict]
    lobe_periodic: bool
    lobe_spread: float  # largest minus smallest per-lobe mean difference [unit]


@dataclass
class Comparison:
    source: str
    duration_s: float
    dt_s: float
    alignment: Alignment
    signals: dict[str, SignalResult]
    skipped: dict[str, str]  # signal -> why it was not compared
    passed: bool
    largest: str  # the signal with the largest |mean difference| in % of the model
    t_s: np.ndarray = field(repr=False)
    step: np.ndarray | None = field(repr=False)  # the campaign step of each sample (a run's), or None
    band_low: dict[str, np.ndarray] = field(repr=False)  # each compared signal's band on t_s
    band_high: dict[str, np.ndarray] = field(repr=False)
    failing: dict[str, np.ndarray] = field(repr=False)  # per signal: samples outside the band or spiking
    measured: dict[str, np.ndarray] = field(repr=False)  # aligned, on t_s
    model: dict[str, np.ndarray] = field(repr=False)
    shaft_angle_rad: np.ndarray = field(repr=False)
    compared: np.ndarray = field(repr=False)  # mask of the samples scored
    parameters: dict = field(default_factory=dict)  # the parameter file compared against, and the run's (path, SHA-256)

    @property
    def failed_signals(self) -> list[str]:
        return [name for name, r in self.signals.items() if not r.passed]

    def to_dict(self) -> dict:
        return {
            "source": self.source, "duration_s": self.duration_s, "dt_s": self.dt_s, "passed": self.passed,
            "headline": summary_line(self), "failed_signals": self.failed_signals, "parameters": self.parameters,
            "largest_difference": self.largest, "alignment": asdict(self.alignment),
            "signals": {k: asdict(v) | {"tolerance": v.tolerance.to_dict()} for k, v in self.signals.items()},
            "skipped": self.skipped,
        }



# ---------------------------------------------------------------------------------- comparison
def default_tolerances(model: CompareModel, pred: Prediction, measured: dict[str, np.ndarray],
                       delta_p_pa: np.ndarray) -> dict[str, Tolerance]:
    """Bands from the model's own uncertainty for its parameters at each sample
    (`vdlm_hil.model_uncertainty`): the transducers, what the Hall's error does to the model's
    input, the friction band, trapped oil, the chambers' response, the valve edges, the end stops;
    each says why, with its figures."""
    proto = model.proto
    tr = Transducers.from_prototype(proto)
    dt = float(pred.t_s[1] - pred.t_s[0])
    speed = max(float(np.median(np.abs(pred.shaft_speed_rad_s))), 1e-3)
    time_s = dt + tr.encoder_rad / speed
    mid = 0.5 * (proto.servo.supply_pressure_pa + proto.servo.tank_pressure_pa)
    cap, rod = (0.5 * (measured[f"actuator1_{side}_pa"] + measured[f"actuator2_{side}_pa"])
                if f"actuator1_{side}_pa" in measured and f"actuator2_{side}_pa" in measured else mid
                for side in ("cap", "rod"))
    u = prediction_uncertainty(proto, pred, delta_p_pa, cap, rod, smoothing_coefficients(dt))
    period = float(np.max(u.response.period_s))
    shut = np.count_nonzero(u.sealed[0] > 0.5)

    def kn(x):
        return f"median {np.median(x):.4g}, up to {np.max(x):.4g} N"

    return {
        "piston_travel_m": Tolerance(
            tr.lvdt_m, 0.0, time_s,
            f"LVDT ±{tr.lvdt_m * 1e3:.3g} mm + |∂s/∂l14| (up to {np.max(np.abs(pred.piston_per_l14[0])):.3g}) × (Hall "
            f"±{tr.hall_m * 1e3:.3g} mm + the DAM's position at the ms scale, up to ±{np.max(u.position_m) * 1e6:.3g} µm): "
            f"up to {np.max(u.piston_travel_m) * 1e3:.3g} mm; time: one sample + encoder ±{math.degrees(tr.encoder_rad):.3g}°",
            model=u.piston_travel_m),
        "cylinder_pa": Tolerance(
            tr.cylinder_pa, 0.0, time_s + VALVE_EDGE_RAD / speed,
            f"transducer ±{tr.cylinder_pa / 1e3:.4g} kPa + trapped oil: while its ports are shut ({shut} samples) a "
            f"change of the DAM's position the model cannot see moves the pressure by beta·A_p·|∂s/∂l14|/V per metre, "
            f"up to {np.max(u.trapped_pa[0]) / 1e6:.3g} MPa; time: as piston travel + valve edges "
            f"±{math.degrees(VALVE_EDGE_RAD):.3g}° of shaft angle", model=u.trapped_pa[0]),
        "force_n": Tolerance(
            tr.force_n, 0.0, max(time_s, period + dt),
            f"4 transducers ±{tr.actuator_pa / 1e3:.4g} kPa on the areas: ±{tr.force_n:.4g} N; + friction: "
            f"{FRICTION_SWING:g} × the model's band half-width at each sample ({kn(u.friction_n)}; the model gives its "
            f"middle; a reversing DAM flips its friction across the whole band); + trapped oil: the shut "
            f"cylinders' springs on the DAM's position ({kn(u.trapped_force_n)}); time: the chambers' response, the oil "
            f"springs' period with the DAM's mass (up to {period * 1e3:.3g} ms) + a sample; + the model's range within "
            f"±time (a second-order response overshoots by at most the step), for as long as friction takes to damp it, "
            f"4 × the band per cycle (up to {np.max(u.ring_down_s) * 1e3:.3g} ms); open (not judged) "
            f"where the Hall places the actuator within its accuracy of an end stop ({np.count_nonzero(u.stop)} samples)",
            overshoot=1.0, model=u.friction_n + u.trapped_force_n, stop=u.stop, ring_s=u.ring_down_s),
    }


def compare(record: Record, model: CompareModel, tolerances: dict[str, Tolerance | dict] | None = None) -> Comparison:
    """Re-run the model under the record's conditions, align, resample, score (see the module docstring).

    `tolerances` replaces a signal's default band (a `Tolerance`) or some of its fields (a dict of
    abs, rel, time_s)."""
    t, ch, sampled = _common_base(record)
    dt = float(t[1] - t[0])
    dp = _hold(record.t_s, record.delta_p_pa, t)
    if not np.all(np.isfinite(dp)):
        raise CompareError(f"{record.source}: Δp unknown (no campaign step with delta_p_pa): give --delta-p-pa")
    has_angle = "shaft_angle_rad" in ch
    if has_angle:
        angle = ch["shaft_angle_rad"]
    else:
        speed = ch.get("shaft_speed_rad_s")
        if speed is None or not np.all(np.isfinite(speed)):
            speed = _hold(record.t_s, record.speed_rad_s, t)
        if not np.all(np.isfinite(speed)):
            raise CompareError(f"{record.source}: no shaft angle or speed: give --speed-rpm")
        angle = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
    if "actuator_stroke_m" in ch:
        l14 = model.retracted_l14_m() + ch["actuator_stroke_m"]
    elif "displacement" in ch:
        l14 = model.l14_at(ch["displacement"])
    else:
        raise CompareError(f"{record.source}: no actuator_stroke_m or displacement: the model needs the actuator's position")
    lo, hi = model.kin.l14_range_m
    if np.any((l14 < lo - 2e-3) | (l14 > hi + 2e-3)):
        raise CompareError(f"{record.source}: actuator length {np.nanmin(l14):.4f} … {np.nanmax(l14):.4f} m outside the "
                           f"model's range [{lo:.4f}, {hi:.4f}] m: check the stroke column's unit and zero")
    pred = model.predict(ModelInputs(t, angle, np.clip(l14, lo, hi), dp))
    model_sig = {"piston_travel_m": pred.piston_travel_m, "cylinder_pa": pred.cylinder_pa, "force_n": pred.force_n}
    if "force_n" not in ch:
        force = _force_from_pressures(ch, model)
        if force is not None:
            ch["force_n"] = force

    lobe_s = 2 * math.pi / model.kin.n_lobes / max(float(np.median(np.abs(pred.shaft_speed_rad_s))), 1e-3)
    start = t[0] + SETTLE_LOBES * lobe_s
    alignment = _align(ch, model_sig, t, start, lobe_s, has_angle)
    lag = alignment.lag_s if alignment.aligned else 0.0
    shifted = t + lag
    # The smoothing fits the last window one-sidedly: its derivatives, hence the model, are rough there.
    inside = (t >= start) & (t <= t[-1] - SMOOTHING_WINDOW_S) & (shifted >= t[0]) & (shifted <= t[-1]) & sampled
    measured = {k: np.interp(shifted, t, v) for k, v in ch.items()}
    tol = default_tolerances(model, pred, measured, dp)
    for name, given in (tolerances or {}).items():
        # A given abs is the whole absolute width: the model's own part goes with it (an end stop stays).
        tol[name] = given if isinstance(given, Tolerance) else replace(
            tol[name], **given, why="given", **({"model": None} if "abs" in given else {}))

    results, skipped, lows, highs, failing = {}, {}, {}, {}, {}
    for name in SIGNALS:
        if name not in measured:
            skipped[name] = "not in the record"
        elif np.count_nonzero(inside) < 10:
            skipped[name] = f"record shorter than the model's start-up ({SETTLE_LOBES} lobe periods, {SETTLE_LOBES * lobe_s:.3g} s)"
        else:
            results[name], lows[name], highs[name], failing[name] = _score(
                name, measured[name], model_sig[name], t, pred.shaft_angle_rad, inside, tol[name], model)
    if not results:
        raise CompareError(f"{record.source}: no signal to compare ({'; '.join(f'{k}: {v}' for k, v in skipped.items())})")
    largest = max(results.values(), key=lambda r: abs(r.mean_diff_pct) if math.isfinite(r.mean_diff_pct) else -1).name
    passed = all(r.passed for r in results.values()) and alignment.aligned
    model_sig["actuator_cap_pa"] = _required_cap_pressure(pred.force_n, measured, model)
    step = _hold(record.t_s, record.step, t).astype(int) if record.step is not None else None
    return Comparison(record.source, float(t[-1] - t[0]), dt, alignment, results, skipped, passed, largest, t, step,
                      lows, highs, failing, measured, model_sig, pred.shaft_angle_rad, inside,
                      parameters_used(model.proto.source, record.metadata))


def parameters_used(path: str, metadata: dict) -> dict:
    """The parameter file a comparison used (path, SHA-256) beside the one its run recorded, and
    whether they are the same bytes (None where the run recorded no hash)."""
    mine = identity(path)
    ran = {"path": metadata.get("parameters"), "sha256": metadata.get("parameters_sha256")}
    same = None if not ran["sha256"] or not mine["sha256"] else ran["sha256"] == mine["sha256"]
    return {**mine, "run": ran, "same_as_run": same}


def _common_base(record: Record) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """The uniform base at the record's median period, the channels on it, and the mask of the base
    times within half a period of a real, fresh sample (not interpolated across a gap: a skipped
    deadline, or periods that read no new frame and hold an older measurement)."""
    t0 = np.asarray(record.t_s, dtype=float)
    if t0.size < 2 or not np.all(np.diff(t0) > 0):
        raise CompareError(f"{record.source}: time must increase from sample to sample")
    fresh = np.ones(t0.size, dtype=bool) if record.fresh is None else np.asarray(record.fresh, dtype=bool)
    dt = float(np.median(np.diff(t0)))
    uniform = np.allclose(np.diff(t0), dt, rtol=1e-6, atol=1e-9)
    t = t0 if uniform else t0[0] + dt * np.arange(int(math.floor((t0[-1] - t0[0]) / dt)) + 1)
    after = np.clip(np.searchsorted(t0, t), 1, t0.size - 1)
    nearest = np.where(t - t0[after - 1] <= t0[after] - t, after - 1, after)
    sampled = (np.abs(t - t0[nearest]) <= 0.5 * dt + 1e-12) & fresh[nearest]
    channels = {}
    for name, x in record.channels.items():
        x = np.asarray(x, dtype=float)
        good = np.isfinite(x) & fresh
        if np.count_nonzero(good) < 2:
            continue
        channels[name] = x if uniform and good.all() else np.interp(t, t0[good], x[good])
    return t, channels, sampled


def _hold(t0, x, t) -> np.ndarray:
    """A piecewise constant quantity (per step) on the base t: the latest value at or before each time."""
    idx = np.clip(np.searchsorted(t0, t, side="right") - 1, 0, len(t0) - 1)
    return np.asarray(x, dtype=float)[idx]


def _force_from_pressures(ch, model) -> np.ndarray | None:
    names = ("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa")
    if not all(n in ch for n in names):
        return None
    a_cap, a_rod = actuator_areas_m2(model.proto)
    return actuator_force_n(ch[names[0]], ch[names[1]], a_cap, a_rod) + actuator_force_n(ch[names[2]], ch[names[3]],
                                                                                          a_cap, a_rod)


def _required_cap_pressure(force_n, measured, model) -> np.ndarray | None:
    """Cap pressure the model's force needs with the measured rod pressures (both actuators alike): the
    model's trace in the cap/rod row of the figure."""
    if "actuator1_rod_pa" not in measured or "actuator2_rod_pa" not in measured:
        return None
    a_cap, a_rod = actuator_areas_m2(model.proto)
    rod = 0.5 * (measured["actuator1_rod_pa"] + measured["actuator2_rod_pa"])
    return (force_n / model.proto.dynamics.n_actuators + rod * a_rod) / a_cap


def _align(ch, model_sig, t, start, lobe_s, has_angle) -> Alignment:
    method = "shaft angle" if has_angle else "cross-correlation"
    modulo = None if has_angle else lobe_s
    ref = next((n for n in REFERENCE_SIGNALS if n in ch and n in model_sig), None)
    if ref is None:
        return Alignment(method, "", 0.0, 0.0, has_angle, modulo, "no signal to correlate")
    dt = float(t[1] - t[0])
    window = t >= start
    a, b = ch[ref][window], model_sig[ref][window]
    a, b = a - a.mean(), b - b.mean()
    max_lag = max(1, min(int(0.5 * lobe_s / dt), a.size // 4))
    norm = math.sqrt(float(a @ a) * float(b @ b))
    if norm == 0.0:
        return Alignment(method, ref, 0.0, 0.0, False, modulo, f"{ref}: constant, nothing to correlate")
    lags = np.arange(-max_lag, max_lag + 1)
    r = correlate(a, b, mode="full", method="fft")[a.size - 1 + lags]  # r[k] = Σ a[i + k]·b[i]
    r *= a.size / (a.size - np.abs(lags)) / norm
    i = int(np.argmax(r))
    peak = float(r[i])
    shift = 0.0
    if 0 < i < r.size - 1:
        den = r[i - 1] - 2 * r[i] + r[i + 1]
        if den < 0:
            shift = 0.5 * (r[i - 1] - r[i + 1]) / den
            peak = float(r[i] - 0.25 * (r[i - 1] - r[i + 1]) * shift)
    lag = (lags[i] + shift) * dt
    aligned = peak >= MIN_CONFIDENCE
    at_edge = i in (0, r.size - 1)
    if not aligned:
        note = f"low confidence: {ref} correlates at most {peak:.2f} with the model (needs {MIN_CONFIDENCE}): not aligned"
    elif at_edge:
        note = f"lag at the search limit ±{max_lag * dt:.3g} s: check the time base"
    elif modulo:
        note = f"lag of {lag * 1e3:.1f} ms modulo the lobe period {modulo * 1e3:.1f} ms (no shaft angle)"
    else:
        note = f"residual lag against the shaft angle {lag * 1e3:.1f} ms"
    return Alignment(method, ref, float(lag), min(peak, 1.0), aligned and not at_edge, modulo, note)


def band(model_sig: np.ndarray, tol: Tolerance, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper edge of the tolerance band around the model (see the module docstring); an
    end stop opens it (`Tolerance.stop`, widened by ±time too), both edges are infinite."""
    width = tol.width(model_sig)
    half = int(round(tol.time_s / dt_s))
    size = 2 * half + 1
    low = minimum_filter1d(model_sig - width, size, mode="nearest")
    high = maximum_filter1d(model_sig + width, size, mode="nearest")
    if tol.overshoot:
        swing = local_range(model_sig, half)
        if tol.ring_s is not None:
            swing = spread_max(swing, np.maximum(np.rint(tol.ring_s / dt_s), half).astype(int))
        low, high = low - tol.overshoot * swing, high + tol.overshoot * swing
    if tol.stop is not None:
        open_ = maximum_filter1d(tol.stop.astype(np.int8), size, mode="nearest") > 0
        low, high = np.where(open_, -np.inf, low), np.where(open_, np.inf, high)
    return low, high


def spike_excess(meas: np.ndarray, model_sig: np.ndarray, tol: Tolerance, dt_s: float) -> np.ndarray:
    """Per sample: by how much the smaller of its two steps (from the previous sample, to the next)
    exceeds the allowance, where the steps are of opposite sign; -inf elsewhere (> 0: a spike; see
    the module docstring)."""
    out = np.full(meas.size, -np.inf)
    if meas.size < 3:
        return out
    width = tol.width(model_sig)
    size = 2 * int(round(tol.time_s / dt_s)) + 1
    steepest = maximum_filter1d(np.abs(np.diff(model_sig)), size, mode="nearest")
    allowed = SPIKE_FACTOR * np.maximum(steepest[:-1], steepest[1:]) + 2 * width[1:-1]
    step_in, step_out = np.diff(meas)[:-1], np.diff(meas)[1:]
    both = np.minimum(np.abs(step_in), np.abs(step_out)) - allowed
    out[1:-1] = np.where(step_in * step_out < 0, np.nan_to_num(both, nan=-np.inf), -np.inf)
    return out


def _score(name, meas, mod, t, angle, inside, tol: Tolerance, model: CompareModel):
    """A signal's result, its band's edges and the mask of its failing samples (outside or spiking)."""
    dt = float(t[1] - t[0])
    low, high = band(mod, tol, dt)
    m, p, tt = meas[inside], mod[inside], t[inside]
    e = m - p
    excess = np.maximum(m - high[inside], low[inside] - m)
    outside = excess > 0
    jump = spike_excess(meas, mod, tol, dt)
    jump[~inside] = -np.inf  # compared samples only
    spikes = jump > 0
    failing = np.zeros(t.size, dtype=bool)
    failing[np.flatnonzero(inside)[outside]] = True
    failing |= spikes
    j = int(np.argmax(jump))
    scale = _pct_base(p)
    i_m, i_p = int(np.argmax(np.abs(m))), int(np.argmax(np.abs(p)))
    rng = float(np.ptp(p))
    k = int(np.argmax(np.abs(e)))
    per_rev, per_lobe, periodic, spread = _cycles(e, m, p, angle[inside], model, tol)
    return SignalResult(
        name=name, unit=UNITS[name], n=int(m.size),
        mean_measured=float(m.mean()), mean_model=float(p.mean()), mean_diff=float(e.mean()),
        mean_diff_pct=_pct(e.mean(), float(np.sqrt(np.mean(p**2))) or scale),
        peak_measured=float(m[i_m]), peak_model=float(p[i_p]), peak_diff=float(m[i_m] - p[i_p]),
        peak_diff_pct=_pct(m[i_m] - p[i_p], abs(float(p[i_p]))),
        rmse=float(np.sqrt(np.mean(e**2))), nrmse=float(np.sqrt(np.mean(e**2)) / rng) if rng > 0 else math.nan,
        max_error=float(abs(e[k])), max_error_t_s=float(tt[k]),
        correlation=float(np.corrcoef(m, p)[0, 1]) if np.std(m) > 0 and np.std(p) > 0 else math.nan,
        tolerance=tol, outside_fraction=float(np.mean(outside)), n_outside=int(np.count_nonzero(outside)),
        worst_excess=float(max(0.0, excess.max())), n_spikes=int(np.count_nonzero(spikes)),
        worst_spike=float(max(0.0, jump[j])), worst_spike_t_s=float(t[j]) if spikes.any() else None,
        band_passed=not bool(outside.any()), spike_passed=not bool(spikes.any()),
        passed=not bool(outside.any() or spikes.any()), per_revolution=per_rev, per_lobe=per_lobe,
        lobe_periodic=periodic, lobe_spread=spread,
    ), low, high, failing


def _pct_base(p):
    return float(np.max(np.abs(p))) or 1.0


def _pct(diff, base) -> float:
    return float(100.0 * diff / base) if base else math.nan


def _group_stats(group, n_groups, e, m, p) -> list[dict]:
    """Per group (non-negative ints): samples, mean difference, RMSE, max |error|, range difference."""
    n = np.bincount(group, minlength=n_groups)
    total = np.bincount(group, e, n_groups)
    squares = np.bincount(group, e * e, n_groups)
    worst = np.zeros(n_groups)
    np.maximum.at(worst, group, np.abs(e))
    ranges = []
    for x in (m, p):
        hi, lo = np.full(n_groups, -np.inf), np.full(n_groups, np.inf)
        np.maximum.at(hi, group, x)
        np.minimum.at(lo, group, x)
        ranges.append(hi - lo)
    return [{"n": int(n[g]), "mean_diff": float(total[g] / n[g]), "rmse": float(np.sqrt(squares[g] / n[g])),
             "max_error": float(worst[g]), "range_diff": float(ranges[0][g] - ranges[1][g])} if n[g] else None
            for g in range(n_groups)]


def _cycles(e, m, p, angle, model: CompareModel, tol: Tolerance):
    """Per revolution and per cam lobe (facing module 0): mean difference, RMSE, max error, and the
    difference of the peak-to-peak ranges (a lobe's lift error shows there); whether the lobes differ."""
    n_lobes = model.kin.n_lobes
    turn = (angle - angle[0]) * (1.0 if angle[-1] >= angle[0] else -1.0)
    rev = np.floor(turn / (2 * math.pi)).astype(int)
    rev -= rev.min()
    lobe = np.floor(np.mod(angle, 2 * math.pi) / (2 * math.pi / n_lobes)).astype(int) % n_lobes
    n_rev = int(rev.max()) + 1
    per_rev = [dict(revolution=r, **d) for r, d in enumerate(_group_stats(rev, n_rev, e, m, p)) if d]
    per_lobe = [dict(lobe=k, **d) for k, d in enumerate(_group_stats(lobe, n_lobes, e, m, p)) if d]
    # Lobe-periodicity: per-lobe mean difference in each complete revolution; the lobes' means against
    # the scatter between revolutions.
    cells = rev * n_lobes + lobe
    count = np.bincount(cells, minlength=n_rev * n_lobes).reshape(n_rev, n_lobes)
    mean = (np.bincount(cells, e, n_rev * n_lobes).reshape(n_rev, n_lobes) / np.maximum(count, 1))
    full = np.all(count > 2, axis=1)
    if np.count_nonzero(full) < 2:
        means = np.array([d["mean_diff"] for d in per_lobe])
        return per_rev, per_lobe, False, float(np.ptp(means)) if means.size else 0.0
    cell = mean[full]
    lobe_mean = cell.mean(axis=0)
    sem = float(np.sqrt(np.mean(np.var(cell, axis=0, ddof=1)) / cell.shape[0]))
    spread = float(np.ptp(lobe_mean))
    periodic = spread > LOBE_PERIODIC_SIGMAS * sem and spread > 0.1 * tol.abs
    for d in per_lobe:
        d["mean_diff_scatter"] = float(np.std(cell[:, d["lobe"]], ddof=1))
    return per_rev, per_lobe, bool(periodic), spread


# ---------------------------------------------------------------------------------- CLI
def parse_tolerance(text: str) -> tuple[str, dict]:
    """`SIGNAL:abs=X,rel=Y,time=Z` (any subset) → (signal, fields)."""
    name, _, rest = text.partition(":")
    if name not in SIGNALS or not rest:
        raise CompareError(f"--tol {text!r}: expected SIGNAL:abs=X,rel=Y,time=Z with SIGNAL one of {', '.join(SIGNALS)}")
    fields = {}
    for part in rest.split(","):
        key, _, value = part.partition("=")
        key = {"abs": "abs", "rel": "rel", "time": "time_s"}.get(key.strip())
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if key is None or not number >= 0:
            raise CompareError(f"--tol {text!r}: {part!r} must be abs=, rel= or time= a number >= 0")
        fields[key] = number
    return name, fields



def failure_text(r: SignalResult) -> str:
    """What failed in a signal, with exact counts: samples outside its band, spikes."""
    parts = []
    if not r.band_passed:
        parts.append(f"{r.n_outside} of {r.n} samples outside its band (worst {r.worst_excess:.4g} {r.unit} beyond)")
    if not r.spike_passed:
        parts.append(f"{r.n_spikes} spike{'s' if r.n_spikes != 1 else ''} (worst {r.worst_spike:.4g} {r.unit} beyond what the "
                     f"model allows, at t = {r.worst_spike_t_s:.3f} s)")
    return " and ".join(parts)


def summary_line(result: Comparison) -> str:
    """The headline: the verdict, the signals that failed and how, the alignment."""
    a = result.alignment
    align = (f"alignment by {a.method}, lag {a.lag_s * 1e3:.1f} ms, confidence {a.confidence:.2f}"
             f"{'' if a.aligned else ' (NOT ALIGNED)'}")
    failed = result.failed_signals
    if result.passed:
        return (f"PASS: {', '.join(result.signals)} within their bands over {result.duration_s:.3g} s, no spike; "
                f"{align}")
    what = "; ".join(f"{name}: {failure_text(result.signals[name])}" for name in failed)
    return f"FAIL: {what or 'every signal within its band, but the record is not aligned with the model'}; {align}"
