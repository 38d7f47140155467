"""`vdlm-hil mechanism`: the table and the drawing a user gets."""

import numpy as np
import pytest

from vdlm_hil.cli import main


def test_mechanism_prints_table_and_writes_png(tmp_path, capsys):
    assert main(["mechanism", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    table = {float(r[0]): (float(r[1]), float(r[2]), float(r[3])) for r in rows}
    assert len(table) == 11
    assert table[121.0][0] == pytest.approx(12.0, abs=0.05) and table[121.0][2] == pytest.approx(296.9, rel=0.01)
    assert table[150.0][0] == pytest.approx(6.0, abs=0.05) and table[150.0][2] == pytest.approx(148.4, rel=0.01)
    png = tmp_path / "mechanism.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 20_000


def test_unwritable_output_folder_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["mechanism", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vdlm-hil: output folder {blocker / 'sub'}: not writable") and err.count("\n") == 1


def test_every_subcommand_has_help(capsys):
    """`--help` of the command and of each subcommand prints and exits 0 (argparse formats '%')."""
    from vdlm_hil.cli import build_parser

    commands = build_parser()._subparsers._group_actions[0].choices
    for argv in [[]] + [[name] for name in commands]:
        with pytest.raises(SystemExit) as done:
            build_parser(argv).parse_args(argv + ["--help"])
        assert done.value.code == 0
    assert "mechanism" in capsys.readouterr().out


def test_negative_worker_count_is_one_line(capsys):
    assert main(["paper", "--workers", "-3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "vdlm-hil: --workers: must be >= 0 (0: one per core), got -3"


def test_a_half_force_target_without_an_identification_or_not_finite_is_one_line(capsys):
    assert main(["mechanism", "--half-force-n", "-3000"]) == 2
    assert capsys.readouterr().err.strip() == "vdlm-hil: --half-force-n: a target of --choose-geometry; give both, or neither"
    assert main(["mechanism", "--choose-geometry", "--half-force-n", "nan"]) == 2
    assert capsys.readouterr().err.strip() == "vdlm-hil: --half-force-n: must be a finite force in newtons, got nan"


def test_identified_geometry_prints_as_valid_toml(proto):
    """--choose-geometry's output parses as TOML and gives back the geometry exactly (floats by repr)."""
    import tomllib

    from plant.geometry_design import Identification, ModelOffsets, SizingCheck, design_figures
    from vdlm_hil.analysis.mechanism import GEOMETRY_FIELDS, geometry_toml

    m = proto.motor
    sizing = SizingCheck(8900.0, 6100.0, (148.0, 33e6, m.l14_full_m, m.l14_half_m, 0.025),
                         (40.0, 33e6, m.l14_half_m, m.l14_full_m, 0.025))
    ident = Identification(proto, design_figures(proto), -1859.6, 2451.0, ModelOffsets(-60.0, 850.0, 360.0), 3.9, 512,
                           4200.0, sizing, True)
    parsed = tomllib.loads(geometry_toml(ident, 30.0))
    assert parsed == {name: getattr(proto.geometry, name) for name in GEOMETRY_FIELDS}
    assert "np.float64" not in geometry_toml(ident, 30.0)


@pytest.mark.slow
def test_choose_geometry_meets_its_targets(proto):
    """The whole identification (in this process, a short search from the file's geometry and the
    study's starts): stroke 6.000 mm at 0.150 m within 0.01 mm, the full model's holding force within
    0.1 % of −1859.6 N, the full model's forces of the paper's grid at T_s >= 25 ms within the paper's
    sizing (2 × 328 mm² and 2 × 299 mm² at 13.79 MPa, typed in here), the phase limit and the
    transmission floor held."""
    from plant.geometry_design import HOLDING_TARGET, PHASE_LIMIT_DEG, TRANSMISSION_FLOOR_RAD, choose_geometry

    ident = choose_geometry(proto, seeds=16, random_starts=1)
    f = ident.figures
    assert ident.feasible
    assert f.stroke_half_m == pytest.approx(0.006, abs=1e-5)
    assert ident.holding_force_n == pytest.approx(HOLDING_TARGET.force_n, rel=1e-3)
    assert ident.sizing.extension_n <= 2 * 328e-6 * 13.79e6 and ident.sizing.retraction_n <= 2 * 299e-6 * 13.79e6
    assert f.max_phase_shift_deg <= PHASE_LIMIT_DEG + 1e-6
    assert f.worst_transmission_deg >= np.rad2deg(TRANSMISSION_FLOOR_RAD)


@pytest.mark.slow
def test_half_force_target_steers_the_identification(proto):
    """--half-force-n adds a target: a short search aimed at −3 kN at 50 % ends far nearer to it
    than the file's geometry (+4.2 kN at 22 MPa); the printed TOML states the 50 % force and its target."""
    import tomllib

    from plant.geometry_design import choose_geometry, design_figures
    from vdlm_hil.analysis.mechanism import geometry_toml

    before = design_figures(proto).holding_forces_proxy_n[-1]
    ident = choose_geometry(proto, seeds=16, random_starts=1, max_evaluations=16, half_force_n=-3000.0)
    after = ident.figures.holding_forces_proxy_n[-1]
    assert abs(after + 3000.0) < 0.5 * abs(before + 3000.0)
    text = geometry_toml(ident, 1.0)
    assert "study target -3000.0 N" in text
    tomllib.loads(text)
