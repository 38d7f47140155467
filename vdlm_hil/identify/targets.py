"""What a run recorded, reduced to the targets `vdlm-hil identify` fits, each with its uncertainty.

Per dithered hold (a step with `dither_amplitude_m`, after its `hold_after_s`):

- the holding force and the friction band: the measured force less the model's force at the same
  shaft angle (the ripple of 35 peaks per revolution removed) is regressed on the actuator length's
  excursion and the dither's direction, samples within `REVERSAL_S` of a reversal left out: the
  intercept is the holding force at the hold's mean length (the paper's average of both
  directions), the direction's coefficient the part of the band the dither showed. The regression
  is linear in the data, so its weights are folded once onto the model's force-period grid
  (`weights_on_grid`) and every model evaluation costs a dot product.
- the instrumented cylinder's pressure and piston travel per lobe, in `PHASE_BINS` bins of stroke
  phase; the model's bin means come from its cycle by the same folding (`travel_slope` carries
  ∂s/∂l14 times each sample's excursion: the dither moves the dead centres).
- the DAM's motion with the load's ripple: the Hall reading less its mean over one force period,
  averaged by the force period's phase (`MOTION_HARMONICS` harmonics). The ripple moves the DAM
  against its oil springs by ~0.15 mm peak to peak at 55–70 %; in a closed valve window the
  trapped oil follows that motion (A_p·∂s/∂l14 of volume per metre): 2.8 MPa at 70 %, 96 rpm on
  the simulated rig, 0.1 MPa once the model's cylinder moves with it. It is a measured input of
  the model's pressure cycle, not a target.

Per move (a step with `settling_time_s`): the measured force in `MOVE_BIN_S` bins while the DAM
slides (|l̇14| > `MOVE_MIN_SPEED_M_S`), and the measured trajectory (Hall length, shaft angle,
smoothed as compare does) from `LEAD_LOBES` before the first bin, for the model's pressures to start.

Uncertainties (1σ) from the sensors' datasheet accuracy (a uniform error within ± accuracy: bound/√3),
the shaft angle's through the slope of what it times, and, for the holding force, the dither's
stick–slip: the DAM sticks and slips with the load's ripple, so the mean friction of the two
directions is not exactly opposite; on the simulated rig it stayed within `STICK_SLIP_FRACTION` of
the friction band.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import sparse

from plant.cylinder_pressure import stroke_phase
from plant.errors import UserError
from plant.parameters import Prototype
from vdlm_hil.compare.model import SMOOTHING_WINDOW_S, smooth
from vdlm_hil.compare.records import CompareError, record_from_samples
from vdlm_hil.identify.model import FORCE_POINTS, PHASE_POINTS, HoldCondition, Trajectory, force_period_angles

MOTION_HARMONICS = 8
"""Harmonics of the force period kept of the DAM's periodic motion (its derivative drives the trapped oil)."""
PHASE_BINS = 72
"""Bins of stroke phase per lobe (5° each) for the cylinder's pressure and piston travel."""
REVERSAL_S = 0.1
"""Samples this long after a reversal of the dither are left out of the force regression (the DAM breaks away)."""
MOVE_BIN_S = 0.02
"""Bins of a move's force: several periods of the actuators' oil springs (~3 ms)."""
MOVE_MIN_SPEED_M_S = 0.02
"""A move's bin counts while the DAM slides faster than this throughout (friction then has one direction)."""
LEAD_LOBES = 0.15
"""Lobe periods of measured conditions before a move's first bin that the model's pressures start on: a
cylinder's pressure forgets its start once a port has opened, and no port stays closed longer than
its window (10° + 15° of ramp of 360° of stroke phase here)."""
STICK_SLIP_FRACTION = 0.25
"""The dither's mean friction of the two directions stays within this share of the band of zero (the
holding force's uncertainty beyond the transducers'); measured on the simulated rig at 100 %, 22 MPa
and 70 %, 3–8 MPa, 40 and 96 rpm, sweeps of 0.7–20 mm/s: within 50 N of bands of 200–450 N."""
MOVE_FORCE_SPREAD = 0.03
"""A move bin's uncertainty beyond the transducers': this share of the force's spread within the bin
(the oil springs ring after each step of the load; the model's force has no ringing)."""
MOVE_FRICTION_N = 60.0
"""And the DAM's friction law: the model's (Eqs 39, 41, from the joint forces) is not the rig's (on the
simulated rig: seal force + a constant share of the load, plant/rig.py; on a real one Stribeck,
temperature); sliding in the moves they differ by up to ~100 N at the campaign's loads (measured on
the simulated rig with the model's own parameters: 20–100 N per move, rms 45 N)."""


