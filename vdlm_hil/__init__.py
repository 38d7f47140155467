"""The HIL application: loop, controller, safety, logging, campaigns, comparison, paper, CLI.

`__version__` is the installed distribution's version; `build_info()` adds, when the package is
imported from a git checkout (the source tree, editable install), the commit and whether tracked
files differ from it. It runs git once, on first call, so importing stays cheap.

`open_run(folder)` (`vdlm_hil.recording.run_data`): a run as pandas tables; imported on first use,
so that `import vdlm_hil` (and `vdlm-hil --help`) does not load pandas and the run log readers.
"""

from __future__ import annotations

import functools
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

try:
    __version__ = version("vdlm-hil")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0+unknown"


@functools.cache
def build_info() -> dict:
    """{"version", "commit", "dirty"}: commit (40 hex digits) and dirty (tracked files changed; untracked
    files do not count, as in `git describe --dirty`) of the checkout the package is imported from;
    both None when it is not imported from a checkout (a wheel install) or git cannot tell."""
    root = Path(__file__).resolve().parent.parent
    commit, dirty = None, None
    if (root / ".git").exists():  # a directory in a clone, a file in a worktree
        try:
            head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
            status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True, timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            head = status = None
        if head is not None and head.returncode == 0 and status.returncode == 0:
            commit, dirty = head.stdout.strip(), bool(status.stdout.strip())
    return {"version": __version__, "commit": commit, "dirty": dirty}


def __getattr__(name: str):
    """`vdlm_hil.open_run`, imported when first asked for."""
    if name == "open_run":
        from vdlm_hil.recording.run_data import open_run

        return open_run
    raise AttributeError(f"module 'vdlm_hil' has no attribute {name!r}")
