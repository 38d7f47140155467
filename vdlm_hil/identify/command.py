"""`vdlm-hil identify RUN [RUN …]`: the model brought to a rig, from the rig's own runs.

Reads the targets of each run (`vdlm_hil.identify.targets`), fits the free parameters with bounded
least squares, the model evaluations on the sweep's executor (`--workers`, `--scheduler`), and writes
BASE with the identified values (`--out`, each line marked `# identified: <runs>, ±1σ`) and its
report beside it (`.md`, `.json`, `.png`). The written file is what `vdlm-hil run --params` and
`vdlm-hil compare --params` take. Bad input is one line, exit 2: an unknown `--free` name, a run
folder without the identification campaign's dithered holds, a file that cannot be read.
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

DEFAULT_OUT = "logs/identify/identified.toml"


def add_parser(sub) -> None:
    """Register `vdlm-hil identify`."""
    from plant.parameters import DEFAULT_PARAMETER_FILE

    p = sub.add_parser("identify", help="fit the model's unknowns to a rig's identification runs; write the parameter file")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders of `vdlm-hil run identification` (or their run.mcap)")
    p.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), metavar="BASE",
                   help="the parameter file to start from (default: the shipped prototype.toml)")
    p.add_argument("--free", metavar="NAME,…", help="the parameters to fit (default: the geometry angles and TDC, "
                   "mu_plain, mu_seal, the valves' closing angles, dead volume, bulk modulus, air fraction)")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="FILE",
                   help=f"the parameter file to write; the report goes beside it (default: {DEFAULT_OUT})")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=0, help="worker processes (default: one per core)")
    where.add_argument("--scheduler", default="", help="dask.distributed scheduler address, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    from plant.errors import output_folder
    from plant.parameters import load_prototype
    from vdlm_hil.analysis.sweep import open_executor
    from vdlm_hil.identify.fit import fit, make_problem
    from vdlm_hil.identify.free import SPECS, parse_free
    from vdlm_hil.identify.paramfile import write_parameter_file
    from vdlm_hil.identify.report import _fmt, write_report
    from vdlm_hil.identify.targets import IdentifyError, read_run_targets

    start = time.perf_counter()
    free = parse_free(args.free)
    base = load_prototype(args.params)
    out = Path(args.out)
    if out.suffix != ".toml":
        raise IdentifyError(f"--out {out}: the parameter file to write must end in .toml")
    output_folder(out.parent)  # an unwritable folder stops here, before any work
    if len({Path(r).resolve() for r in args.runs}) != len(args.runs):
        raise IdentifyError("RUN: a run given twice")
    runs = [read_run_targets(r, base) for r in args.runs]
    names = [r.run for r in runs]
    problem = make_problem(base, free, runs)
    if not args.quiet:
        print(f"identify: {len(problem.holds)} holds, {len(problem.moves)} moves from {', '.join(names)}; "
              f"fitting {len(problem.names)} parameters", file=sys.stderr)
    with open_executor(args.workers, args.scheduler) as executor:
        result = fit(problem, executor, progress=not args.quiet)
    elapsed = time.perf_counter() - start
    changes, fitted, left = {}, [], []
    for name, (value, sigma, identified) in result.named().items():
        spec = SPECS[name]
        if not spec.in_file:
            continue
        if identified:
            changes[(spec.section, name)] = (value, f"identified: {', '.join(names)}, ±{sigma:.3g} {spec.unit}")
            fitted.append(name)
        else:
            left.append(name)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    header = [f"Identified by `vdlm-hil identify` ({stamp}) from {', '.join(names)}, starting from {args.params}.",
              f"Fitted: {', '.join(fitted) or 'nothing'}.",
              f"Not identifiable from these runs, left as they were: {', '.join(left) or 'none'}.",
              f"Report: {out.with_suffix('.md').name} beside this file."]
    write_parameter_file(args.params, out, changes, header)
    load_prototype(out)  # the file written must be one the other commands take
    paths = write_report(result, names, args.params, out, elapsed)
    for name, (value, sigma, identified) in result.named().items():
        spec = SPECS[name]
        if identified:
            print(f"{name:22s} {_fmt(value, spec.unit):>18s} ± {_fmt(sigma, spec.unit)}")
        else:
            print(f"{name:22s} {'left at BASE':>18s}   (not identifiable from these runs)")
    print(f"parameter file: {out}; report: {', '.join(str(p) for p in paths)} ({elapsed:.1f} s)")
    return 0
