"""What is watched beside the loop: checks called every `interval_s` from one thread of their own,
off the loop's schedule (the progress bar's update, a log sink's failure that stops the run).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

WATCH_INTERVAL_S = 0.2
"""How often the checks run: a failed log sink stops the run within this time."""


class Watch:
    """Calls each check every `interval_s` from its own thread until `close()` (which joins it)."""

    def __init__(self, *checks: Callable[[], None], interval_s: float = WATCH_INTERVAL_S):
        self.checks, self.interval_s = checks, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vdlm-hil watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            for check in self.checks:
                check()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