class IdentifyError(UserError, ValueError):
    """Input `vdlm-hil identify` cannot use: one line naming the run, the step or the option."""


@dataclass(frozen=True)
class HoldTarget:
    """One dithered hold's targets; `condition.l14_m` is the Hall's mean reading (the fit corrects it)."""

    run: str
    step: int  # 1-based, as summary.md numbers them
    name: str
    condition: HoldCondition  # with the DAM's periodic motion measured (`_periodic_motion`)
    force_n: float  # the regression's intercept of the measured force (the model's subtracted per evaluation)
    band_n: float  # its direction coefficient: the friction the dither showed, at most the band
    force_weights: np.ndarray  # (2, FORCE_POINTS): intercept and direction rows folded onto the force grid
    force_sigma_n: float
    pressure_pa: np.ndarray  # (PHASE_BINS,)
    pressure_sigma_pa: np.ndarray
    travel_m: np.ndarray
    travel_sigma_m: np.ndarray
    bin_weights: sparse.csr_matrix  # (PHASE_BINS, PHASE_POINTS): bin means of a function on the model's phase grid
    travel_slope: sparse.csr_matrix  # (PHASE_BINS, PHASE_POINTS): bin means of ∂s/∂l14 × the samples' excursion
    samples: int


@dataclass(frozen=True)
class MoveTarget:
    """One move's force in bins, and the measured trajectory the model runs along."""

    run: str
    step: int
    name: str
    trajectory: Trajectory
    bins: np.ndarray  # (bins, 2) first and last+1 sample of each bin in the trajectory
    force_n: np.ndarray  # measured bin means
    force_sigma_n: np.ndarray
    clockwise: bool


@dataclass(frozen=True)
class RunTargets:
    run: str
    holds: list[HoldTarget]
    moves: list[MoveTarget]


@dataclass(frozen=True)
class Accuracy:
    """The sensors' 1σ, from the parameter file's datasheet figures (a uniform error within ± accuracy)."""

    force_n: float
    cylinder_pa: float
    travel_m: float
    stroke_phase_rad: float

    @classmethod
    def of(cls, proto: Prototype) -> "Accuracy":
        s, d = proto.sensors, proto.dynamics
        third = math.sqrt(3.0)
        p_act = s.actuator_pressure_accuracy_fs * s.actuator_pressure_range_pa / third
        force = d.n_actuators ** 0.5 * math.hypot(d.actuator_cap_area_m2, d.actuator_rod_area_m2) * p_act
        angle = s.encoder_accuracy_rad + math.pi / s.encoder_counts_per_rev  # ± accuracy + half a count
        return cls(force, s.cylinder_pressure_accuracy_fs * s.cylinder_pressure_range_pa / third,
                   s.lvdt_accuracy_fs * s.lvdt_range_m / third, proto.motor.n_lobes * angle / third)


