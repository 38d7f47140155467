"""External measurements as CSV with a column mapping: units converted, and every kind of bad file
stopped with one line naming the file, line or column."""

import csv

import numpy as np
import pytest

from vdlm_hil.cli import main
from vdlm_hil.compare.records import record_from_samples
from vdlm_hil.compare.scoring import compare
from vdlm_hil.compare.model import CompareModel, SimStep, simulated_record
from vdlm_hil.compare.csv_input import read_csv_record

MAPPING = """
[columns]
t_s = { column = "Time", unit = "ms" }
cylinder_pa = { column = "P cyl", unit = "bar(g)" }
piston_travel_m = { column = "x piston", unit = "mm" }
actuator_stroke_m = { column = "hall", unit = "mm" }
shaft_angle_rad = { column = "angle", unit = "deg" }
force_n = { column = "F act", unit = "kN" }
setpoint = { column = "set", unit = "%" }

[conditions]
delta_p_pa = 5e6
speed_rpm = 40
"""
COLUMNS = {"Time": ("t_s", 1e3, 0.0), "P cyl": ("cylinder_pa", 1e-5, -101325.0), "x piston": ("piston_travel_m", 1e3, 0.0),
           "hall": ("actuator_stroke_m", 1e3, 0.0), "angle": ("shaft_angle_rad", 180 / np.pi, 0.0),
           "F act": ("force_n", 1e-3, 0.0), "set": ("setpoint", 100.0, 0.0)}


@pytest.fixture(scope="module")
def model(proto, kin):
    return CompareModel(proto, kin)


@pytest.fixture(scope="module")
def run(model):
    samples, _, metadata = simulated_record(model, [SimStep(40.0, 5e6, 1.0, 3.0)], seed=3)
    return samples, metadata


def write_csv(path, samples, rows=None):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(COLUMNS))
        for k in rows if rows is not None else range(samples.size):
            w.writerow([f"{(samples[name][k] + offset) * scale:.9g}" for name, scale, offset in COLUMNS.values()])


@pytest.fixture
def files(tmp_path, run):
    data, mapping = tmp_path / "data.csv", tmp_path / "columns.toml"
    write_csv(data, run[0])
    mapping.write_text(MAPPING)
    return data, mapping


def test_csv_in_other_units_compares_as_the_run(model, run, files):
    """The same run as CSV (ms, bar gauge, mm, degrees, kN, %) gives the same comparison."""
    from_csv = compare(read_csv_record(*files), model)
    direct = compare(record_from_samples(*run, "run"), model)
    for name in ("piston_travel_m", "cylinder_pa", "force_n"):
        a, b = from_csv.signals[name], direct.signals[name]
        assert a.passed and a.mean_diff == pytest.approx(b.mean_diff, rel=1e-3, abs=1e-6 * abs(b.mean_model) + 1e-9)


def test_cli_compares_a_csv(files, tmp_path, capsys):
    data, mapping = files
    assert main(["compare", str(data), "--columns", str(mapping), "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("PASS") and "compare.md" in out
    assert (tmp_path / "out" / "compare.png").is_file()


def one_error_line(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vdlm-hil: ")
    return err


def test_missing_column_is_one_line(files, capsys):
    data, mapping = files
    mapping.write_text(MAPPING.replace('"P cyl"', '"P_cylinder"'))
    err = one_error_line(capsys, ["compare", str(data), "--columns", str(mapping)])
    assert "'P_cylinder'" in err and "cylinder_pa" in err and "not found" in err and "data.csv" in err


def test_wrong_unit_is_one_line(files, capsys):
    data, mapping = files
    mapping.write_text(MAPPING.replace('unit = "bar(g)"', 'unit = "mm"'))
    err = one_error_line(capsys, ["compare", str(data), "--columns", str(mapping)])
    assert "cylinder_pa" in err and "'mm'" in err and "not a pressure unit" in err


def test_stroke_in_the_wrong_unit_is_one_line(files, capsys):
    """Hall stroke declared in metres while it is in millimetres: the actuator lies far outside the
    mechanism, and the line says to check the unit."""
    data, mapping = files
    mapping.write_text(MAPPING.replace('column = "hall", unit = "mm"', 'column = "hall", unit = "m"'))
    err = one_error_line(capsys, ["compare", str(data), "--columns", str(mapping)])
    assert "outside the model's range" in err and "unit" in err


def test_non_monotonic_time_is_one_line(tmp_path, run, capsys):
    samples = run[0]
    order = list(range(200))
    order[100], order[101] = 101, 100
    data, mapping = tmp_path / "data.csv", tmp_path / "columns.toml"
    write_csv(data, samples, order)
    mapping.write_text(MAPPING)
    err = one_error_line(capsys, ["compare", str(data), "--columns", str(mapping)])
    assert "line 103" in err and "'Time'" in err and "does not increase" in err


def test_not_a_number_is_one_line(files, capsys):
    data, mapping = files
    lines = data.read_text().splitlines()
    lines[5] = lines[5].replace(lines[5].split(",")[1], "n/a", 1)
    data.write_text("\n".join(lines) + "\n")
    err = one_error_line(capsys, ["compare", str(data), "--columns", str(mapping)])
    assert "line 6" in err and "'n/a' is not a number" in err
