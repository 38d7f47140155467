"""A record from a path: a run folder, its run.mcap, or a CSV with a column mapping."""

from __future__ import annotations

from pathlib import Path

from vdlm_hil.compare.csv_input import read_csv_record
from vdlm_hil.compare.records import CompareError, Record, record_from_samples
from vdlm_hil.recording.mcap_log import RunLogError, read_run


def load_record(path: Path, delta_p_pa: float | None = None, speed_rpm: float | None = None,
                columns: Path | None = None) -> Record:
    """A run folder (its run.mcap), a run.mcap, or a CSV with a column mapping."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        if columns is None:
            raise CompareError(f"{path}: a CSV needs --columns MAPPING.toml (column, unit per signal)")
        return read_csv_record(path, columns, delta_p_pa, speed_rpm)
    mcap = path / "run.mcap" if path.is_dir() else path
    if not mcap.is_file():
        raise CompareError(f"{mcap}: no such run file")
    try:
        samples, _events, metadata = read_run(mcap)
    except RunLogError as exc:
        raise CompareError(str(exc)) from None
    return record_from_samples(samples, metadata or {}, str(mcap), delta_p_pa, speed_rpm)
