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
    from plant.kinematics import MotorKinematics
    from vdlm_hil.analysis.mechanism import displacement_table, draw_mechanism, format_table

    proto = load_prototype(args.params)
    if args.choose_geometry:
        return _choose_geometry(proto)
    Path(args.out).mkdir(parents=True, exist_ok=True)  # an unwritable folder stops here, before any output
    kin = MotorKinematics(proto)
    print(f"parameters: {proto.source}")
    print(format_table(displacement_table(kin)))
    png = draw_mechanism(kin, Path(args.out) / "mechanism.png")
    print(f"drawing: {png}")
    return 0


def _choose_geometry(proto) -> int:
    from plant.geometry_design import choose_geometry, transmission_angles
    from plant.kinematics import MotorKinematics

    print("searching the free angles (about two minutes)...", file=sys.stderr)
    chosen = choose_geometry(proto)
    kin = MotorKinematics(chosen)
    g = chosen.geometry
    print("# [geometry] values for the parameter file:")
    for name in ("theta8_rad", "theta12_full_rad", "tdc_x_m", "tdc_y_m", "fourbar_branch", "rocker_branch", "coupler_side"):
        print(f"{name} = {getattr(g, name)!r}")
    stroke = kin.stroke([chosen.motor.l14_full_m, chosen.motor.l14_half_m])
    print(f"# stroke at 100 % / 50 %: {stroke[0] * 1e3:.4f} / {stroke[1] * 1e3:.4f} mm")
    worst = transmission_angles(kin).worst()
    print(f"# worst transmission angle margin: {worst * 57.29577951308232:.1f} deg")
    return 0


def _paper(args: argparse.Namespace) -> int:
    import concurrent.futures as cf

    from vdlm_hil.analysis.paper import run_paper

    if args.workers < 0:
        raise ValueError(f"--workers: must be >= 0 (0: one per core), got {args.workers}")
    load_prototype(args.params)  # a bad file stops here with one line, before any worker starts
    executor = None
    if args.scheduler:
        try:
            from distributed import Client
        except ImportError:
            print("vdlm-hil: --scheduler needs dask.distributed: pip install -e '.[dask]'", file=sys.stderr)
            return 2
        executor = Client(args.scheduler).get_executor()
    elif args.workers:
        executor = cf.ProcessPoolExecutor(max_workers=args.workers)
    out = Path(args.out)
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
                      help="search the angles the paper leaves open and print them for the parameter file")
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
    __import__("vdlm_hil.operator.ctl", fromlist=["add_parser"]).add_parser(sub)  # vdlm-hil ctl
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