def read_run_targets(path: str | Path, proto: Prototype) -> RunTargets:
    """The targets of one run folder (or its run.mcap); `IdentifyError` if it holds none."""
    from vdlm_hil.recording.mcap_log import RunLogError, read_run

    path = Path(path)
    mcap = path / "run.mcap" if path.is_dir() else path
    if not mcap.is_file():
        raise IdentifyError(f"{path}: no run.mcap (a run folder of `vdlm-hil run identification`)")
    try:
        samples, _events, metadata = read_run(mcap)
        record = record_from_samples(samples, metadata or {}, str(mcap))
    except (RunLogError, CompareError) as exc:
        raise IdentifyError(str(exc)) from None
    steps = (metadata.get("campaign") or {}).get("steps") or []
    run = str(metadata.get("run_id") or mcap.parent.name)
    if not any(st.get("dither_amplitude_m") for st in steps):
        raise IdentifyError(f"{path}: no hold with a dither (dither_amplitude_m) in its campaign "
                            f"{(metadata.get('campaign') or {}).get('name')!r}: run `vdlm-hil run identification`")
    accuracy = Accuracy.of(proto)
    clockwise = bool(metadata.get("clockwise", True))
    retracted = proto.servo.actuator_retracted_l14_m
    holds, moves = [], []
    for k, st in enumerate(steps):
        own = np.flatnonzero((samples["step"] == k) & record.fresh)
        if own.size < 50:
            continue
        if st.get("dither_amplitude_m"):
            holds.append(_hold(run, k, st, samples, record, own, proto, accuracy, clockwise, retracted))
        elif st.get("settling_time_s"):
            move = _move(run, k, st, samples, record, own, accuracy, clockwise, retracted)
            if move is not None:
                moves.append(move)
    if not holds:
        raise IdentifyError(f"{path}: no dithered hold has samples to use (did the run stop early?)")
    return RunTargets(run, holds, moves)


def _step_time(samples: np.ndarray, own: np.ndarray) -> np.ndarray:
    """Time on the step's clock of the step's own samples (pauses left out)."""
    t = samples["t_s"][own]
    gaps = np.diff(t, prepend=t[0])
    period = np.median(gaps[1:]) if t.size > 1 else 0.0
    return np.cumsum(np.where(gaps > 1.5 * period, period, gaps))


def hold_window(st: dict) -> float:
    """Where a hold's data start on its clock [s]: its hold_after_s (the campaign's start-up)."""
    crit = st.get("criteria") or {}
    return float(crit.get("hold_after_s") or 0.0)


def _hold(run, k, st, samples, record, own, proto, acc: Accuracy, clockwise, retracted) -> HoldTarget:
    m = proto.motor
    t = _step_time(samples, own)
    use = own[t >= hold_window(st) - 1e-9]
    if use.size < 200:
        raise IdentifyError(f"{run}: [[step]] {k + 1} ({st.get('name')!r}): {use.size} samples after its start-up, "
                            "too few to identify on")
    l14 = samples["actuator_stroke_m"][use] + retracted
    l14_mean = float(np.mean(l14))
    excursion = l14 - l14_mean
    angle = samples["shaft_angle_rad"][use]
    force = samples["force_n"][use]
    rotation = -1 if clockwise else 1
    # The dither's direction from the setpoint (the fraction falls as the actuator extends).
    setpoint = samples["setpoint"][use]
    direction = -np.sign(np.gradient(setpoint))
    direction = _fill_zero(direction)
    reversal = np.flatnonzero(np.diff(direction) != 0) + 1
    t_use = samples["t_s"][use]
    keep = np.ones(use.size, bool)
    for r in reversal:
        keep &= ~((t_use >= t_use[r]) & (t_use < t_use[r] + REVERSAL_S))
    x = np.column_stack([np.ones(keep.sum()), excursion[keep], direction[keep]])
    weights = np.linalg.pinv(x)[[0, 2]]  # (2, n): intercept and direction rows
    grid = force_period_angles(proto)
    force_weights = _fold_periodic(weights, angle[keep], grid, grid[1] * FORCE_POINTS)
    # Pressure and travel per stroke-phase bin of the instrumented cylinder (module 0).
    phase = stroke_phase(angle, 1, m.n_lobes, rotation)[0]
    bin_of = np.minimum((phase / (2 * math.pi / PHASE_BINS)).astype(int), PHASE_BINS - 1)
    counts = np.bincount(bin_of, minlength=PHASE_BINS)
    if np.any(counts == 0):
        raise IdentifyError(f"{run}: [[step]] {k + 1} ({st.get('name')!r}): the hold covers less than one lobe")
    average = np.zeros((PHASE_BINS, use.size))
    average[bin_of, np.arange(use.size)] = 1.0 / counts[bin_of]
    model_grid = np.arange(PHASE_POINTS) * (2 * math.pi / PHASE_POINTS)
    bin_weights = _fold_periodic(average, phase, model_grid, 2 * math.pi)
    travel_slope = _fold_periodic(average * excursion[None, :], phase, model_grid, 2 * math.pi)
    p_meas = samples["cylinder_pa"][use]
    s_meas = samples["piston_travel_m"][use]
    p_bins, s_bins = average @ p_meas, average @ s_meas
    p_spread = np.sqrt(np.maximum(average @ p_meas**2 - p_bins**2, 0.0) / counts)
    s_spread = np.sqrt(np.maximum(average @ s_meas**2 - s_bins**2, 0.0) / counts)
    bin_width = 2 * math.pi / PHASE_BINS
    p_sigma = np.sqrt(acc.cylinder_pa**2 + (acc.stroke_phase_rad * _slope(p_bins) / bin_width) ** 2 + p_spread**2)
    s_sigma = np.sqrt(acc.travel_m**2 + (acc.stroke_phase_rad * _slope(s_bins) / bin_width) ** 2 + s_spread**2)
    motion, motion_rate = _periodic_motion(samples["t_s"][use], l14, phase, m.n_pistons)
    speed = float(st["speed_rpm"])
    return HoldTarget(
        run=run, step=k + 1, name=str(st.get("name", "")),
        condition=HoldCondition(l14_mean, speed, float(st["delta_p_pa"]), clockwise, motion, motion_rate),
        force_n=float(weights[0] @ force[keep]), band_n=float(weights[1] @ force[keep]), force_weights=force_weights,
        force_sigma_n=acc.force_n, pressure_pa=p_bins, pressure_sigma_pa=p_sigma, travel_m=s_bins, travel_sigma_m=s_sigma,
        bin_weights=sparse.csr_matrix(bin_weights), travel_slope=sparse.csr_matrix(travel_slope), samples=int(use.size))


