"""`vdlm-hil export RUN --to parquet|csv|mf4`: each file read back by its own reader (pyarrow and
pandas, the csv module, asammdf) holds the values of `open_run(RUN).samples` exactly, with each
channel's unit; MDF4 as a measurement tool expects it (4.10, a channel group per run.mcap channel,
each with its time master); a cut run exports and says so; bad input is one line, exit 2."""

import csv
import json
import math
import re

import numpy as np
import pytest

import vdlm_hil
from vdlm_hil.cli import main
from vdlm_hil.recording.channels import GROUPS


@pytest.fixture(scope="module")
def run(default_run):
    return vdlm_hil.open_run(default_run)


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal value for value (NaN where the other has NaN)."""
    return np.array_equal(a, b, equal_nan=a.dtype.kind == "f" and b.dtype.kind == "f")


def export(folder, to, out, capsys):
    assert main(["export", str(folder), "--to", to, "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"{out}: 6000 samples × 25 channels, {to}"), line
    return out


def test_parquet_holds_the_samples_with_units_in_the_field_metadata(run, default_run, tmp_path, capsys):
    import pandas as pd
    import pyarrow.parquet as pq

    path = export(default_run, "parquet", tmp_path / "run.parquet", capsys)
    table = pq.read_table(path)
    assert table.column_names == ["t_s", *run.samples.columns]  # the time first, then every channel
    assert same(table.column("t_s").to_numpy(), run.samples.index.to_numpy())
    for name in run.samples.columns:
        field = table.schema.field(name)
        assert field.metadata[b"unit"].decode() == run.units[name], name
        assert same(table.column(name).to_numpy(), run.samples[name].to_numpy()), name
    assert table.schema.field("t_s").metadata[b"unit"] == b"s"
    assert table.schema.field("cylinder_pa").metadata[b"sensor"].startswith(b"pressure transducer")
    doc = json.loads(table.schema.metadata[b"vdlm_hil.run"])  # strict JSON: json.loads with no NaN
    assert doc["run_id"] == default_run.name and doc["complete"] is True and doc["stop"]["reason"] == "completed"
    events = json.loads(table.schema.metadata[b"vdlm_hil.events"])
    assert [e["cause"] for e in events] == run.events["cause"].tolist()
    back = pd.read_parquet(path)  # pandas gets the index and the units back
    pd.testing.assert_frame_equal(back, run.samples)
    assert back.attrs["units"] == run.units


def test_csv_has_the_unit_in_each_header_and_the_values_exactly(run, default_run, tmp_path, capsys):
    import pandas as pd

    path = export(default_run, "csv", tmp_path / "run.csv", capsys)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header = [re.fullmatch(r"(\w+) \[([^\]]+)\]", h).groups() for h in rows[0]]
    assert [name for name, _ in header] == ["t_s", *run.samples.columns]
    assert dict(header) == run.units
    assert len(rows) == 1 + len(run.samples)
    table = list(zip(*rows[1:]))
    assert same(np.array([float(v) for v in table[0]]), run.samples.index.to_numpy())
    for k, name in enumerate(run.samples.columns, start=1):
        column = run.samples[name].to_numpy()
        if column.dtype == np.bool_:
            values = np.array([{"True": True, "False": False}[v] for v in table[k]])
        else:
            values = np.array([math.nan if v == "" else float(v) for v in table[k]])
        assert same(values.astype(column.dtype) if column.dtype.kind != "f" else values, column), name
        assert column.dtype.kind == "f" or np.array_equal(values, column)  # integers written as integers
    back = pd.read_csv(path, index_col=0)
    assert np.array_equal(back.to_numpy(float), run.samples.to_numpy(float), equal_nan=True)


def test_mf4_opens_as_mdf_4_10_with_channel_groups_time_masters_units_and_comments(run, default_run, tmp_path, capsys):
    from asammdf import MDF

    path = export(default_run, "mf4", tmp_path / "run.mf4", capsys)
    assert path.read_bytes()[:8] == b"MDF     " and path.read_bytes()[8:12] == b"4.10"  # the ID block
    mdf = MDF(path)
    try:
        assert mdf.version == "4.10" and len(mdf.groups) == len(GROUPS)
        t = run.samples.index.to_numpy()
        for group, expected in zip(mdf.groups, GROUPS):
            assert group.channel_group.acq_name == expected.topic
            masters = [c for c in group.channels if c.channel_type == 2]  # CN type: master
            assert len(masters) == 1 and masters[0].sync_type == 1 and masters[0].unit == "s"  # sync: time
            names = [c.name for c in group.channels if c.channel_type != 2]
            assert names == list(expected.names)
            for channel in group.channels:
                if channel.channel_type == 2:
                    continue
                signal = mdf.get(channel.name)
                assert signal.unit == run.units[channel.name], channel.name
                assert signal.comment.startswith(run.samples.attrs["descriptions"][channel.name]), channel.name
                assert same(signal.timestamps, t)
                column = run.samples[channel.name].to_numpy()
                assert same(signal.samples.astype(column.dtype), column), channel.name
        assert "sensor: Omega PX4201" in mdf.get("actuator1_cap_pa").comment
        assert default_run.name in mdf.header.description and mdf.header.project == "default"
        assert mdf.header.author == run.metadata["operator"]
    finally:
        mdf.close()


def test_a_cut_run_exports_what_it_holds_and_says_so(default_run, tmp_path, capsys):
    import pyarrow.parquet as pq

    folder = tmp_path / default_run.name
    folder.mkdir()
    data = (default_run / "run.mcap").read_bytes()
    (folder / "run.mcap").write_bytes(data[:len(data) // 2])
    assert main(["export", str(folder), "--to", "parquet"]) == 0
    assert "(the run did not close: what its file holds)" in capsys.readouterr().out
    table = pq.read_table(folder / "run.parquet")
    assert 0 < table.num_rows < 6000
    assert json.loads(table.schema.metadata[b"vdlm_hil.run"])["complete"] is False


@pytest.mark.parametrize("args, message", [
    (["{run}", "--to", "xls"], "--to 'xls': not an export format (one of parquet, csv, mf4)"),
    (["{tmp}/no-run", "--to", "csv"], "{tmp}/no-run: no such run folder"),
    (["{run}", "--to", "csv", "--out", "{tmp}/missing/run.csv"], "--out {tmp}/missing/run.csv: the folder {tmp}/missing does not exist"),
    (["{run}", "--to", "csv", "--out", "{tmp}"], "--out {tmp}: is a folder; give a file name"),
    (["{run}", "--out", "{tmp}/run.txt"], "--to: give the format, one of parquet, csv, mf4"),
])
def test_bad_input_is_one_line_and_exit_2(default_run, tmp_path, capsys, args, message):
    values = {"run": default_run, "tmp": tmp_path}
    assert main(["export", *(a.format(**values) for a in args)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"vdlm-hil: {message.format(**values)}"), err
