"""Sweeps run through any concurrent.futures.Executor and keep the order of their cases."""

import concurrent.futures as cf
import os

import pytest

from vdlm_hil.analysis.sweep import Case, run_sweep

CASES = [Case(148.0, 22e6, 0.150), Case(148.0, 22e6, 0.121, 0.150, 0.05)]


@pytest.mark.parametrize("make", [lambda: cf.ThreadPoolExecutor(2), lambda: cf.ProcessPoolExecutor(2)])
def test_any_executor_gives_the_same_ordered_results(make):
    with make() as executor:
        results = run_sweep(CASES, executor, progress=False)
    assert [r.case for r in results] == CASES
    constant, adjusting = results
    assert adjusting.max_flow_m3_s > 0 and constant.max_flow_m3_s == 0
    # A 50 ms adjustment needs more force than holding 50 % (paper Fig 11).
    assert adjusting.max_abs_force_n > constant.max_abs_force_n


def test_a_dask_cluster_runs_the_same_sweep():
    """The optional dask.distributed path (`vdlm-hil paper --scheduler ...`): a LocalCluster with a
    worker process, reached over TCP as a remote scheduler would be, gives the same summaries as a
    thread pool. Skipped without the dask extra, except in CI (CI set), which installs it."""
    if os.environ.get("CI"):
        import distributed
    else:
        distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            results = run_sweep(CASES, client.get_executor(), progress=False)
    with cf.ThreadPoolExecutor(1) as executor:
        reference = run_sweep(CASES, executor, progress=False)
    assert results == reference
