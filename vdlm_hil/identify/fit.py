"""The fit: bounded least squares of the runs' targets over the free parameters, the model evaluated on
the sweep's executor, and what the data can and cannot tell apart.

Residuals are the targets' misses over their 1σ (`vdlm_hil.identify.targets`); the parameters are
measured in their `scale` (`vdlm_hil.identify.free`). Every evaluation of the model is a task for the
executor (a process pool or a dask cluster): the Jacobian's columns, forward differences, go out at
once. Before the fit the Jacobian at BASE says what the data can identify: a parameter whose 1σ
with all the others free (the covariance (JᵀJ)⁻¹, from the singular values) exceeds
`IDENTIFIABLE_FRACTION` of its range is one the data cannot tell apart from the others (it lies along
small singular values): it stays at BASE and the fit goes on without it. After the fit the Jacobian
at the result gives the values' 1σ and correlations, the covariance scaled by the reduced χ² where
that exceeds 1 (a model that does not reach the noise has less certain values than the noise says).

Per target kind too: a kind whose residuals stay above its 1σ at a result (the model misses
something there: on the simulated rig the holding forces and the moves' forces, whose friction law
is not the model's) has its 1σ scaled by its own reduced χ² and the fit goes on from the result
(`RESCALE_PASSES`). Else the thousands of pressure and travel bins within their σ average that
miss away in the one reduced χ², and the few force targets pull the geometry with the weight of
their datasheet σ: measured on the hidden truth of tests/test_identify.py, holding forces 3.1σ
rms, moves 2.0σ, TDC x 3.8σ off the truth; with the kinds rescaled (×3.5, ×2.0) 1.9σ.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import math
import sys
import uuid
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from plant.parameters import Prototype
from vdlm_hil.identify.free import SENSOR_TERMS, SPECS, base_value, with_values
from vdlm_hil.identify.model import (HoldCondition, Trajectory, hold_forces, hold_kinematics, hold_predictions, hold_pressures,
                                     kinematics, move_forces, move_kinematics, move_pressures, predict_holds, retarget)
from vdlm_hil.identify.targets import STICK_SLIP_FRACTION, HoldTarget, MoveTarget

IDENTIFIABLE_FRACTION = 0.1
"""A parameter is identifiable when the data give it a 1σ below this share of its allowed range (a third
of the range's own standard deviation, width/√12: the data must narrow it at least threefold)."""
STEP = 0.05
"""Forward-difference step of the Jacobian, in units of each parameter's scale."""
FAILED = 1e3
"""Each residual of a parameter set the model cannot evaluate (a linkage that does not assemble)."""
MAX_EVALUATIONS = 25
CHORD_REACH = 10.0
"""A Jacobian is updated (Broyden) while the fit stays within this many scale units of where it was
last computed by differences; beyond, it is computed afresh."""
BLOCKS = ("hold force", "hold band", "cylinder pressure", "piston travel", "move force")
RESCALE_PASSES = 3
"""At most this many fits in a row, each with the target kinds' 1σ scaled by their reduced χ² at the
previous result; they stop once no kind's scale grows by more than `RESCALE_TOLERANCE`."""
RESCALE_TOLERANCE = 0.1
MOVED_SIGMAS = 2.0
"""A parameter the fit moved from BASE by more than this many of its 1σ stays fitted at the result even
where its 1σ exceeds `IDENTIFIABLE_FRACTION` of its range: the data tell it from BASE (putting it back
biases its correlated partners; measured: the dead volume 2.9σ from BASE back at BASE took the bulk
modulus 6.8σ and the outlet's closing 3.9σ off the hidden truth)."""


@dataclass(frozen=True)
class Problem:
    """What one evaluation needs: BASE, the parameters in play and the targets (small enough to send)."""

    base: Prototype
    names: tuple[str, ...]  # file parameters, then the sensor terms
    holds: tuple[HoldTarget, ...]
    moves: tuple[MoveTarget, ...]
    hold_force_sigma_n: np.ndarray  # per hold: the transducers and the dither's stick-slip (`STICK_SLIP_FRACTION`)
    block_scale: tuple[float, ...] = (1.0,) * len(BLOCKS)  # each target kind's 1σ times this (`fit`'s rescaling)
    key: str = field(default_factory=lambda: uuid.uuid4().hex)  # names this problem in the workers' caches

    @property
    def base_values(self) -> np.ndarray:
        return np.array([base_value(self.base, n) for n in self.names])

    def scales(self) -> np.ndarray:
        return np.array([SPECS[n].step(v) for n, v in zip(self.names, self.base_values)])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pairs = [_bounds(self.base, n) for n in self.names]
        return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def _bounds(proto: Prototype, name: str) -> tuple[float, float]:
    """A parameter's range; the valve's closing angles also kept where the port windows stay apart."""
    lo, hi = SPECS[name].bounds(base_value(proto, name))
    c = proto.cylinder
    if name == "inlet_close_rad":
        lo, hi = max(lo, c.inlet_open_rad + 2 * c.valve_ramp_rad), min(hi, c.outlet_open_rad)
    elif name == "outlet_close_rad":
        lo, hi = max(lo, c.outlet_open_rad + 2 * c.valve_ramp_rad), min(hi, c.inlet_open_rad + 2 * math.pi)
    return lo, hi


@dataclass(frozen=True)
class Blocks:
    """The normalised residuals by target kind (see `BLOCKS`) and the model's values behind them."""

    residuals: dict[str, np.ndarray]
    hold_force_n: np.ndarray  # the model's holding force at each hold
    hold_band_n: np.ndarray

    def vector(self) -> np.ndarray:
        return np.concatenate([self.residuals[b] for b in BLOCKS])


_CACHE: dict = {}
"""What an evaluation computes by stage (kinematics, pressures, forces), keyed by the parameters it
depends on, a few dozen entries per process: the Jacobian's columns that leave a stage's parameters
alone reuse it (a friction column needs only the balances, a transducer offset nothing at all)."""
CACHE_ENTRIES = 24


def _cached(key, make):
    if key in _CACHE:
        _CACHE[key] = _CACHE.pop(key)  # most recently used last
        return _CACHE[key]
    value = make()
    _CACHE[key] = value
    while len(_CACHE) > CACHE_ENTRIES:
        _CACHE.pop(next(iter(_CACHE)))
    return value


def _kinematics_of(proto: Prototype):
    """The kinematics of `proto` (its cam synthesised once per geometry and process), serving `proto`."""
    kin = _cached(("kinematics", proto.motor, proto.links, proto.geometry, proto.cam), lambda: kinematics(proto))
    return retarget(kin, proto)


def evaluate_blocks(problem: Problem, values: np.ndarray) -> Blocks:
    """The residuals at one parameter set (file parameters and sensor terms in `problem.names` order)."""
    named = dict(zip(problem.names, (float(v) for v in values)))
    proto = with_values(problem.base, named)
    sensor = {n: named.get(n, 0.0) for n in SENSOR_TERMS}
    kin = _kinematics_of(proto)
    full = proto.motor.l14_full_m

    def true_l14(measured):
        return measured - (sensor["hall_offset_m"] + sensor["hall_slope"] * (measured - full))

    conditions = [HoldCondition(true_l14(h.condition.l14_m), h.condition.speed_rpm, h.condition.delta_p_pa,
                                h.condition.clockwise, h.condition.motion_m, h.condition.motion_rate) for h in problem.holds]
    trajectories = [_with_true_l14(m.trajectory, true_l14) for m in problem.moves]
    at = [np.concatenate([np.arange(a, b) for a, b in m.bins]) for m in problem.moves]
    k_key = (problem.key, proto.motor, proto.links, proto.geometry, proto.cam, sensor["hall_offset_m"],
             sensor["hall_slope"])
    p_key = k_key + (proto.cylinder,)
    f_key = p_key + (proto.dynamics,)
    hk = _cached(("hold kinematics",) + k_key, lambda: hold_kinematics(kin, conditions))
    hold_p = _cached(("hold pressures",) + p_key, lambda: hold_pressures(proto, hk, conditions))
    hold_f, hold_b = _cached(("hold forces",) + f_key, lambda: hold_forces(kin, hk, hold_p))
    pred = hold_predictions(hk, hold_p, hold_f, hold_b)
    if problem.moves:
        mk = _cached(("move kinematics",) + k_key, lambda: move_kinematics(kin, trajectories, at))
        move_p = _cached(("move pressures",) + p_key, lambda: move_pressures(proto, trajectories, mk))
        move_f = _cached(("move forces",) + f_key, lambda: move_forces(kin, mk, move_p))
    force, band, pressure, travel = [], [], [], []
    model_force, model_band = [], []
    for h, p, sigma in zip(problem.holds, pred, problem.hold_force_sigma_n):
        intercept, shown = h.force_weights @ p.force_period_n
        force.append((h.force_n - intercept) / sigma)
        band.append(max(0.0, (h.band_n - shown) - p.band_n) / sigma)
        pressure.append((h.pressure_pa - sensor["cylinder_offset_pa"] - h.bin_weights @ p.pressure_pa) / h.pressure_sigma_pa)
        model_travel = h.bin_weights @ p.travel_m + h.travel_slope @ p.travel_per_l14
        reading = model_travel + sensor["lvdt_offset_m"] + sensor["lvdt_gain"] * model_travel
        travel.append((h.travel_m - reading) / h.travel_sigma_m)
        model_force.append(p.force_n)
        model_band.append(p.band_n)
    moves = []
    for m, f in zip(problem.moves, move_f if problem.moves else []):
        counts = m.bins[:, 1] - m.bins[:, 0]
        means = np.add.reduceat(f, np.concatenate([[0], np.cumsum(counts)[:-1]])) / counts
        moves.append((m.force_n - means) / m.force_sigma_n)
    residuals = {"hold force": np.array(force), "hold band": np.array(band),
                 "cylinder pressure": np.concatenate(pressure), "piston travel": np.concatenate(travel),
                 "move force": np.concatenate(moves) if moves else np.zeros(0)}
    residuals = {b: residuals[b] / scale for b, scale in zip(BLOCKS, problem.block_scale)}
    return Blocks(residuals, np.array(model_force), np.array(model_band))


def _with_true_l14(traj: Trajectory, true_l14) -> Trajectory:
    import dataclasses

    return dataclasses.replace(traj, l14_m=true_l14(traj.l14_m))


def evaluate(problem: Problem, values: np.ndarray) -> np.ndarray:
    """The residual vector at one parameter set; `FAILED` everywhere where the model cannot be evaluated."""
    with threadpool_limits(limits=1):
        try:
            return evaluate_blocks(problem, values).vector()
        except (ValueError, FloatingPointError, RuntimeError):
            return np.full(residual_count(problem), FAILED)


def residual_count(problem: Problem) -> int:
    return (2 * len(problem.holds) + sum(h.pressure_pa.size + h.travel_m.size for h in problem.holds)
            + sum(m.force_n.size for m in problem.moves))


def _evaluate_many(problem: Problem, sets: list[np.ndarray]) -> list[np.ndarray]:
    """A task for the executor: several parameter sets in one process, in turn (its caches shared)."""
    return [evaluate(problem, v) for v in sets]


STAGE_COST = {"geometry": 1.0, "hall": 0.9, "cylinder": 0.6, "dynamics": 0.25, "sensor": 0.02}
"""What an evaluation costs, relative, by the first stage its change reaches (the Jacobian's columns)."""


def _workers(executor: cf.Executor) -> int:
    """How many evaluations the executor runs at once (a process pool's workers, a dask cluster's threads)."""
    if hasattr(executor, "_max_workers"):
        return int(executor._max_workers)
    client = getattr(executor, "_client", None)
    if client is not None:
        return max(1, sum(client.nthreads().values()))
    return 1


def _chunks(problem: Problem, sets: list[np.ndarray], workers: int) -> list[list[int]]:
    """The parameter sets in at most `workers` groups of about equal cost (longest first), the sets
    of a group evaluated in one process so that they share the stages they have in common."""
    if workers >= len(sets):
        return [[i] for i in range(len(sets))]
    center = sets[0]
    costs = []
    for v in sets:
        changed = {SPECS[n].section if SPECS[n].in_file else ("hall" if n.startswith("hall") else "sensor")
                   for n, a, b in zip(problem.names, v, center) if a != b}
        stage = next((k for k in ("geometry", "hall", "cylinder", "dynamics", "sensor") if k in changed), "sensor")
        costs.append(STAGE_COST[stage] if changed else STAGE_COST["geometry"])
    groups: list[list[int]] = [[] for _ in range(workers)]
    load = [0.0] * workers
    for i in sorted(range(len(sets)), key=lambda i: -costs[i]):
        k = int(np.argmin(load))
        groups[k].append(i)
        load[k] += costs[i]
    return [sorted(g) for g in groups if g]


# ---------------------------------------------------------------------------------- the fit
@dataclass
class Fit:
    """The result: every parameter in play at BASE and fitted, what was identifiable, the statistics."""

    problem: Problem
    base_values: np.ndarray
    values: np.ndarray  # fitted (BASE where not identifiable)
    sigma: np.ndarray  # 1σ of the fitted ones (NaN for those left at BASE)
    sigma_at_base: np.ndarray  # 1σ with every parameter free, from the Jacobian at BASE
    lower: np.ndarray
    upper: np.ndarray
    identified: np.ndarray  # bool per parameter
    correlation: np.ndarray  # (fitted, fitted)
    singular_values: np.ndarray  # of the Jacobian at BASE, in scale units, largest first
    singular_vectors: np.ndarray  # (parameters, parameters): column k belongs to singular value k
    before: Blocks
    after: Blocks
    chi2_scale: float  # reduced χ² at the result (the covariance is scaled by it where > 1)
    evaluations: int
    message: str
    notes: list[str] = field(default_factory=list)

    def named(self) -> dict[str, tuple[float, float, bool]]:
        return {n: (float(v), float(s), bool(i)) for n, v, s, i in zip(self.problem.names, self.values, self.sigma,
                                                                      self.identified)}


class _Evaluator:
    """f(u) and its forward-difference Jacobian for least_squares, with u the free parameters in scale
    units from BASE; every evaluation of a Jacobian goes to the executor at once."""

    def __init__(self, problem: Problem, executor: cf.Executor | None, free: np.ndarray, progress: bool):
        self.problem, self.executor, self.free, self.progress = problem, executor, free, progress
        self.base, self.scale = problem.base_values, problem.scales()
        self.cache: dict[bytes, np.ndarray] = {}
        self.evaluations = 0
        self.last: tuple[np.ndarray, np.ndarray] | None = None  # (where, Jacobian) of the last one
        self.anchor: np.ndarray | None = None  # where the last fresh one was computed

    def values(self, u: np.ndarray) -> np.ndarray:
        v = self.base.copy()
        v[self.free] += np.asarray(u) * self.scale[self.free]
        return v

    def many(self, us: list[np.ndarray]) -> list[np.ndarray]:
        keys = [np.asarray(u, dtype=float).tobytes() for u in us]
        todo = [i for i, k in enumerate(keys) if k not in self.cache]
        sets = [self.values(us[i]) for i in todo]
        if self.executor is None or len(sets) < 2:
            results = _evaluate_many(self.problem, sets)
        else:
            chunks = _chunks(self.problem, sets, _workers(self.executor))
            futures = [self.executor.submit(_evaluate_many, self.problem, [sets[i] for i in chunk]) for chunk in chunks]
            results = [None] * len(sets)
            for chunk, future in zip(chunks, futures):
                for i, r in zip(chunk, future.result()):
                    results[i] = r
        for i, r in zip(todo, results):
            self.cache[keys[i]] = r
        self.evaluations += len(todo)
        return [self.cache[k] for k in keys]

    def fun(self, u: np.ndarray) -> np.ndarray:
        r = self.many([u])[0]
        if self.progress:
            print(f"identify: evaluation {self.evaluations}: χ² per target {np.mean(r ** 2):.3g}", file=sys.stderr)
        return r

    def jac(self, u: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """The Jacobian at u: within `CHORD_REACH` scale units of where one was last computed, that one
        with Broyden's rank-one update from the step just taken (the model is nearly linear there: a
        step costs one evaluation, not n + 1); else a fresh one by forward differences."""
        u = np.asarray(u, dtype=float)
        if self.last is not None and np.max(np.abs(u - self.anchor)) <= CHORD_REACH:
            du = u - self.last[0]
            if np.any(du):
                f_new, f_old = self.many([u, self.last[0]])
                jac = self.last[1]
                jac = jac + np.outer(f_new - f_old - jac @ du, du) / (du @ du)
                self.last = (u.copy(), jac)
            return self.last[1]
        self.last = (u.copy(), self.fresh_jac(u, lower, upper))
        self.anchor = u.copy()
        return self.last[1]

    def fresh_jac(self, u: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        steps = []
        for j in range(u.size):
            h = STEP if u[j] + STEP <= upper[j] else -STEP  # stay inside the bounds
            steps.append(h)
        points = [u] + [u + h * np.eye(u.size)[j] for j, h in enumerate(steps)]
        f0, *columns = self.many(points)
        return np.column_stack([(c - f0) / h for c, h in zip(columns, steps)])


def _block_sizes(problem: Problem) -> list[int]:
    return [len(problem.holds), len(problem.holds), sum(h.pressure_pa.size for h in problem.holds),
            sum(h.travel_m.size for h in problem.holds), sum(m.force_n.size for m in problem.moves)]


def _rescaled(problem: Problem, residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The block scales from the residuals at a result (each kind's 1σ times the root of its reduced χ²
    where that exceeds 1) and each residual's factor from the old scale to the new; None when no kind
    grows by more than `RESCALE_TOLERANCE`."""
    edges = np.cumsum([0] + _block_sizes(problem))
    old = np.array(problem.block_scale)
    grow = np.array([max(1.0, math.sqrt(float(np.mean(residuals[a:b] ** 2)))) if b > a else 1.0
                     for a, b in zip(edges[:-1], edges[1:])])
    if np.all(grow <= 1.0 + RESCALE_TOLERANCE):
        return None
    return old * grow, np.repeat(1.0 / grow, np.diff(edges))


def _sigma_and_correlation(jac: np.ndarray, scale: np.ndarray, chi2_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """1σ (in the parameters' units) and the correlation matrix from a Jacobian in scale units (pseudo-inverse:
    directions without information get an infinite σ)."""
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    cutoff = sv[0] * 1e-10 if sv.size else 0.0
    inv = np.where(sv > cutoff, 1.0 / np.where(sv > cutoff, sv, 1.0) ** 2, np.inf)
    with np.errstate(invalid="ignore"):
        cov = (vt.T * np.where(np.isfinite(inv), inv, 0.0)) @ vt
        blind = (vt.T ** 2) @ np.where(np.isfinite(inv), 0.0, 1.0) > 1e-12
        sigma = np.sqrt(np.diag(cov) * chi2_scale) * scale
        sigma[blind] = np.inf
        d = np.sqrt(np.diag(cov))
        corr = cov / np.outer(np.where(d > 0, d, 1.0), np.where(d > 0, d, 1.0))
    return sigma, corr


def fit(problem: Problem, executor: cf.Executor | None = None, progress: bool = True) -> Fit:
    """Identify `problem.names` (see the module docstring)."""
    names = problem.names
    base, scale = problem.base_values, problem.scales()
    lower, upper = problem.bounds()
    every = np.arange(len(names))
    ev = _Evaluator(problem, executor, every, progress)
    u_lo, u_hi = (lower - base) / scale, (upper - base) / scale
    jac0 = ev.fresh_jac(np.zeros(len(names)), u_lo, u_hi)
    f_base = ev.many([np.zeros(len(names))])[0]
    _, sv, vt = np.linalg.svd(jac0, full_matrices=False)
    sigma0, _ = _sigma_and_correlation(jac0, scale)
    width = upper - lower
    identified = sigma0 < IDENTIFIABLE_FRACTION * width
    notes = []
    values = base.copy()
    message = "nothing identifiable: every parameter left at BASE"
    chi2_scale, sigma, corr = 1.0, np.full(len(names), np.nan), np.zeros((0, 0))
    start, start_jac = np.zeros(len(names)), jac0  # u of every parameter, and the Jacobian there
    for attempt in range(2):
        free = np.flatnonzero(identified)
        if not free.size:
            values = base.copy()
            break
        fe = _Evaluator(problem, executor, free, progress)
        u0 = start[free]
        fe.cache.update(ev.cache if attempt == 0 else {})
        if attempt == 0:
            fe.cache[u0.tobytes()] = f_base
        fe.last, fe.anchor = (u0, start_jac[:, free]), u0.copy()
        lo, hi = u_lo[free], u_hi[free]
        for rescale in range(RESCALE_PASSES):
            res = least_squares(fe.fun, u0, jac=lambda u: fe.jac(u, lo, hi), bounds=(lo, hi),
                                method="trf", x_scale=1.0, ftol=1e-2, xtol=1e-3, max_nfev=MAX_EVALUATIONS)
            again = _rescaled(problem, res.fun) if rescale + 1 < RESCALE_PASSES else None
            if again is None:
                break
            # The target kinds the model misses weigh by their own misfit; on from the result.
            scales, factor = again
            problem = dataclasses.replace(problem, block_scale=tuple(float(x) for x in scales))
            where, jac = fe.last
            anchor, spent = fe.anchor, fe.evaluations
            fe = _Evaluator(problem, executor, free, progress)
            fe.last, fe.anchor, fe.evaluations = (where, jac * factor[:, None]), anchor, spent
            notes.append("target kinds' 1σ scaled by their reduced χ² at a result: "
                         + ", ".join(f"{b} ×{s:.3g}" for b, s in zip(BLOCKS, scales) if s > 1.0))
            u0 = res.x
        values = fe.values(res.x)
        dof = max(1, res.fun.size - free.size)
        chi2_scale = max(1.0, float(np.sum(res.fun ** 2)) / dof)
        final = fe.fresh_jac(res.x, lo, hi)  # by differences at the result: the σ need the true one
        ev.evaluations += fe.evaluations
        s_free, corr = _sigma_and_correlation(final, scale[free], chi2_scale)
        message = res.message
        moved = np.abs(values[free] - base[free])
        lost = [k for k in range(free.size)
                if not (s_free[k] < IDENTIFIABLE_FRACTION * width[free[k]] or moved[k] > MOVED_SIGMAS * s_free[k])]
        if not lost or attempt:
            sigma = np.full(len(names), np.nan)
            sigma[free] = s_free
            break
        # Not identifiable at the result: back to BASE, and the fit goes on from the result without it.
        start = np.zeros(len(names))
        start[free] = res.x
        start_jac = np.zeros_like(jac0)
        start_jac[:, free] = final
        for k in lost:
            identified[free[k]] = False
            start[free[k]] = 0.0
            notes.append(f"{names[free[k]]}: identifiable at BASE but not at the first result (1σ {s_free[k]:.3g}); "
                         "left at BASE and the others fitted again")
    after = evaluate_blocks(problem, values)
    before = evaluate_blocks(problem, base)
    return Fit(problem, base, values, sigma, sigma0, lower, upper, identified, corr, sv, vt.T, before, after, chi2_scale,
               ev.evaluations, str(message), notes)


def make_problem(base: Prototype, free: tuple[str, ...], runs: list) -> Problem:
    """The problem of fitting `free` (and the sensor terms) to the targets of `runs` (`RunTargets`)."""
    from vdlm_hil.identify.targets import Accuracy

    holds = tuple(h for r in runs for h in r.holds)
    moves = tuple(m for r in runs for m in r.moves)
    with threadpool_limits(limits=1):
        bands = np.array([p.band_n for p in predict_holds(_kinematics_of(base), [h.condition for h in holds])])
    sigma = np.hypot(Accuracy.of(base).force_n, STICK_SLIP_FRACTION * bands)
    return Problem(base, tuple(free) + SENSOR_TERMS, holds, moves, sigma)
