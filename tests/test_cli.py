"""The command line: lazy commands, --version, and the line between the user's errors (exit 2) and
bugs (exit 4, traceback in a crash file)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from vdlm_hil import __version__
from vdlm_hil.cli import main
from vdlm_hil.recording.mcap_log import read_run

ROOT = Path(__file__).resolve().parent.parent

SHORT = "faults"
"""The shipped 1 s hold, named as a user would (the shortest shipped campaign)."""


def git_head() -> str | None:
    """HEAD of the checkout the tests run from, asked of git here (not through vdlm_hil)."""
    if not (ROOT / ".git").exists():
        return None
    proc = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    return proc.stdout.strip() if proc.returncode == 0 else None


def test_help_imports_no_command():
    """`vdlm-hil --help` lists every command without importing any of them (nor numpy)."""
    code = ("import sys\nfrom vdlm_hil.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'numba', 'matplotlib', 'can', 'rerun', 'mcap')"
            " or m.startswith(('vdlm_hil.run', 'vdlm_hil.compare', 'vdlm_hil.analysis', 'vdlm_hil.recording'))))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[-1] == "[]", lines[-1]
    for name in ("run", "tune", "rig", "compare", "recover", "faults", "mechanism", "paper"):
        assert re.search(rf"^\s+{name}\b", proc.stdout, re.M), name


def test_version_names_the_commit(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    out = capsys.readouterr().out.strip()
    head = git_head()
    if head is None:
        assert out == f"vdlm-hil {__version__} (no git checkout)"
    else:
        assert re.fullmatch(rf"vdlm-hil {re.escape(__version__)} \(commit {head[:12]}(, dirty)?\)", out), out


def test_run_metadata_records_version_commit_and_dirty(tmp_path):
    assert main(["run", SHORT, "--out", str(tmp_path / "logs"), "--quiet"]) == 0
    (run_dir,) = (tmp_path / "logs").iterdir()
    _, _, meta = read_run(run_dir / "run.mcap")
    assert meta["software_version"] == __version__
    assert meta["software_commit"] == git_head()
    assert meta["software_dirty"] in ((True, False) if git_head() else (None,))


def test_user_error_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(tmp_path / "missing.toml"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vdlm-hil: ") and "missing.toml" in err and err.count("\n") == 1
    assert not list(tmp_path.rglob("crash-*"))


def test_bug_in_a_backend_is_reported_as_a_bug_with_exit_4(tmp_path, capsys, monkeypatch):
    """A RuntimeError raised inside the sim backend's read is not the user's input: one line saying it
    is a bug and naming the crash file in the log folder, which holds the traceback; exit code 4."""
    import drivers.sim

    def broken_read(self, *args, **kwargs):
        raise RuntimeError("deliberate fault in the backend")

    monkeypatch.setattr(drivers.sim.SimDaq, "read", broken_read)
    logs = tmp_path / "logs"
    assert main(["run", SHORT, "--out", str(logs), "--quiet", "--no-logs"]) == 4
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bug" in err and "RuntimeError: deliberate fault in the backend" in err
    (crash,) = logs.glob("crash-*.txt")
    assert str(crash) in err
    text = crash.read_text()
    assert "Traceback" in text and "broken_read" in text and f"run {SHORT}" in text


def test_a_plain_value_error_is_a_bug_and_the_crash_file_falls_back_to_the_current_folder(tmp_path, capsys, monkeypatch):
    """ValueError is no longer taken for bad input; when the output folder cannot be made, the crash
    file goes to the current folder."""
    import vdlm_hil.cli

    def broken(args):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(vdlm_hil.cli, "_mechanism", broken)
    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["mechanism", "--out", str(blocker / "sub")]) == 4
    err = capsys.readouterr().err
    assert "ValueError: operands could not be broadcast together" in err
    (crash,) = tmp_path.glob("crash-*.txt")
    assert "broken" in crash.read_text()
