"""The run as data: `open_run(folder)` gives a run's samples, events, steps, summary and metadata as
pandas tables and dicts, for a notebook or an export (`vdlm-hil export`).

Everything comes from the folder's run.mcap through `mcap_log.read_run`, so a cut file (a run that
was killed: no footer, no stop document) opens too, with what its complete chunks hold and
`complete` False; summary.json is added where the folder has one.

`samples`: one row per recorded period, indexed by loop time `t_s` [s] (sorted, unique), one column
per field of the sample record (`vdlm_hil.run.samples.SAMPLE_FIELDS`, in its order: the measured
channels, the estimates, the controller's and the loop's fields); SI units, pressures absolute, NaN
where a value is not a number. Each column's unit is in `units` and in `samples.attrs["units"]`,
with its description and sensor in `attrs["descriptions"]` / `attrs["sensors"]` (the index's too,
under "t_s"): the same text as run.mcap's schemas.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from vdlm_hil import strict_json
from vdlm_hil.recording.mcap_log import RunLogError, read_run
from vdlm_hil.run.samples import FIELDS, SAMPLE_DTYPE, Event

TIME = "t_s"
"""The samples' index: loop time at the period's deadline [s]."""
COLUMNS = tuple(name for name in SAMPLE_DTYPE.names if name != TIME)
"""The samples' columns, in the sample record's order."""
EVENT_COLUMNS = tuple(Event.__dataclass_fields__)
"""The events' columns: t_s, kind, cause, channel, value, action, step."""


@dataclass(frozen=True)
class RunData:
    """One run folder as data; see the module docstring.

    `events`: one row per event (alarm, phase, fault, overrun, operator action, stop, …) in time order.
    `steps`: one row per planned campaign step (`index` from 1, as in the summary): its plan (speed,
    Δp, displacement, duration), the loop time its recorded periods span (`start_s`, `end_s`, NaN where
    none was recorded), their number, and the summary's `status` and `outcome` (None without a summary).
    `metadata`: run.mcap's start document with `stop` (its stop document, None when the run did not
    close) and `complete`.
    """

    folder: Path
    samples: pd.DataFrame
    units: dict[str, str]
    events: pd.DataFrame
    steps: pd.DataFrame
    summary: dict | None
    metadata: dict

    @property
    def complete(self) -> bool:
        """The run closed its run.mcap (a stop document and a clean end); False for a cut file."""
        return bool(self.metadata.get("complete"))

    @property
    def run_id(self) -> str:
        return str(self.metadata.get("run_id") or self.metadata.get("uid") or self.folder.name)


def run_file(path: str | Path) -> Path:
    """The run.mcap of a run folder (or the file itself); RunLogError naming what is missing."""
    path = Path(path)
    mcap = path / "run.mcap" if path.is_dir() else path
    if not path.exists():
        raise RunLogError(f"{path}: no such run folder")
    if not mcap.is_file():
        raise RunLogError(f"{path}: no run.mcap in this folder (a run with --no-logs keeps only its summary)")
    return mcap


def open_run(path: str | Path) -> RunData:
    """A run folder (or its run.mcap) as data; RunLogError (one line) when there is none to read."""
    mcap = run_file(path)
    folder = mcap.parent
    records, events, metadata = read_run(mcap)
    summary = read_summary(folder / "summary.json")
    samples = samples_frame(records, metadata)
    return RunData(folder, samples, dict(samples.attrs["units"]), events_frame(events),
                   steps_frame(metadata, records, summary), summary, metadata)


def samples_frame(records: np.ndarray, metadata: dict | None = None) -> pd.DataFrame:
    """`SAMPLE_DTYPE` records as the samples table (module docstring); `attrs` also hold the run's id
    and whether its file was complete."""
    index = pd.Index(records[TIME], name=TIME)
    frame = pd.DataFrame({name: records[name] for name in COLUMNS}, index=index)
    names = (TIME, *COLUMNS)
    frame.attrs = {
        "units": {n: FIELDS[n].unit for n in names},
        "descriptions": {n: FIELDS[n].description for n in names},
        "sensors": {n: FIELDS[n].sensor for n in names if FIELDS[n].sensor},
        "run_id": (metadata or {}).get("run_id") or (metadata or {}).get("uid"),
        "complete": bool((metadata or {}).get("complete", True)),
    }
    return frame


def events_frame(events: list[Event]) -> pd.DataFrame:
    rows = sorted((e.to_dict() for e in events), key=lambda d: d["t_s"])
    frame = pd.DataFrame(rows, columns=list(EVENT_COLUMNS))
    frame["kind"] = frame["kind"].astype(str)
    return frame.astype({"t_s": float, "value": float, "step": int})


def steps_frame(metadata: dict, records: np.ndarray, summary: dict | None) -> pd.DataFrame:
    planned = (metadata.get("campaign") or {}).get("steps") or []
    judged = {s["index"]: s for s in (summary or {}).get("steps", [])}
    rows = []
    for k, step in enumerate(planned):
        t = records[TIME][records["step"] == k]
        row = judged.get(k + 1, {})
        rows.append({"index": k + 1, "name": step.get("name"), "speed_rpm": step.get("speed_rpm"),
                     "delta_p_pa": step.get("delta_p_pa"), "displacement": step.get("displacement"),
                     "duration_s": step.get("duration_s"), "settling_time_s": step.get("settling_time_s"),
                     "start_s": float(t[0]) if len(t) else np.nan, "end_s": float(t[-1]) if len(t) else np.nan,
                     "periods": int(len(t)), "status": row.get("status"), "outcome": row.get("outcome")})
    columns = ["index", "name", "speed_rpm", "delta_p_pa", "displacement", "duration_s", "settling_time_s",
               "start_s", "end_s", "periods", "status", "outcome"]
    return pd.DataFrame(rows, columns=columns).set_index("index")


def read_summary(path: Path) -> dict | None:
    """summary.json, or None where the run has none (a cut run before `recover`); RunLogError if unreadable."""
    if not path.is_file():
        return None
    try:
        return strict_json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise RunLogError(f"{path}: not a readable summary: {exc}") from None
