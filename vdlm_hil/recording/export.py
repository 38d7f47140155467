"""`vdlm-hil export RUN --to parquet|csv|mf4 [--out FILE]`: a run's samples (`open_run(RUN).samples`)
in a file that a notebook, a spreadsheet or a measurement tool (asammdf, CANape) opens.

Every format holds the same table: the time `t_s` [s] and one column per field of the sample
record, SI units, each with its unit; the values are the run's (floats written so that they read
back exactly). A cut run exports what its file holds, and says it is incomplete.

- Parquet (pyarrow): column `t_s` (pandas reads it back as the index) and one per field; each
  field's metadata holds `unit`, `description` and, for a measured channel, `sensor`; the schema's
  metadata holds `vdlm_hil.run` (strict JSON: the run's start document, its stop, `complete`) and
  `vdlm_hil.events` (the run's events), besides pyarrow's own `pandas`.
- CSV: one header row, each name with its unit in square brackets (`t_s [s]`, `cylinder_pa [Pa]`,
  `displacement [1]`), then one row per period; an empty cell where a value is not a number,
  `True`/`False` for `safe_state`. A header suffix rather than a unit row keeps every column
  numeric for any reader (`pandas.read_csv(path, index_col=0)`, a spreadsheet).
- MDF4 (asammdf, version 4.10): one channel group per run.mcap channel (`/actuator/pressures`,
  `/actuator/position`, `/motor/cylinder`, `/controller`, `/timing`: its acquisition name, its
  title the group's comment), each with its own time master channel `time` [s] (loop time, the
  header's start time the run's start) and the group's fields, each with its unit and its
  description (and sensor) as comment; booleans as 0/1. NaN stays NaN (IEEE floats; no
  invalidation bits). The header names the run, campaign, operator and rig.

Bad input is one line and exit 2: no such run, a format not offered, an --out that cannot be written.
"""

from __future__ import annotations

import argparse
import os
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from plant.errors import OptionError, OutputFolderError
from vdlm_hil import strict_json
from vdlm_hil.recording.channels import GROUPS
from vdlm_hil.recording.run_data import TIME, RunData, open_run

FORMATS = {"parquet": ".parquet", "csv": ".csv", "mf4": ".mf4"}
"""Export format → the default file's suffix (`RUN/run<suffix>`)."""
MDF_VERSION = "4.10"
"""What asammdf writes: MDF 4.10, which asammdf's GUI and CANape read."""


def write_parquet(run: RunData, path: Path) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(run.samples, preserve_index=True)
    table = table.select([TIME, *run.samples.columns])  # the time first (pandas still reads it as the index)
    attrs = run.samples.attrs
    fields = []
    for f in table.schema:
        meta = {"unit": attrs["units"][f.name], "description": attrs["descriptions"][f.name]}
        if f.name in attrs["sensors"]:
            meta["sensor"] = attrs["sensors"][f.name]
        fields.append(f.with_metadata(meta))
    meta = dict(table.schema.metadata or {})
    meta[b"vdlm_hil.run"] = strict_json.dumps(run.metadata, indent=None).encode()
    meta[b"vdlm_hil.events"] = strict_json.dumps(run.events.to_dict("records"), indent=None).encode()
    pq.write_table(table.cast(pa.schema(fields, metadata=meta)), path)
    return path


def csv_header(name: str, unit: str) -> str:
    """A CSV column's header: the name with its unit in square brackets."""
    return f"{name} [{unit}]"


def write_csv(run: RunData, path: Path) -> Path:
    units = run.samples.attrs["units"]
    frame = run.samples.rename(columns={c: csv_header(c, units[c]) for c in run.samples.columns})
    frame.to_csv(path, index_label=csv_header(TIME, units[TIME]))
    return path


