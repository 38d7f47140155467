"""A load generator, so that "under load" means the same thing in every benchmark and test: N busy
processes at normal priority (SCHED_OTHER, nice 0 unless the caller is niced), N = 2 × the CPUs this
process may use by default, not pinned (the scheduler spreads them over every CPU).

    with Load() as load:            # 2 × cores busy processes until the block ends
        ...
    python -m vdlm_hil.run.loadgen [-n N] [--seconds S]   # the same from a shell, until Ctrl-C or S

Each process is a bare `while True: pass` in a fresh interpreter (no import of the project), started
at normal priority even from a real-time thread, and killed when the block ends.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time

BUSY = ("import os\n"
        "os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"  # a real-time caller's policy not inherited
        "os.sched_setaffinity(0, range(os.cpu_count()))\n"
        "while True:\n    pass\n")


def default_processes() -> int:
    """2 × the CPUs this process may use."""
    return 2 * len(os.sched_getaffinity(0))


class Load:
    """N busy processes while the context is open (see the module docstring)."""

    def __init__(self, processes: int | None = None):
        self.processes = default_processes() if processes is None else processes
        if self.processes < 0:
            raise ValueError(f"processes must be >= 0, got {self.processes!r}")
        self._procs: list[subprocess.Popen] = []

    def start(self) -> Load:
        for _ in range(self.processes):
            self._procs.append(subprocess.Popen([sys.executable, "-S", "-c", BUSY], stdin=subprocess.DEVNULL,
                                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        return self

    @property
    def running(self) -> int:
        """How many of the busy processes are alive."""
        return sum(p.poll() is None for p in self._procs)

    def stop(self) -> None:
        for p in self._procs:
            if p.poll() is None:
                p.kill()
        for p in self._procs:
            p.wait()
        self._procs.clear()

    def __enter__(self) -> Load:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vdlm_hil.run.loadgen", description=__doc__.splitlines()[0])
    parser.add_argument("-n", "--processes", type=int, default=None, help="busy processes (default: 2 × CPUs)")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    with Load(args.processes) as load:
        print(f"loadgen: {load.processes} busy processes at normal priority", flush=True)
        try:
            if args.seconds is None:
                while True:
                    time.sleep(3600)
            time.sleep(args.seconds)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
