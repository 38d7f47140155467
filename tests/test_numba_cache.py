"""Where numba's cache goes when the package folder cannot take it (plant/__init__.py): the user's
cache folder, else a private temporary folder, else no cache with one warning — never numba's
"no locator available". Each case in a fresh interpreter, the package folder (or every folder) made
unwritable to `os.access` before `plant` is imported; the real read-only install is tests/test_install.py."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

PROBE = """
import importlib.util, json, os, warnings
plant_dir = importlib.util.find_spec("plant").submodule_search_locations[0]
real_access = os.access
def access(path, mode, **kw):
    if {everything} or str(path).startswith(plant_dir):
        return False
    return real_access(path, mode, **kw)
os.access = access
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import plant.dam  # decorating a cache=True kernel is where numba looks for a cache folder
from numba.core.caching import NullCache
print(json.dumps({{"cache_dir": os.environ.get("NUMBA_CACHE_DIR"), "warnings": [str(w.message) for w in caught],
                  "cached": not isinstance(plant.dam.dyad_solve._cache, NullCache)}}))
"""


def probe(tmp_path, everything=False, **env) -> dict:
    full = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    full.update(HOME=str(tmp_path / "home"), TMPDIR=str(tmp_path / "tmp"), **env)
    (tmp_path / "home").mkdir(exist_ok=True)
    (tmp_path / "tmp").mkdir(exist_ok=True)
    proc = subprocess.run([sys.executable, "-c", PROBE.format(everything=everything)], capture_output=True,
                          text=True, env=full, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_package_folder_unwritable_uses_the_user_cache_folder(tmp_path):
    out = probe(tmp_path)
    assert out == {"cache_dir": str(tmp_path / "home" / ".cache" / "vdlm-hil" / "numba"), "warnings": [], "cached": True}
    out = probe(tmp_path, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert out["cache_dir"] == str(tmp_path / "xdg" / "vdlm-hil" / "numba") and out["cached"]


def test_nothing_writable_runs_uncached_with_one_warning(tmp_path):
    out = probe(tmp_path, everything=True)
    assert out["cache_dir"] is None and not out["cached"]
    assert len(out["warnings"]) == 1 and "compiled on every start" in out["warnings"][0]
