"""Single keys in the run's terminal: p pause, r resume, s skip, a abort (only when stdin is a TTY
and the run is in the terminal's foreground).

The terminal goes to cbreak mode for the run (a key acts without Enter; Ctrl-C still sends SIGINT)
and back to what it was at the end, also after an error. A thread reads the keys (select with a
timeout, so it ends with the run); each goes to `OperatorControl.submit` with source "keyboard".
The abort key's reason says where it came from: a typed reason needs `vdlm-hil ctl abort --reason`.
"""

from __future__ import annotations

import os
import select
import sys
import threading

from vdlm_hil.operator.control import OperatorControl

KEYS = {"p": "pause", "r": "resume", "s": "skip", "a": "abort"}
HINT = "keys: p pause, r resume, s skip, a abort"
ABORT_REASON = "abort key in the run's terminal"


class KeyReader:
    """Reads the keys while the run goes (see the module docstring); inactive without a TTY."""

    def __init__(self, control: OperatorControl, stream=None, notify=None):
        self.control = control
        self.stream = stream or sys.stdin
        self.notify = notify or (lambda line: None)
        self.active = False
        self._saved = None
        self._stop = threading.Event()
        self._thread = None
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
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._fd], [], [], 0.2)
            if not ready:
                continue
            key = os.read(self._fd, 1).decode(errors="replace").lower()
            action = KEYS.get(key)
            if action is None:
                continue
            reply = self.control.submit(action, ABORT_REASON if action == "abort" else "", "keyboard")
            if not reply.ok:
                self.notify(f"key {key!r} ({action}): {reply.message}")

    def close(self) -> None:
        """Stop reading and give the terminal back as it was."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        if self._saved is not None:
            import termios

            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
            self._saved = None
