"""Run folders: the log folder checked before a run, and each run's own folder made atomically.

Before anything is run the log folder must be writable and hold `MIN_FREE_BYTES` plus
`LOG_BYTES_PER_S` per second of campaign. A run's folder is `<out>/<UTC time>-<campaign>`, made with
one `mkdir` that fails if the name is taken (atomic on every file system), then `-2`, `-3`, …: two runs
started in the same second, in one process or in two, never share a folder.
"""

from __future__ import annotations

import itertools
import shutil
from datetime import datetime, timezone
from pathlib import Path

from plant.errors import UserError, output_folder

MIN_FREE_BYTES = 100 << 20
"""Free space the log folder's file system must keep beyond the run's own files (100 MiB)."""
LOG_BYTES_PER_S = 2 << 20
"""Room asked for per second of campaign: run.mcap + run.rrd at 1 kHz take ~0.6 MB/s (measured on
the default campaign), the bus trace on can about as much again; 2 MiB/s leaves a margin."""


class LogFolderError(UserError, OSError):
    """The log folder cannot take the run: one line naming it and why."""


def check_log_folder(out: Path, duration_s: float) -> None:
    """The log folder can be written (made if missing) and its file system has room for the run."""
    output_folder(out, "log folder", LogFolderError)
    need = MIN_FREE_BYTES + int(LOG_BYTES_PER_S * duration_s)
    free = shutil.disk_usage(out).free
    if free < need:
        raise LogFolderError(f"log folder {out}: {free / 2**20:.0f} MiB free, the run needs {need / 2**20:.0f} MiB "
                             f"({duration_s:g} s × {LOG_BYTES_PER_S / 2**20:g} MiB/s + {MIN_FREE_BYTES / 2**20:g} MiB)")


def run_slug(name: str) -> str:
    """A campaign name as a folder name's part: letters, digits, - and _."""
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in name.lower()).strip("-") or "campaign"


def make_run_dir(out: Path, name: str, now: datetime | None = None) -> Path:
    """Make and return this run's own folder `out/<UTC time>-<campaign name>[-k]` (module docstring)."""
    base = f"{(now or datetime.now(timezone.utc)):%Y%m%dT%H%M%SZ}-{run_slug(name)}"
    for k in itertools.count(1):
        run_dir = out / (base if k == 1 else f"{base}-{k}")
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            pass  # taken (by this run's neighbour in the same second): the next suffix
        except OSError as exc:
            raise LogFolderError(f"run folder {run_dir}: cannot be made: {exc.strerror or exc}") from None