def _periodic_motion(t: np.ndarray, l14: np.ndarray, phase: np.ndarray, n_pistons: int) -> tuple[np.ndarray, np.ndarray]:
    """The DAM's motion with the force period, on the model's stroke-phase grid, and its phase derivative:
    the Hall reading less its running mean over one force period (which keeps the dither), fitted by
    `MOTION_HARMONICS` harmonics of the force period (n_pistons per stroke-phase cycle)."""
    period_rad = 2 * math.pi / n_pistons  # the force period in the instrumented cylinder's stroke phase
    unwrapped = np.unwrap(phase)
    span = np.abs(unwrapped[-1] - unwrapped[0])
    if span < 4 * period_rad:
        return np.zeros(PHASE_POINTS), np.zeros(PHASE_POINTS)
    per_sample = span / max(unwrapped.size - 1, 1)
    window = max(1, int(round(period_rad / per_sample)))
    slow = np.convolve(l14, np.ones(window) / window, mode="same")
    inner = slice(window, l14.size - window)
    fast = (l14 - slow)[inner]
    k = np.arange(1, MOTION_HARMONICS + 1)
    arg = np.outer(phase[inner], n_pistons * k)
    design = np.hstack([np.cos(arg), np.sin(arg)])
    coef, *_ = np.linalg.lstsq(design, fast - fast.mean(), rcond=None)
    a, b = coef[:k.size], coef[k.size:]
    grid = np.outer(np.arange(PHASE_POINTS) * (2 * math.pi / PHASE_POINTS), n_pistons * k)
    value = np.cos(grid) @ a + np.sin(grid) @ b
    rate = (np.cos(grid) @ (b * n_pistons * k)) - (np.sin(grid) @ (a * n_pistons * k))
    return value, rate