def write_mf4(run: RunData, path: Path) -> Path:
    from asammdf import MDF, Signal

    samples, attrs = run.samples, run.samples.attrs
    t = samples.index.to_numpy(dtype=np.float64)
    mdf = MDF(version=MDF_VERSION)
    meta = run.metadata
    camp = meta.get("campaign") or {}
    stop = (meta.get("stop") or {}).get("reason")
    mdf.header.comment = (f"vdlm-hil run {run.run_id}; campaign {camp.get('name')}; backend {meta.get('backend')}; "
                          f"stop: {stop or 'none (the run did not close)'}; "
                          f"{'complete' if run.complete else 'incomplete: what the cut file held'}")
    # after the comment: asammdf keeps these as the comment's common properties
    mdf.header.author = str(meta.get("operator") or camp.get("operator") or "")
    mdf.header.project = str(camp.get("name") or "")
    mdf.header.subject = str(camp.get("rig") or "")
    if meta.get("time_origin_ns"):
        mdf.header.start_time = datetime.fromtimestamp(meta["time_origin_ns"] / 1e9, tz=timezone.utc)
    for group in GROUPS:
        signals = []
        for name in group.names:
            values = samples[name].to_numpy()
            if values.dtype == np.bool_:
                values = values.astype(np.uint8)
            sensor = attrs["sensors"].get(name)
            comment = attrs["descriptions"][name] + (f"; sensor: {sensor}" if sensor else "")
            signals.append(Signal(values, t, name=name, unit=attrs["units"][name], comment=comment))
        mdf.append(signals, acq_name=group.topic, comment=group.title, common_timebase=True)
    mdf.save(path, overwrite=True)
    mdf.close()
    return path


WRITERS = {"parquet": write_parquet, "csv": write_csv, "mf4": write_mf4}


def check_format(to: str) -> None:
    if to not in WRITERS:
        raise OptionError(f"--to {to!r}: not an export format (one of {', '.join(FORMATS)})")


def export_run(run: str | Path | RunData, to: str, out: str | Path | None = None) -> Path:
    """Write a run's samples as `to` (parquet, csv, mf4) to `out` (default `RUN/run.<suffix>`); the path.
    OptionError for a format not offered, OutputFolderError for a file that cannot be written."""
    check_format(to)
    data = run if isinstance(run, RunData) else open_run(run)
    path = Path(out) if out is not None else data.folder / f"run{FORMATS[to]}"
    _check_writable(path)
    try:
        return WRITERS[to](data, path)
    except OSError as exc:
        raise OutputFolderError(f"--out {path}: cannot be written: {exc.strerror or exc}") from None


def _check_writable(path: Path) -> None:
    """`path` can be made or replaced: its folder exists and takes files, it is not a folder."""
    folder = path.parent
    if path.is_dir():
        raise OutputFolderError(f"--out {path}: is a folder; give a file name")
    if not folder.is_dir():
        raise OutputFolderError(f"--out {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise OutputFolderError(f"--out {path}: not writable")


def add_parser(sub) -> None:
    """Register `vdlm-hil export`."""
    p = sub.add_parser("export", help="write a run's samples as Parquet, CSV or MDF4, with their units")
    p.add_argument("run", help="the run's folder, logs/<run-id>/, or its run.mcap")
    p.add_argument("--to", metavar="|".join(FORMATS),
                   help="the format (default: from the suffix of --out)")
    p.add_argument("--out", metavar="FILE", help="the file to write (default: RUN/run.parquet, run.csv or run.mf4)")
    p.set_defaults(func=_command)


def _command(args: argparse.Namespace) -> int:
    to = args.to
    if to is None:
        suffix = Path(args.out).suffix.lower() if args.out else ""
        to = next((name for name, s in FORMATS.items() if s == suffix), None)
        if to is None:
            raise OptionError(f"--to: give the format, one of {', '.join(FORMATS)} (or an --out ending in "
                              f"{', '.join(FORMATS.values())})")
    check_format(to)  # before the run is read: a typo costs nothing
    run = open_run(args.run)
    path = export_run(run, to, args.out)
    note = "" if run.complete else " (the run did not close: what its file holds)"
    print(f"{path}: {len(run.samples)} samples × {run.samples.shape[1]} channels, {to}{note}")
    return 0
