"""`vdlm-hil compare`: a run or a CSV against the model; compare.md/.json/.png and model.rrd.

A run whose record is incomplete (`vdlm_hil.compare.inputs`: a cut run.mcap, a run that did not
close, a recovered one) is not compared: one headline "INCOMPLETE: …", exit 1; with
`--allow-incomplete` it is compared over what it holds, its headline still led by "INCOMPLETE: …"."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

def add_parser(sub) -> None:
    """Register `vdlm-hil compare` on the CLI's subparsers."""
    p = sub.add_parser("compare", help="compare a run (or a CSV) with the model: compare.md/.json/.png, model.rrd")
    p.add_argument("run", help="a run folder (logs/<run-id>/), its run.mcap, or a CSV file")
    p.add_argument("--columns", type=Path, help="for a CSV: the column mapping (TOML, a column and unit per signal)")
    p.add_argument("--out", type=Path, help="output folder (default: the run's folder, or the CSV's)")
    p.add_argument("--params", help="parameter file (TOML; default: the run's, else the prototype's)")
    p.add_argument("--delta-p-pa", type=float, help="Δp the load drive held [Pa] (default: from the campaign)")
    p.add_argument("--speed-rpm", type=float, help="shaft speed [rpm] where the record has no angle or speed")
    p.add_argument("--tol", action="append", default=[], metavar="SIGNAL:abs=X,rel=Y,time=Z",
                   help="override a tolerance band (repeatable)")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="compare a run that did not close (a cut run.mcap, a recovered one) over what it holds")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    from plant.errors import output_folder
    from plant.parameters import DEFAULT_PARAMETER_FILE, load_prototype
    from vdlm_hil.compare.inputs import headline, load_record
    from vdlm_hil.compare.model import CompareModel
    from vdlm_hil.compare.records import CompareError
    from vdlm_hil.compare.report import write_outputs
    from vdlm_hil.compare.scoring import compare, parse_tolerance, summary_line
    from vdlm_hil.parameter_file import sha256

    overrides = dict(parse_tolerance(t) for t in args.tol)
    run = Path(args.run)
    out = args.out or (run if run.is_dir() else run.parent)
    output_folder(out)  # an unwritable folder stops here, before any work
    record = load_record(run, args.delta_p_pa, args.speed_rpm, args.columns)
    if record.incomplete and not args.allow_incomplete:
        print(f"INCOMPLETE: {record.incomplete}; not compared (--allow-incomplete compares what it holds)")
        return 1
    params = args.params or record.metadata.get("parameters") or DEFAULT_PARAMETER_FILE
    ran, now = record.metadata.get("parameters_sha256"), sha256(params)
    if not args.params and ran and now != ran:
        raise CompareError(f"{params}: not the file the run used (SHA-256 {ran[:12]}… at the run, "
                           f"{(now or 'unreadable')[:12]}… now): give --params FILE to compare against it anyway")
    model = CompareModel(load_prototype(params))
    result = compare(record, model, overrides)
    paths = write_outputs(result, out, run if run.is_dir() else run.parent, incomplete=record.incomplete)
    print(headline(summary_line(result), record.incomplete))
    for line in _residual_lines(run):
        print(line)
    print("outputs: " + ", ".join(str(p) for p in paths))
    return 0 if result.passed else 1


def _residual_lines(run: Path) -> list[str]:
    """The twin's residuals per step, from the run's run.mcap (nothing for a CSV or a run without them)."""
    from vdlm_hil.recording.mcap_log import read_residuals, read_run
    from vdlm_hil.twin import residual_summary, summary_lines

    mcap = run / "run.mcap" if run.is_dir() else run
    if mcap.suffix != ".mcap" or not mcap.is_file():
        return []
    residuals = read_residuals(mcap)
    if residuals is None:
        return []
    samples = read_run(mcap)[0]
    step = dict(zip(samples["period"].tolist(), samples["step"].tolist()))
    steps = np.array([step.get(p, -1) for p in residuals["period"].tolist()])
    return summary_lines(residual_summary(residuals, steps))
