"""The operator's side of one run, set up and torn down together: the command state
(`OperatorControl`), the control socket (`ControlServer`), the keys (`KeyReader`, only on a TTY),
the console lines (`Console`). The runner makes one when the run folder exists, polls it from its
progress thread and closes it when the loop has stopped.

A control socket that cannot be made (a socket folder that is not this user's alone) is one line
and the run goes on without it: the keys and SIGINT still work, and refusing to run would only
push operators to run without the check.
"""

from __future__ import annotations

from pathlib import Path

from vdlm_hil.operator.channel import ChannelError, ControlServer
from vdlm_hil.operator.console import Console, _write
from vdlm_hil.operator.control import OperatorControl
from vdlm_hil.operator.keys import HINT, KeyReader
from vdlm_hil.run.samples import EventLog


class OperatorSession:
    """See the module docstring; `console=False` (a quiet run) prints no event lines and reads no keys."""

    def __init__(self, events: EventLog, period_s: float, run_id: str, *, console: bool = True,
                 socket_folder: str | Path | None = None):
        self.control = OperatorControl(events, period_s)
        self.console = Console(events) if console else None
        self.server = None
        try:
            self.server = ControlServer(self.control, run_id, socket_folder)
            if self.server.path.stem != run_id:  # another log folder's run of the same id holds run_id.sock
                _write(f"vdlm-hil: control this run with `vdlm-hil ctl {self.server.path.stem} …`")
        except ChannelError as exc:
            _write(f"vdlm-hil: {exc}; no `vdlm-hil ctl` for this run")
        self.keys = KeyReader(self.control, notify=_write) if console else None

    @property
    def hint(self) -> str:
        """What the progress line shows of the keys ("" without a TTY)."""
        return HINT if self.keys is not None and self.keys.active else ""

    def attach(self, loop: object) -> None:
        """The run's `ControlLoop`, once it exists."""
        self.control.attach(loop)

    def poll(self) -> None:
        if self.console is not None:
            self.console.poll()

    def close(self) -> None:
        if self.keys is not None:
            self.keys.close()
        if self.server is not None:
            self.server.close()
        if self.console is not None:
            self.console.close()
