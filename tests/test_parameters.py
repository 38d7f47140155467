"""The parameter file: every value sourced, every bad input one clear line."""

import re
import subprocess
import sys

import pytest

from plant.parameters import DEFAULT_PARAMETER_FILE, ParameterError, load_prototype

TEXT = DEFAULT_PARAMETER_FILE.read_text(encoding="utf-8")


def test_every_value_says_where_it_comes_from():
    for line in TEXT.splitlines():
        if re.match(r"^\s*\w+\s*=", line):
            assert re.search(r"#\s*(paper|assumed|fitted):", line), f"no source comment: {line!r}"


def test_table1_values_in_si(proto):
    assert proto.links.l4_m == 0.0429
    assert proto.inertia.i3_kgm2 == pytest.approx(7.6e-4)
    assert proto.motor.piston_area_m2 == pytest.approx(7.0686e-4, rel=1e-4)
    # 5 pistons x 7 lobes x area x 12 mm = 296.9 cc/rev (paper §2.6: "150 cc/rev – 300 cc/rev").
    assert proto.motor.displacement_full_m3 == pytest.approx(296.9e-6, rel=1e-3)


def _write(tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("l4_m = 0.0429", "l4_m = -0.0429", r"\[links\] l4_m: must be > 0, got -0.0429"),
        ("l4_m = 0.0429", "", r"\[links\] l4_m: missing"),
        ("l4_m = 0.0429", 'l4_m = "long"', r"\[links\] l4_m: must be a number"),
        ("l4_m = 0.0429", "l4_m = 0.0429\nl99_m = 1.0", r"\[links\] l99_m: unknown key"),
        ("n_lobes = 7", "n_lobes = 7.5", r"\[motor\] n_lobes: must be an integer"),
        ("rocker_branch = 1", "rocker_branch = 2", r"\[geometry\] rocker_branch: must be \+1 or -1"),
        ('motion_law = "harmonic"', 'motion_law = "square"', r"\[cam\] motion_law: unknown law"),
        ("l14_half_m = 0.150", "l14_half_m = 0.1", r"\[motor\] l14_half_m: must exceed l14_full_m"),
        ("[inertia]", "[inertai]", r"\[inertai\]: unknown section"),
        ("l3_m = 0.0312", "l3_m = nan", r"\[links\] l3_m: must be finite"),
    ],
)
def test_bad_value_names_file_key_and_problem(tmp_path, old, new, expected):
    assert old in TEXT
    path = _write(tmp_path, TEXT.replace(old, new, 1))
    with pytest.raises(ParameterError) as err:
        load_prototype(path)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(str(path))
    assert re.search(expected, message), message


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ParameterError, match="cannot read"):
        load_prototype(tmp_path / "absent.toml")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_prototype(_write(tmp_path, "[motor\nn = "))


def test_cli_reports_one_line_without_traceback(tmp_path):
    path = _write(tmp_path, TEXT.replace("l4_m = 0.0429", "l4_m = 0", 1))
    run = subprocess.run(
        [sys.executable, "-m", "vdlm_hil.cli", "mechanism", "--params", str(path), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0, run.stderr
    assert "l4_m: must be > 0" in run.stderr
    assert "Traceback" not in run.stderr
