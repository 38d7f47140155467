"""A plain install works like the source tree: `pip install .` (not editable) into a fresh virtual
environment, then `vdlm-hil run` from an empty folder passes with the shipped campaign and rig
config; and `plant` imports and compiles with the package folder and HOME read-only (numba's cache
goes to a private temporary folder instead of failing with "no locator available").

Slow (about 1.5 minutes idle, 3.5 at load 8: the install, then a first run that compiles the kernels): `.ci/run` and the
vcan workflow run it with `-m slow`."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def run(cmd, **kwargs):
    proc = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert proc.returncode == 0, f"{cmd}: exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv with the package installed from a clean copy of the source (no build/ left over)."""
    base = tmp_path_factory.mktemp("install")
    src = base / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "logs", "build", "*.egg-info",
                                                                "__pycache__", ".pytest_cache", ".hypothesis"))
    venv = base / "venv"
    run([sys.executable, "-m", "venv", str(venv)])
    python = venv / "bin" / "python"
    run([str(python), "-m", "pip", "install", "-q", str(src)], timeout=900)
    purelib = Path(run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    assert not (purelib / "vdlm_hil.egg-link").exists() and (purelib / "vdlm_hil" / "campaigns" / "default.toml").is_file()
    return venv, purelib


def test_plain_install_runs_the_default_campaign_from_an_empty_folder(installed, tmp_path):
    venv, _ = installed
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {**os.environ, "HOME": str(tmp_path)}
    env.pop("PYTHONPATH", None)
    run([str(venv / "bin" / "vdlm-hil"), "run", "--quiet"], cwd=empty, env=env, timeout=600)
    (run_dir,) = (empty / "logs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "passed" and len(summary["steps"]) == 5
    assert (run_dir / "run.mcap").stat().st_size > 0 and (run_dir / "run.rrd").stat().st_size > 0
    version = run([str(venv / "bin" / "vdlm-hil"), "--version"], cwd=empty, env=env).stdout
    assert version.strip().endswith("(no git checkout)")


def read_only(paths: list[Path], cmd: list[str]) -> list[str]:
    """`cmd` with `paths` read-only: for root (whom file modes do not stop) through read-only bind
    mounts in a private mount namespace, else by the caller clearing the write bits."""
    if os.geteuid() != 0:
        return cmd
    if shutil.which("unshare") is None:
        pytest.skip("running as root without unshare: cannot make a folder read-only")
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"running as root and unshare -m fails: {probe.stderr.decode().strip()}")
    mounts = " && ".join(f"mount --bind '{p}' '{p}' && mount -o remount,ro,bind '{p}' '{p}'" for p in paths)
    return ["unshare", "-m", "sh", "-c", mounts + ' && exec "$@"', "sh", *cmd]


def test_import_with_package_folder_and_home_read_only(installed, tmp_path):
    """The kernels compile and cache without a writable package folder or HOME, and without the
    "run uncached" warning (turned into an error here): a private folder in TMPDIR takes the cache."""
    venv, purelib = installed
    home = tmp_path / "home"
    home.mkdir()
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    code = ("import os, plant\nfrom plant.parameters import load_prototype\nfrom plant.rig import Rig\n"
            "rig = Rig(load_prototype(), 40.0, 5e6, 0.121, seed=1)\nrig.step(0.0, 1e-3)\n"
            "print(os.environ['NUMBA_CACHE_DIR'])")
    cmd = read_only([purelib, home], [str(venv / "bin" / "python"), "-W", "error::RuntimeWarning", "-c", code])
    env = {**os.environ, "HOME": str(home), "TMPDIR": str(tmp)}
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("XDG_CACHE_HOME", None)
    modes = {}
    if os.geteuid() != 0:
        packages = [purelib / name for name in ("plant", "drivers", "vdlm_hil")]
        for p in [home, *packages, *(q for pkg in packages for q in pkg.rglob("*"))]:
            if p.is_dir():
                modes[p] = p.stat().st_mode
                p.chmod(modes[p] & ~0o222)
    try:
        proc = run(cmd, cwd=tmp_path, env=env, timeout=600)
    finally:
        for p, mode in modes.items():
            p.chmod(mode)
    cache = Path(proc.stdout.strip().splitlines()[-1])
    assert cache.parent == tmp and cache.name.startswith("vdlm-hil-numba-")
    assert list(cache.rglob("*.nbi")), "nothing was cached"
