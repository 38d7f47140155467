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


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("piston_diameter_m = 0.030 ", "piston_diameter_m = 3e3 ", r"\[motor\] piston_diameter_m: must be at most 0.5 m"),
    ("l4_m = 0.0429", "l4_m = 42.9", r"\[links\] l4_m: must be at most 1 m"),
    ("m13_kg = 4.06", "m13_kg = 4.06e6", r"\[inertia\] m13_kg: must be at most 1000 kg"),
    ("mu_seal = 0.4 ", "mu_seal = 3.0 ", r"\[dynamics\] mu_seal: must be at most 1 "),
    ("supply_pressure_pa = 10.44e6", "supply_pressure_pa = 1e12", r"\[servo\] supply_pressure_pa: must be at most 1e\+08 Pa"),
    ("density_kg_m3 = 870.0", "density_kg_m3 = 1.0", r"\[cylinder\] density_kg_m3: must lie in \[600, 1300\] kg/m³"),
    ("polytropic_index = 1.4 ", "polytropic_index = 14.0 ", r"\[cylinder\] polytropic_index: must lie in \[1, 1.67\]"),
    ("atmospheric_pressure_pa = 101325.0", "atmospheric_pressure_pa = 101325e3",
     r"\[sensors\] atmospheric_pressure_pa: must lie in \[50000, 110000\] Pa"),
    ("theta8_rad = 3.2128413396000273", "theta8_rad = -164.65", r"\[geometry\] theta8_rad: must lie in \[-6.28319, 6.28319\] rad"),
])
def test_values_outside_their_physical_range_are_refused(tmp_path, old, new, expected):
    assert old in TEXT
    with pytest.raises(ParameterError) as err:
        load_prototype(_write(tmp_path, TEXT.replace(old, new, 1)))
    assert re.search(expected, str(err.value)) and "(a physical range: plant/parameters.py)" in str(err.value), str(err.value)


def test_the_ranges_are_physical_not_the_prototypes_values(tmp_path):
    """Another motor of this kind loads: twice the bore and its seal, water glycol, a 21 MPa supply,
    a dry seal, an 8-lobe cam, heavier links, a geometry identified anew."""
    edits = {"piston_diameter_m = 0.030 ": "piston_diameter_m = 0.060 ", "piston_seal_d1_m = 0.030 ": "piston_seal_d1_m = 0.060 ",
             "density_kg_m3 = 870.0": "density_kg_m3 = 1080.0", "supply_pressure_pa = 10.44e6": "supply_pressure_pa = 21e6",
             "mu_seal = 0.4 ": "mu_seal = 0.9 ", "n_lobes = 7 ": "n_lobes = 8 ", "m13_kg = 4.06": "m13_kg = 40.6",
             "theta8_rad = 3.2128413396000273": "theta8_rad = 4.6", "tdc_x_m = -0.06584005802968047": "tdc_x_m = 0.25"}
    text = TEXT
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new, 1)
    proto = load_prototype(_write(tmp_path, text))
    assert proto.motor.piston_diameter_m == 0.06 and proto.cylinder.density_kg_m3 == 1080.0


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("piston_diameter_m = 0.030 ", "piston_diameter_m = 3e3 ", "[motor] piston_diameter_m: must be at most 0.5 m"),
    # in range, but the TDC moves 0.68 mm towards the head at the 119 mm end stop: 0.48 cm³ of the 30 mm bore
    ("dead_volume_m3 = 5.5e-6 ", "dead_volume_m3 = 0.4e-6 ",
     "[cylinder] dead_volume_m3: 4e-07 m³ leaves no volume at top dead centre: the piston comes 0.678 mm past"),
])
def test_run_with_parameters_out_of_range_is_one_line_exit_2(tmp_path, capsys, old, new, expected):
    """`vdlm-hil run --params` (it crashed in planning, exit 4): one line naming file and key, no run folder."""
    from vdlm_hil.cli import main

    path = _write(tmp_path, TEXT.replace(old, new, 1))
    out = tmp_path / "logs"
    assert main(["run", "--params", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vdlm-hil: {path}: ") and expected in err[0], err
    assert not out.exists()
