"""`vdlm-hil ctl [RUN] pause | resume | abort --reason TEXT | skip | note TEXT`: act on a running
campaign from a second terminal, over its control socket (`vdlm_hil.operator.channel`).

RUN is the run id (`20261215T092651Z-default`) or its folder (`logs/<run-id>`); without it the one
run of this user that is running: a socket nobody answers on (a run that was killed) does not
count. Exit codes: 0 the run took the command, 1 it refused it (e.g. resume when not paused), 2 no
such run, several running and none named, or bad input (no action, abort without --reason, a note
without its text: nothing is sent). Who sent the command is the run's to say (the peer's
credentials), not ctl's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vdlm_hil.operator.control import ACTIONS


def add_parser(sub) -> None:
    """Register `vdlm-hil ctl`."""
    p = sub.add_parser("ctl", help="pause, resume, abort, skip or annotate a running campaign from another terminal",
                       usage="vdlm-hil ctl [-h] [RUN] pause | resume | abort --reason TEXT | skip | note TEXT")
    p.add_argument("words", nargs="+", metavar="WORDS",
                   help="[RUN] ACTION [TEXT]; "
                   f"ACTION: {', '.join(ACTIONS)}; TEXT: the note (note) or the reason (abort); RUN: the run id "
                   "or its folder (default: the one running)")
    p.add_argument("--reason", default="", help="why (abort: required; any action: kept with the event)")
    p.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from vdlm_hil.operator.channel import ChannelError, live_runs, send
    from vdlm_hil.text import printable

    words = list(args.words)
    run = None
    if words[0] not in ACTIONS:
        run = Path(words.pop(0)).name  # a run folder names its run
    if not words or words[0] not in ACTIONS:
        print(f"vdlm-hil: ctl: expected an action ({', '.join(ACTIONS)}), got {' '.join(args.words)!r}", file=sys.stderr)
        return 2
    action, text = words[0], " ".join([args.reason, *words[1:]]).strip()
    if action in ("abort", "note") and not text:
        what = "--reason TEXT" if action == "abort" else "TEXT"
        print(f"vdlm-hil: ctl {action}: needs {what}", file=sys.stderr)
        return 2
    try:
        if run is None:
            runs, stale = live_runs()
            if len(runs) != 1:
                state = f"{len(runs)} runs of this user are running: {', '.join(runs)}; name one" if runs else \
                    "no run of this user is running"
                if stale and not runs:
                    state += (f" ({len(stale)} stale socket{'s' if len(stale) > 1 else ''} of runs that ended without "
                              "removing it: the next run or `vdlm-hil recover` removes them)")
                print(printable(f"vdlm-hil: ctl: {state}"), file=sys.stderr)
                return 2
            run = runs[0]
        reply = send(run, action, text)
    except ChannelError as exc:
        print(printable(f"vdlm-hil: ctl: {exc}"), file=sys.stderr)
        return 2
    print(printable(f"{run}: {reply.message}" if reply.ok else f"vdlm-hil: ctl: {run}: refused: {reply.message}"),
          file=sys.stdout if reply.ok else sys.stderr)
    return 0 if reply.ok else 1
