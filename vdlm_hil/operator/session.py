"""The operator's side of one run, set up and torn down together: the command state
(`OperatorControl`), the control socket (`ControlServer`), the keys (`KeyReader`, only on a TTY),
the console lines (`Console`). The runner makes one for the run's `ControlLoop` before the steps, polls it from its
progress thread and closes it when the loop has stopped.

The control socket is watched: each poll asks its `health()`. When it stops working during the
run (its thread ended, its socket file removed), the operator's `vdlm-hil ctl abort` may no longer
arrive: the run says so on the console (also a quiet one) and in its events (kind "operator",
action "channel_lost"), then does what `[safe_state] on_control_lost` says: "abort" (the default)
stops the run with the valve safe, stop reason "control channel lost: …", exit 3; "continue" goes
on with the keys and SIGINT.

A control socket that cannot be made at the start (its folder cannot be had, the path is too long
for a Unix socket) is one line and an event, and the run goes on without it: the keys and SIGINT
still work, and refusing to run would only push operators to run without the check. A socket folder
that is not this user's alone is no such case: the run takes a private one beside it and names it.
"""

from __future__ import annotations

from pathlib import Path

from vdlm_hil.operator.channel import ChannelError, ControlServer
from vdlm_hil.operator.console import Console, _write
from vdlm_hil.operator.control import OperatorControl
from vdlm_hil.operator.keys import HINT, KeyReader
from vdlm_hil.run.samples import Event, EventKind, EventLog
from vdlm_hil.text import printable

CHANNEL = "control socket"
"""The event channel of what the session says about the control socket."""


class OperatorSession:
    """See the module docstring; `console=False` (a quiet run) prints no event lines and reads no keys;
    `on_control_lost`: the campaign's `[safe_state] on_control_lost`."""

    def __init__(self, events: EventLog, period_s: float, run_id: str, loop: object, *, console: bool = True,
                 socket_folder: str | Path | None = None, on_control_lost: str = "abort"):
        self.control = OperatorControl(events, period_s)
        self.control.attach(loop)  # before the socket exists: a command that finds the socket finds the run
        self.console = Console(events, period_s=period_s) if console else None
        self.on_control_lost = on_control_lost
        self.server = None
        self.lost = ""  # why the control socket stopped working, once it has
        try:
            self.server = ControlServer(self.control, run_id, socket_folder)
            if self.server.notice:
                self._say(f"control socket: {self.server.notice}")
            if self.server.path.stem != run_id:  # another log folder's run of the same id holds run_id.sock
                self._say(f"control this run with `vdlm-hil ctl {self.server.path.stem} …`", event=False)
        except ChannelError as exc:
            self._say(f"{exc}; no `vdlm-hil ctl` for this run")
        self.keys = KeyReader(self.control, notify=_write) if console else None

    def _say(self, line: str, event: bool = True, action: str = "channel") -> None:
        """A line on the console (the console's own event line where there is one) and, with `event`, an event."""
        if event:
            self.control.events.append(Event(self.control.now_s(), EventKind.OPERATOR, line, CHANNEL, action=action,
                                             step=self.control.step))
        if not event or self.console is None:
            _write(printable(f"vdlm-hil: {line}"))

    @property
    def hint(self) -> str:
        """What the progress line shows of the keys ("" without a TTY)."""
        return HINT if self.keys is not None and self.keys.active else ""

    def poll(self) -> None:
        if self.server is not None and not self.lost:
            why = self.server.health()
            if why:
                self._channel_lost(why)
        if self.console is not None:
            self.console.poll()

    def _channel_lost(self, why: str) -> None:
        """The policy first, then the line: the loop stops at its next period, not once the console's
        write returns (a slow terminal's took seconds; a run once ended as completed meanwhile)."""
        self.lost = why
        if self.on_control_lost == "continue":
            then = "the run goes on ([safe_state] on_control_lost = \"continue\"): the keys and Ctrl-C still work"
        else:
            self.control.stop(f"control channel lost: {why}")
            then = "the run stops with the valve safe ([safe_state] on_control_lost = \"abort\")"
        self._say(f"control channel lost: {why}; `vdlm-hil ctl` cannot reach this run; {then}", action="channel_lost")

    def close(self) -> None:
        if self.keys is not None:
            self.keys.close()
        if self.server is not None:
            self.server.close()
        if self.console is not None:
            self.console.close()
