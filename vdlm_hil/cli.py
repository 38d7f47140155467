"""The `vdlm-hil` command line: one subcommand per job.

Commands are registered lazily: `vdlm-hil --help` lists them from `COMMANDS` without importing
them (numpy, numba, the model and the loggers load only for the command that runs), so it
answers in ~0.1 s (`python bench/bench_cli.py`).

Exit codes: 0 success, 1 a step or a check failed, 2 the user's input (`plant.errors.UserError`: a
file, an option, an output folder, a rig that cannot be reached; one line on stderr, nothing run),
3 a run aborted (`vdlm-hil run`), 4 a bug in the software: one line saying so and where the
traceback went (a crash file `crash-<UTC time>-<pid>.txt` in the command's output folder, else the
current folder, else the temporary folder), 130 interrupted by Ctrl-C outside a run.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from plant.errors import UserError, output_folder

EXIT_BAD_INPUT = 2
EXIT_BUG = 4
EXIT_INTERRUPTED = 130

COMMANDS = {
    "run": ("vdlm_hil.run.runner", "run a test campaign on the simulated rig or on a rig over CAN"),
    "tune": ("vdlm_hil.analysis.tune", "design the PI displacement controller on the linearised simulated rig"),
    "rig": ("vdlm_hil.run.rig_command", "run the simulated rig behind a CAN bus (the rig emulator node)"),
    "compare": ("vdlm_hil.compare.command", "compare a run (or a CSV) with the model: compare.md/.json/.png, model.rrd"),
    "identify": ("vdlm_hil.identify.command", "fit the model's unknowns to a rig's identification runs; write the parameter file"),
    "recover": ("vdlm_hil.recording.recover", "finish the log files of a run that did not close (killed, power lost)"),
    "export": ("vdlm_hil.recording.export", "write a run's samples as Parquet, CSV or MDF4, with their units"),
    "replay": ("vdlm_hil.run.replay", "re-run the estimator and the recorder on a recorded CAN trace (bus.blf) into a run folder"),
    "faults": ("vdlm_hil.analysis.fault_matrix", "run the fault matrix on the simulated rig and write its table"),
    "runs": ("vdlm_hil.catalog.command", "the catalog of runs: list, show, reindex, trend"),
    "ctl": ("vdlm_hil.operator.ctl", "control a running campaign: pause, resume, abort, skip, note"),
    "mechanism": (__name__, "print the displacement table and draw the linkage at 100 %% and 50 %%"),
    "paper": (__name__, "reproduce the paper's results and Figs 9-12 with the model"),
}
"""Subcommand → (module whose `add_parser(sub)` registers it, one-line help for `vdlm-hil --help`)."""


def _mechanism(args: argparse.Namespace) -> int:
    from plant.geometry_design import actuator_force_limits_n
    from plant.kinematics import MotorKinematics
    from plant.parameters import load_prototype
    from vdlm_hil.analysis.mechanism import displacement_table, draw_mechanism, format_table

    proto = load_prototype(args.params)
    if args.choose_geometry:
        return _choose_geometry(args, proto)
    if args.half_force_n is not None:
        from plant.errors import OptionError

        raise OptionError("--half-force-n: a target of --choose-geometry; give both, or neither")
    out = output_folder(args.out)  # an unwritable folder stops here, before any output
    kin = MotorKinematics(proto)
    print(f"parameters: {proto.source}")
    print(format_table(displacement_table(kin), actuator_force_limits_n(proto)))
    png = draw_mechanism(kin, out / "mechanism.png")
    print(f"drawing: {png}")
    return 0


def _choose_geometry(args: argparse.Namespace, proto) -> int:
    import math
    import time

    from plant.errors import OptionError
    from plant.geometry_design import choose_geometry
    from vdlm_hil.analysis.mechanism import geometry_toml
    from vdlm_hil.analysis.sweep import open_executor

    if args.half_force_n is not None and not math.isfinite(args.half_force_n):
        raise OptionError(f"--half-force-n: must be a finite force in newtons, got {args.half_force_n}")
    print("identifying the free angles (under a minute on 2 cores)...", file=sys.stderr)
    start = time.perf_counter()
    with open_executor(args.workers, args.scheduler) as executor:
        ident = choose_geometry(proto, executor, half_force_n=args.half_force_n)
    print(geometry_toml(ident, time.perf_counter() - start))
    return 0


def _paper(args: argparse.Namespace) -> int:
    from plant.parameters import load_prototype
    from vdlm_hil.analysis.paper import run_paper
    from vdlm_hil.analysis.sweep import open_executor

    with open_executor(args.workers, args.scheduler) as executor:  # checks --workers first; workers start lazily
        load_prototype(args.params)  # a bad file stops here with one line, before any worker starts
        out = output_folder(args.out)  # an unwritable folder stops here, before the sweep
        rows = run_paper(out, executor, args.params, progress=not args.quiet)
    width = max(len(r.result) for r in rows)
    for r in rows:
        paper = "—" if r.paper is None else f"{r.paper:g}"
        diff = "" if r.difference is None else f"{100 * r.difference:+6.1f} %"
        print(f"{r.result:<{width}}  paper {paper:>7} {r.unit:<5} model {r.model:9.4g}  {diff:>9}  {r.verdict}")
    print(f"report: {out / 'paper.md'}, {out / 'paper.json'}; figures: {out}/fig9.png ... fig12.png")
    return 0


def add_parser(sub) -> None:
    """Register `vdlm-hil mechanism` and `vdlm-hil paper` (the two commands defined here)."""
    from plant.parameters import DEFAULT_PARAMETER_FILE

    mech = sub.add_parser("mechanism", help=COMMANDS["mechanism"][1])
    mech.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file (TOML)")
    mech.add_argument("--out", default="logs", help="folder for mechanism.png (default: logs)")
    mech.add_argument("--choose-geometry", action="store_true",
                      help="identify the angles the paper leaves open and print them for the parameter file")
    mech.add_argument("--half-force-n", type=float, default=None, metavar="N",
                      help="with --choose-geometry: also aim the frictionless holding force at 50 %% (40 rpm, 22 MPa) "
                           "at N newtons (a study target, not a paper number)")
    mech.add_argument("--workers", type=int, default=0, help="worker processes for --choose-geometry (default: one per core)")
    mech.add_argument("--scheduler", default="", help="dask.distributed scheduler address for --choose-geometry")
    mech.set_defaults(func=_mechanism)
    paper = sub.add_parser("paper", help=COMMANDS["paper"][1])
    paper.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file (TOML)")
    paper.add_argument("--out", default="logs/paper", help="output folder (default: logs/paper)")
    paper.add_argument("--workers", type=int, default=0, help="worker processes (default: one per core)")
    paper.add_argument("--scheduler", default="", help="dask.distributed scheduler address, e.g. tcp://127.0.0.1:8786")
    paper.add_argument("--quiet", action="store_true", help="no progress bar")
    paper.set_defaults(func=_paper)


class _OnlyOne:
    """Subparsers that let one command's module register only that command (this module holds two)."""

    def __init__(self, sub, name: str):
        self._sub, self._name = sub, name

    def add_parser(self, name: str, **kwargs):
        if name == self._name:
            return self._sub.add_parser(name, **kwargs)
        return argparse.ArgumentParser(add_help=False)  # the other command of the module: not offered


