"""`vdlm-hil identify` on one `identification` run (goal on 2 cores: under 2 minutes, the median of 3),
and the same on a dask.distributed LocalCluster of 1 and 2 worker processes (one thread each;
`pip install -e ".[dask]"`), the cluster started before the clock.

    python bench/bench_identify.py [RUN_FOLDER] [--repeats 3] [--no-dask]

Without RUN_FOLDER, `vdlm-hil run identification` runs once first (not timed). Each identification is
a fresh process as a user runs it (imports, worker start-up included); prints every wall time, the
median, and the median CPU time of the command and its workers (on a shared machine CPU / cores is
what an idle 2-core machine would at best need). Then one in-process identification split into
reading the run and the fit, with its count of model evaluations.
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bench_commands import timed


def _identification_run(folder: Path) -> Path:
    from vdlm_hil.cli import main

    assert main(["run", "identification", "--out", str(folder), "--quiet"]) == 0
    return next(folder.iterdir())


def _line(label: str, walls: list[float], cpus: list[float]) -> str:
    return (f"{label:<36} wall {', '.join(f'{t:.1f}' for t in walls)} s, median {statistics.median(walls):.1f} s; "
            f"CPU median {statistics.median(cpus):.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", nargs="?", help="an identification run folder (default: one is made first)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-dask", action="store_true", help="skip the LocalCluster timings")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.run) if args.run else _identification_run(Path(tmp) / "logs")
        out = str(Path(tmp) / "identified.toml")
        base = ["vdlm-hil", "identify", str(run), "--out", out, "--quiet"]
        print(_line("identify --workers 2", *timed(base + ["--workers", "2"], args.repeats)))
        if not args.no_dask:
            from distributed import LocalCluster

            for n in (1, 2):
                with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
                    print(_line(f"identify --scheduler (LocalCluster {n}×1)",
                                *timed(base + ["--scheduler", cluster.scheduler_address], args.repeats)))
        _split(run)


def _split(run: Path) -> None:
    """Reading the run against the fit, in this process (2 worker processes)."""
    from plant.parameters import load_prototype
    from vdlm_hil.analysis.sweep import open_executor
    from vdlm_hil.identify.fit import fit, make_problem
    from vdlm_hil.identify.free import DEFAULT_FREE
    from vdlm_hil.identify.targets import read_run_targets

    base = load_prototype()
    t0 = time.perf_counter()
    targets = read_run_targets(run, base)
    t1 = time.perf_counter()
    problem = make_problem(base, DEFAULT_FREE, [targets])
    with open_executor(2) as executor:
        t2 = time.perf_counter()
        result = fit(problem, executor, progress=False)
    t3 = time.perf_counter()
    print(f"one identification in this process: reading the run {t1 - t0:.1f} s, the problem {t2 - t1:.1f} s, "
          f"the fit {t3 - t2:.1f} s ({result.evaluations} model evaluations, {len(problem.names)} parameters)")


if __name__ == "__main__":
    main()
