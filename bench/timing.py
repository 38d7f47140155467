"""The one timing helper of the benchmarks: median wall time of a callable over several runs."""

import statistics
import time


def timed(work, repeats: int, warmup: bool = False):
    """Median wall time [s] of `work()` over `repeats` runs (after one untimed run if `warmup`: numba,
    caches), and the last run's result."""
    if warmup:
        work()
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = work()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out
