"""A record from a path: a run folder, its run.mcap, or a CSV with a column mapping; whether a run's
record is incomplete (`Record.incomplete`): its run.mcap cut (no footer), without a stop document
(the run did not close), or rewritten by `vdlm-hil recover` from such a file. The comparison's
headline says so first (`headline`)."""

from __future__ import annotations

from dataclasses import replace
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
    record = record_from_samples(samples, metadata or {}, str(mcap), delta_p_pa, speed_rpm)
    return replace(record, incomplete=incompleteness(mcap, samples, metadata or {}))


def incompleteness(mcap: Path, samples, metadata: dict) -> str:
    """Why a run's record is incomplete, one line ("" when its run closed its files)."""
    from vdlm_hil.recording.recover import holds, planned_periods

    held = holds(len(samples), planned_periods(metadata))
    if metadata.get("recovered"):
        return f"{mcap.name} was recovered by `vdlm-hil recover` from a run that did not close; {held}"
    if metadata.get("complete", True):
        return ""
    what = "is cut after its stop document" if metadata.get("stop") else "is cut short (no stop document)"
    return f"{mcap.name} {what}: the run did not close; {held}"


def headline(line: str, incomplete: str) -> str:
    """The comparison's headline (`scoring.summary_line`), led by what makes the record incomplete."""
    return f"INCOMPLETE: {incomplete}; {line}" if incomplete else line