def version_line() -> str:
    """`vdlm-hil 0.1.0 (commit 1a2b3c4d5e6f, dirty)`; without a git checkout `(no git checkout)`."""
    from vdlm_hil import build_info

    info = build_info()
    if info["commit"] is None:
        return f"vdlm-hil {info['version']} (no git checkout)"
    return f"vdlm-hil {info['version']} (commit {info['commit'][:12]}{', dirty' if info['dirty'] else ''})"


class _VersionAction(argparse.Action):
    """`--version`: the version line, computed only when asked for (it may call git)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_line())
        parser.exit()


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the command named in `argv` (if any) is imported and given its options."""
    parser = argparse.ArgumentParser(prog="vdlm-hil", description="Test-stand software for the variable displacement linkage motor.")
    parser.add_argument("--version", action=_VersionAction, help="print the version (and the git commit of a checkout)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = next((a for a in argv or () if not a.startswith("-")), None)
    for name, (module, text) in COMMANDS.items():
        if name == chosen:
            importlib.import_module(module).add_parser(_OnlyOne(sub, name))
        else:
            sub.add_parser(name, help=text, add_help=False)
    return parser


def write_crash_file(exc: BaseException, argv: list[str], folder: str | Path | None) -> Path | None:
    """The traceback with the command line and the software's build, in `folder` (else the current
    folder, else the temporary folder); its path, or None when none of them can be written."""
    import os
    import platform
    import tempfile
    import traceback
    from datetime import datetime, timezone

    text = (f"vdlm-hil {' '.join(argv)}\n{version_line()}\npython {platform.python_version()} on {platform.platform()}\n"
            f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}\n\n"
            + "".join(traceback.format_exception(exc)))
    name = f"crash-{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}-{os.getpid()}.txt"
    for candidate in (folder, ".", tempfile.gettempdir()):
        if candidate is None:
            continue
        try:
            path = Path(candidate)
            path.mkdir(parents=True, exist_ok=True)
            (path / name).write_text(text, encoding="utf-8")
            return path / name
        except OSError:
            continue
    return None


def main(argv: list[str] | None = None) -> int:
    """Run one command; a `UserError` is one line and exit 2, anything else a bug report and exit 4."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = None
    try:
        args = build_parser(argv).parse_args(argv)
        return args.func(args)
    except UserError as exc:
        from vdlm_hil.text import printable

        print(f"vdlm-hil: {printable(exc)}", file=sys.stderr)  # a name or path from a file: no raw control characters
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("vdlm-hil: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        path = write_crash_file(exc, argv, getattr(args, "out", None))
        where = f"traceback in {path}" if path else "no folder could take the traceback"
        first = str(exc).strip().splitlines()[:1]
        print(f"vdlm-hil: internal error (a bug in vdlm-hil, not in your input): {type(exc).__name__}"
              f"{': ' + first[0] if first else ''}; {where}; please report it", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":
    sys.exit(main())
