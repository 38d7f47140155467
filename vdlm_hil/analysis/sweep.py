"""Grids of analyses run through any `concurrent.futures.Executor`, with a progress bar.

A process pool is the default; a dask.distributed `Client(...).get_executor()` works the same way
for users who outgrow one machine (`pip install -e ".[dask]"`). Each worker process loads the motor
model once and returns a compact summary of each case (the full time series stay in the worker).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from plant.analysis import Analysis, MotorModel, analyse
from plant.errors import OptionError
from plant.parameters import DEFAULT_PARAMETER_FILE


@dataclass(frozen=True)
class Case:
    """One analysis: constant displacement when `l14_end_m` is None, else an adjustment."""

    speed_rpm: float
    delta_p_pa: float
    l14_start_m: float
    l14_end_m: float | None = None
    settling_time_s: float | None = None


@dataclass(frozen=True)
class Summary:
    """What the paper's figures and tables need of one case, after the pressures' start-up."""

    case: Case
    max_abs_force_n: float
    max_extension_force_n: float
    max_retraction_force_n: float
    max_abs_force_no_inertia_n: float
    max_inertial_force_n: float
    max_inertial_extension_n: float
    max_inertial_retraction_n: float
    mean_force_n: float
    max_flow_m3_s: float
    friction_iterations: int


CONSTANT_LOBES = 2
"""A constant case's summary covers this many lobe periods after the pressures' start-up (one lobe):
the force repeats every 1/35 revolution (5 modules × 7 lobes), so two lobes hold ten of its periods,
and the grid's constant cases run no longer than that."""


@lru_cache(maxsize=4)
def _model(path: str) -> MotorModel:
    return MotorModel.load(path)


def run_case(case: Case, parameter_file: str = str(DEFAULT_PARAMETER_FILE)) -> Summary:
    """Analyse one case in this process (the model is built once per process and file), with one
    BLAS thread: the workers share the cores, and threaded BLAS on small matrices only contends."""
    with threadpool_limits(limits=1):
        model = _model(parameter_file)
        duration = None
        if case.l14_end_m is None:
            duration = (1 + CONSTANT_LOBES) * 2 * np.pi / model.proto.motor.n_lobes / (case.speed_rpm * 2 * np.pi / 60)
        return summarise(case, analyse_case(model, case, forces_only=True, duration_s=duration))


def analyse_remote(case: Case, parameter_file: str = str(DEFAULT_PARAMETER_FILE)) -> Analysis:
    """Analyse one case in this process and return the whole time series (for figures)."""
    with threadpool_limits(limits=1):
        return analyse_case(_model(parameter_file), case)


def analyse_case(model: MotorModel, case: Case, forces_only: bool = False, duration_s: float | None = None) -> Analysis:
    return analyse(model, case.speed_rpm, case.delta_p_pa, case.l14_start_m, case.l14_end_m, case.settling_time_s,
                   duration_s, forces_only=forces_only)


def summarise(case: Case, a: Analysis) -> Summary:
    """Extremes from one lobe period before the adjustment on (the start-up transient is skipped);
    at constant displacement over `CONSTANT_LOBES` lobe periods from there."""
    lobe = a.t_step_s / 2
    w = a.window(lobe)
    if case.l14_end_m is None:
        w &= a.t_s <= (1 + CONSTANT_LOBES) * lobe + 1e-12
    f = a.actuator_force_n[w]
    inertial = f - a.actuator_force_no_inertia_n[w]
    return Summary(
        case=case,
        max_abs_force_n=float(np.max(np.abs(f))),
        max_extension_force_n=float(np.max(f)),
        max_retraction_force_n=float(-np.min(f)),
        max_abs_force_no_inertia_n=float(np.max(np.abs(a.actuator_force_no_inertia_n[w]))),
        max_inertial_force_n=float(np.max(np.abs(inertial))),
        max_inertial_extension_n=float(np.max(inertial)),
        max_inertial_retraction_n=float(-np.min(inertial)),
        mean_force_n=float(np.mean(f)),
        max_flow_m3_s=float(np.max(a.actuator_flow_m3_s[w])),
        friction_iterations=a.friction_iterations,
    )


def _one_blas_thread() -> None:
    """Worker initialiser: one BLAS thread per worker process (a least-squares fit in a search loop
    is 25× slower with threaded BLAS on 2 cores)."""
    threadpool_limits(limits=1)


def default_executor(max_workers: int | None = None) -> cf.Executor:
    """A process pool with one worker per core (2 on the development machine), one BLAS thread each."""
    return cf.ProcessPoolExecutor(max_workers=max_workers or os.cpu_count() or 1, initializer=_one_blas_thread)


@contextlib.contextmanager
def open_executor(workers: int = 0, scheduler: str = "") -> Iterator[cf.Executor]:
    """The executor of a command's `--workers` / `--scheduler`: a dask.distributed cluster's if a
    scheduler address is given, else a process pool (0 workers: one per core); shut down on exit."""
    if workers < 0:
        raise OptionError(f"--workers: must be >= 0 (0: one per core), got {workers}")
    if scheduler:
        try:
            from distributed import Client
        except ImportError:
            raise OptionError("--scheduler needs dask.distributed: pip install -e '.[dask]'") from None
        try:
            client = Client(scheduler, timeout=10)
        except OSError as exc:
            raise OptionError(f"--scheduler {scheduler}: cannot reach it: {exc}".splitlines()[0]) from None
        with client:
            yield client.get_executor()
        return
    executor = default_executor(workers or None)
    try:
        yield executor
    finally:
        executor.shutdown()


def run_sweep(
    cases: list[Case],
    executor: cf.Executor | None = None,
    parameter_file: str | Path = DEFAULT_PARAMETER_FILE,
    progress: bool = True,
    description: str = "cases",
    series: list[Case] = (),
) -> list[Summary] | tuple[list[Summary], dict[Case, Analysis]]:
    """Run every case on the executor (a fresh process pool if None); summaries in the order of `cases`.

    With `series`, those cases' whole time series come back too, as a dict, from the same executor
    (their summaries are computed from them, so no case runs twice); the result is then a pair.
    """
    own = executor is None
    executor = executor or default_executor()
    try:
        wanted = list(dict.fromkeys(series))
        futures = {executor.submit(analyse_remote, case, str(parameter_file)): case for case in wanted}
        futures.update({executor.submit(run_case, case, str(parameter_file)): case for case in cases if case not in futures.values()})
        done: dict[Case, Summary] = {}
        analyses: dict[Case, Analysis] = {}
        with tqdm(total=len(futures), desc=description, unit="case", disable=not progress) as bar:
            for future in cf.as_completed(futures):
                case, value = futures[future], future.result()
                if isinstance(value, Analysis):
                    analyses[case] = value
                    value = summarise(case, value)
                done[case] = value
                bar.update()
        summaries = [done[case] for case in cases]
        return (summaries, analyses) if series else summaries
    finally:
        if own:
            executor.shutdown()
