"""The `vdlm-hil` command line: one subcommand per job."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from plant.parameters import DEFAULT_PARAMETER_FILE, ParameterError, load_prototype
from vdlm_hil.recording import recover as recover_command
from vdlm_hil.run import rig_command
from vdlm_hil.run import runner as run_command
from vdlm_hil.analysis import tune as tune_command


def _mechanism(args: argparse.Namespace) -> int:
    from plant.geometry_design import actuator_force_limits_n
    from plant.kinematics import MotorKinematics
    from vdlm_hil.analysis.mechanism import displacement_table, draw_mechanism, format_table

    proto = load_prototype(args.params)
    if args.choose_geometry:
        return _choose_geometry(args, proto)
    Path(args.out).mkdir(parents=True, exist_ok=True)  # an unwritable folder stops here, before any output
    kin = MotorKinematics(proto)
    print(f"parameters: {proto.source}")
    print(format_table(displacement_table(kin), actuator_force_limits_n(proto)))
    png = draw_mechanism(kin, Path(args.out) / "mechanism.png")
    print(f"drawing: {png}")
    return 0


def _choose_geometry(args: argparse.Namespace, proto) -> int:
    import time

    from plant.geometry_design import choose_geometry
    from vdlm_hil.analysis.mechanism import geometry_toml
    from vdlm_hil.analysis.sweep import open_executor

    print("identifying the free angles (under a minute on 2 cores)...", file=sys.stderr)
    start = time.perf_counter()
    with open_executor(args.workers, args.scheduler) as executor:
        ident = choose_geometry(proto, executor)
    print(geometry_toml(ident, time.perf_counter() - start))
    return 0


def _paper(args: argparse.Namespace) -> int:
    from vdlm_hil.analysis.paper import run_paper
    from vdlm_hil.analysis.sweep import open_executor

    out = Path(args.out)
    with open_executor(args.workers, args.scheduler) as executor:  # checks --workers first; workers start lazily
        load_prototype(args.params)  # a bad file stops here with one line, before any worker starts
        out.mkdir(parents=True, exist_ok=True)  # an unwritable folder stops here, before the sweep
        rows = run_paper(out, executor, args.params, progress=not args.quiet)
    width = max(len(r.result) for r in rows)
    for r in rows:
        paper = "—" if r.paper is None else f"{r.paper:g}"
        diff = "" if r.difference is None else f"{100 * r.difference:+6.1f} %"
        print(f"{r.result:<{width}}  paper {paper:>7} {r.unit:<5} model {r.model:9.4g}  {diff:>9}  {r.verdict}")
    print(f"report: {out / 'paper.md'}, {out / 'paper.json'}; figures: {out}/fig9.png ... fig12.png")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vdlm-hil", description="Test-stand software for the variable displacement linkage motor.")
    sub = parser.add_subparsers(dest="command", required=True)
    mech = sub.add_parser("mechanism", help="print the displacement table and draw the linkage at 100 %% and 50 %%")
    mech.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file (TOML)")
    mech.add_argument("--out", default="logs", help="folder for mechanism.png (default: logs)")
    mech.add_argument("--choose-geometry", action="store_true",
                      help="identify the angles the paper leaves open and print them for the parameter file")
    mech.add_argument("--workers", type=int, default=0, help="worker processes for --choose-geometry (default: one per core)")
    mech.add_argument("--scheduler", default="", help="dask.distributed scheduler address for --choose-geometry")
    mech.set_defaults(func=_mechanism)
    paper = sub.add_parser("paper", help="reproduce the paper's results and Figs 9-12 with the model")
    paper.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file (TOML)")
    paper.add_argument("--out", default="logs/paper", help="output folder (default: logs/paper)")
    paper.add_argument("--workers", type=int, default=0, help="worker processes (default: one per core)")
    paper.add_argument("--scheduler", default="", help="dask.distributed scheduler address, e.g. tcp://127.0.0.1:8786")
    paper.add_argument("--quiet", action="store_true", help="no progress bar")
    paper.set_defaults(func=_paper)
    rig_command.add_parser(sub)
    from vdlm_hil.compare.command import add_parser as add_compare_parser  # imported here: it loads the model
    add_compare_parser(sub)
    run_command.add_parser(sub)
    tune_command.add_parser(sub)
    recover_command.add_parser(sub)
    __import__("vdlm_hil.analysis.fault_matrix", fromlist=["add_parser"]).add_parser(sub)  # vdlm-hil faults
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ParameterError as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"vdlm-hil: cannot write {exc.filename or 'the output'}: {exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
