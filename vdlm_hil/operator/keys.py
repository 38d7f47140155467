"""Single keys in the run's terminal: p pause, r resume, s skip, a abort (only when stdin is a TTY
and the run is in the terminal's foreground). The abort asks for a second `a` within `CONFIRM_S`:
a key brushed by accident must not stop a run on a rig (any other key answers no, and does
nothing else; a second `a` later than that asks again).

The terminal goes to cbreak mode for the run (a key acts without Enter; Ctrl-C still sends SIGINT)
and back to what it was at the end, also after an error. A thread reads the keys (select with a
timeout, so it ends with the run); each goes to `OperatorControl.submit` with source "keyboard".
What it says goes through a queue to a thread of its own: a line written above the progress bars
(`tqdm.write`) once took 2.6 s (measured in tests/test_operator.py's terminal), and the reader then
took the answer to "abort?" past its 3 s.
The abort key's reason says where it came from: a typed reason needs `vdlm-hil ctl abort --reason`.
"""

from __future__ import annotations

import os
import queue
import select
import sys
import threading
import time

from vdlm_hil.operator.control import OperatorControl

KEYS = {"p": "pause", "r": "resume", "s": "skip", "a": "abort"}
HINT = "keys: p pause, r resume, s skip, a a abort"
ABORT_REASON = "abort key in the run's terminal"
CONFIRM_S = 3.0
CONFIRM_LINE = f"abort? press a again within {CONFIRM_S:g} s to abort (any other key: the run goes on)"
NOT_CONFIRMED = "abort not confirmed: the run goes on"


class KeyReader:
    """Reads the keys while the run goes (see the module docstring); inactive without a TTY."""

    def __init__(self, control: OperatorControl, stream=None, notify=None):
        self.control = control
        self.stream = stream or sys.stdin
        self.notify = notify or (lambda line: None)
        self._lines: queue.Queue[str | None] = queue.Queue()  # what the reader says, for `_say_lines`
        self._sayer = None
        self.active = False
        self._saved = None
        self._stop = threading.Event()
        self._thread = None
        self._abort_asked = -float("inf")  # when the first `a` came (monotonic s)
        try:
            fd = self.stream.fileno()
        except (AttributeError, OSError, ValueError):
            return
        if not os.isatty(fd):
            return
        try:  # a run started in the background (`&`) leaves the terminal alone: tcsetattr would stop it
            if os.tcgetpgrp(fd) != os.getpgrp():
                return
        except OSError:
            return
        import termios
        import tty

        self._fd = fd
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self.active = True
        self._thread = threading.Thread(target=self._run, name="vdlm-hil keys", daemon=True)
        self._sayer = threading.Thread(target=self._say_lines, name="vdlm-hil keys' lines", daemon=True)
        self._thread.start()
        self._sayer.start()

    def _say_lines(self) -> None:
        while (line := self._lines.get()) is not None:
            self.notify(line)

    def _say(self, line: str) -> None:
        """A line for the console: queued for its thread while the keys are read, else said at once."""
        if self._sayer is not None:
            self._lines.put(line)
        else:
            self.notify(line)

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._fd], [], [], 0.2)
            if not ready:
                continue
            typed = os.read(self._fd, 64).decode(errors="replace").lower()
            now_s = time.monotonic()  # keys waiting together were typed before this read: one time for all
            for key in typed:
                self.key(key, now_s)

    def key(self, key: str, now_s: float | None = None) -> None:
        """One key pressed (the module docstring); `now_s` on the monotonic clock."""
        now_s = time.monotonic() if now_s is None else now_s
        action = KEYS.get(key)
        if now_s - self._abort_asked <= CONFIRM_S:  # the answer to "abort?"
            self._abort_asked = -float("inf")
            if action != "abort":
                self._say(NOT_CONFIRMED)
                return
        elif action == "abort":
            self._abort_asked = now_s
            self._say(CONFIRM_LINE)
            return
        if action is not None:
            reply = self.control.submit(action, ABORT_REASON if action == "abort" else "", "keyboard")
            if not reply.ok:
                self._say(f"key {key!r} ({action}): {reply.message}")

    def close(self) -> None:
        """Stop reading and give the terminal back as it was."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        if self._sayer is not None:
            self._lines.put(None)  # after what is queued
            self._sayer.join(1.0)
        if self._saved is not None:
            import termios

            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
            self._saved = None