def _fill_zero(direction: np.ndarray) -> np.ndarray:
    """Samples without a direction (a flat setpoint) take the last one before them (else the next)."""
    d = direction.copy()
    nonzero = np.flatnonzero(d != 0)
    if not nonzero.size:
        return np.ones_like(d)
    idx = np.maximum.accumulate(np.where(d != 0, np.arange(d.size), 0))
    d = d[idx]
    d[: nonzero[0]] = d[nonzero[0]]
    return d


def _slope(values: np.ndarray) -> np.ndarray:
    """The larger step to either neighbour of each periodic bin: what a shift of one bin width changes."""
    return np.maximum(np.abs(values - np.roll(values, 1)), np.abs(np.roll(values, -1) - values))


def _fold_periodic(weights: np.ndarray, x: np.ndarray, grid: np.ndarray, period: float) -> np.ndarray:
    """Weights on samples at positions `x` moved onto a uniform periodic `grid` by linear interpolation:
    weights @ f(x) == result @ f(grid) for f linear between the grid's nodes."""
    n = grid.size
    u = np.mod(x - grid[0], period) / (period / n)
    j = np.floor(u).astype(int) % n
    frac = u - np.floor(u)
    out = np.zeros((weights.shape[0], n))
    for row in range(weights.shape[0]):
        out[row] = np.bincount(j, weights[row] * (1 - frac), minlength=n) + np.bincount((j + 1) % n, weights[row] * frac,
                                                                                          minlength=n)
    return out


def _move(run, k, st, samples, record, own, acc: Accuracy, clockwise, retracted) -> MoveTarget | None:
    t_all = record.t_s
    start = own[0]
    speed = abs(float(st["speed_rpm"])) * 2 * math.pi / 60
    lead = LEAD_LOBES * 2 * math.pi / 7 / speed + 2 * SMOOTHING_WINDOW_S
    first = int(np.searchsorted(t_all, t_all[start] - lead))
    span = np.arange(first, own[-1] + 1)
    span = span[record.fresh[span]]
    t = t_all[span]
    if t.size < 50 or not np.all(np.isfinite(record.delta_p_pa[span])):
        return None
    uniform = np.arange(t[0], t[-1], np.median(np.diff(t)))
    dt = uniform[1] - uniform[0]
    l14_raw = np.interp(uniform, t, samples["actuator_stroke_m"][span]) + retracted
    angle_raw = np.interp(uniform, t, samples["shaft_angle_rad"][span])
    angle, omega, alpha = smooth(angle_raw, dt)
    l14, l14_dot, l14_ddot = smooth(l14_raw, dt)
    dp = record.delta_p_pa[span][np.minimum(np.searchsorted(t, uniform), t.size - 1)]
    force = np.interp(uniform, t, samples["force_n"][span])
    move_start = float(t_all[start])
    ts = float(st["settling_time_s"])
    per_bin = max(1, int(round(MOVE_BIN_S / dt)))
    bins, means, sigmas = [], [], []
    i = int(np.searchsorted(uniform, move_start))
    end = int(np.searchsorted(uniform, move_start + 2 * ts))
    while i + per_bin <= min(end, uniform.size):
        window = slice(i, i + per_bin)
        if np.all(np.abs(l14_dot[window]) > MOVE_MIN_SPEED_M_S) and np.all(np.sign(l14_dot[window]) == np.sign(l14_dot[i])):
            f = force[window]
            bins.append((i, i + per_bin))
            means.append(float(np.mean(f)))
            sigmas.append(math.sqrt(acc.force_n**2 + (MOVE_FORCE_SPREAD * float(np.ptp(f)))**2 + MOVE_FRICTION_N**2))
        i += per_bin
    if not bins:
        return None
    # Keep the trajectory from one lobe before the first bin to the last bin's end.
    keep = slice(max(0, bins[0][0] - int(round(LEAD_LOBES * 2 * math.pi / 7 / speed / dt))), bins[-1][1])
    offset = keep.start
    traj = Trajectory(*(x[keep] for x in (uniform, angle, omega, alpha, l14, l14_dot, l14_ddot, dp)))
    return MoveTarget(run, k + 1, str(st.get("name", "")), traj, np.array(bins) - offset, np.array(means),
                      np.array(sigmas), clockwise)
