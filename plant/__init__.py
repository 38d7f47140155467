"""Physics only, no I/O, no clocks: parameters, kinematics, hydraulics, dynamics, rig, sensors.

The compiled kernels (numba, `cache=True`) keep their machine code next to the sources, in
`plant/__pycache__`. Where the package folder is not writable (a system-wide install, a read-only
image) and `NUMBA_CACHE_DIR` is not set, the cache goes to the user's cache folder
(`$XDG_CACHE_HOME` or `~/.cache`, then `vdlm-hil/numba`), else to a private folder in the temporary
folder; where none can be written, the kernels compile on every start (~11 s of CPU) after one
warning, instead of numba's "no locator available".
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path


def _private_folder(path: Path) -> bool:
    """`path` exists or was made, is writable, and is ours alone (in the shared temporary folder no
    other user may plant compiled code for us to load)."""
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
        st = path.stat()
    except OSError:
        return False
    return os.access(path, os.W_OK) and (not hasattr(os, "getuid") or (st.st_uid == os.getuid() and not st.st_mode & 0o022))


def _numba_cache_folder() -> str | None:
    """Where numba should cache, if not in the source tree; "" when the source tree or the user's
    own NUMBA_CACHE_DIR will do, None when nothing can be written."""
    here = Path(__file__).resolve().parent
    pycache = here / "__pycache__"
    if os.environ.get("NUMBA_CACHE_DIR") or os.access(pycache if pycache.is_dir() else here, os.W_OK):
        return ""
    user = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vdlm-hil" / "numba"
    uid = os.getuid() if hasattr(os, "getuid") else 0
    for candidate in (user, Path(tempfile.gettempdir()) / f"vdlm-hil-numba-{uid}"):
        if _private_folder(candidate):
            return str(candidate)
    return None


def _configure_numba_cache() -> None:
    try:
        folder = _numba_cache_folder()
    except (OSError, RuntimeError):  # no home folder, no temporary folder
        folder = None
    if folder:
        os.environ["NUMBA_CACHE_DIR"] = folder
        if "numba.core.config" in sys.modules:  # numba read its environment already
            sys.modules["numba.core.config"].CACHE_DIR = folder
    elif folder is None:
        import warnings

        from numba.core.dispatcher import Dispatcher

        warnings.warn("vdlm-hil: no writable folder for numba's cache (package folder, ~/.cache, temporary folder): "
                      "the kernels are compiled on every start", RuntimeWarning, stacklevel=2)
        Dispatcher.enable_caching = lambda self: None  # cache=True kernels compile in memory only


_configure_numba_cache()
