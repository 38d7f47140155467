"""Measurements from another DAQ system as CSV, read with a column mapping, for `vdlm-hil compare`.

The mapping is a TOML file: which CSV column holds which signal and in which unit, and the
conditions the CSV does not carry::

    [columns]
    t_s = { column = "Time", unit = "ms" }
    cylinder_pa = { column = "P cyl", unit = "bar(g)" }
    piston_travel_m = { column = "x_piston", unit = "mm" }
    actuator_stroke_m = { column = "hall", unit = "mm" }

    [conditions]          # optional; --delta-p-pa / --speed-rpm override
    delta_p_pa = 5e6
    speed_rpm = 40
    clockwise = true

Signals: t_s, the DAQ channels (drivers.daq.CHANNELS), displacement, setpoint, force_n. Units are
converted to SI; pressures are absolute unless the unit says gauge (`(g)` or a trailing `g`:
`bar(g)`, `psig`), which adds `[sensors] atmospheric_pressure_pa`. Angles and speeds count
counter-clockwise positive, as the rig's encoder (the motor's clockwise motoring counts down).
Anything wrong — a mapped column not in the CSV, a unit of the wrong kind, a value that is not a
number, time that does not increase — is one line naming the file, line and column (`CompareError`;
`ParameterError` for a mapping file that is not TOML or has an unknown [conditions] key).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from drivers.daq import CHANNELS
from plant.analysis import rpm_to_rad_s
from plant.parameters import check_table, read_toml
from vdlm_hil.compare.records import CompareError, Record

ATMOSPHERE_PA = 101325.0
"""Gauge → absolute (the value of `[sensors] atmospheric_pressure_pa` in the prototype)."""

_UNITS = {  # kind -> unit -> factor to SI
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6},
    "length": {"m": 1.0, "mm": 1e-3, "um": 1e-6},
    "pressure": {"pa": 1.0, "kpa": 1e3, "mpa": 1e6, "bar": 1e5, "psi": 6894.757293168},
    "angle": {"rad": 1.0, "deg": math.pi / 180, "rev": 2 * math.pi},
    "angular speed": {"rad/s": 1.0, "rpm": 2 * math.pi / 60, "deg/s": math.pi / 180},
    "force": {"n": 1.0, "kn": 1e3},
    "fraction": {"1": 1.0, "fraction": 1.0, "%": 0.01},
}
_KIND = {"t_s": "time", "actuator_stroke_m": "length", "piston_travel_m": "length", "shaft_angle_rad": "angle",
         "shaft_speed_rad_s": "angular speed", "displacement": "fraction", "setpoint": "fraction", "force_n": "force",
         **{c: "pressure" for c in CHANNELS if c.endswith("_pa")}}
SIGNALS = tuple(_KIND)
_CONDITIONS = {"delta_p_pa": lambda v: isinstance(v, (int, float)) and v > 0,
               "speed_rpm": lambda v: isinstance(v, (int, float)) and v > 0,
               "clockwise": lambda v: isinstance(v, bool)}


def unit_factor(unit: str, kind: str, where: str) -> tuple[float, float]:
    """(scale, offset) taking a value in `unit` to SI: si = value·scale + offset."""
    u = unit.strip().lower().replace(" ", "")
    gauge = False
    if kind == "pressure":
        if u.endswith("(g)"):
            u, gauge = u[:-3], True
        elif u.endswith("(a)"):
            u = u[:-3]
        elif u.endswith("g") and u[:-1] in _UNITS["pressure"]:
            u, gauge = u[:-1], True
        elif u.endswith("a") and u[:-1] in _UNITS["pressure"]:
            u = u[:-1]
    table = _UNITS[kind]
    if u not in table:
        extra = "; gauge with (g): bar(g), psig" if kind == "pressure" else ""
        raise CompareError(f"{where}: unit {unit!r} is not a{'n' if kind[0] in 'aeiou' else ''} {kind} unit "
                           f"(one of {', '.join(table)}{extra})")
    return table[u], (ATMOSPHERE_PA if gauge else 0.0)


def read_mapping(path: Path) -> tuple[dict[str, tuple[str, float, float]], dict]:
    """{signal: (column, scale, offset)} and the [conditions] table of a mapping file."""
    doc = read_toml(path)
    columns = doc.get("columns")
    if not isinstance(columns, dict) or not columns:
        raise CompareError(f"{path}: [columns]: missing (a table of signal = {{ column = ..., unit = ... }})")
    unknown = sorted(set(doc) - {"columns", "conditions"})
    if unknown:
        raise CompareError(f"{path}: [{unknown[0]}]: unknown table (expected [columns], [conditions])")
    mapping = {}
    for name, spec in columns.items():
        where = f"{path}: [columns] {name}"
        if name not in _KIND:
            raise CompareError(f"{where}: unknown signal (one of {', '.join(SIGNALS)})")
        if not isinstance(spec, dict) or not isinstance(spec.get("column"), str) or not isinstance(spec.get("unit"), str):
            raise CompareError(f"{where}: must be {{ column = \"...\", unit = \"...\" }}")
        mapping[name] = (spec["column"], *unit_factor(spec["unit"], _KIND[name], where))
    if "t_s" not in mapping:
        raise CompareError(f"{path}: [columns] t_s: missing: the time column is required")
    conditions = doc.get("conditions", {})
    check_table(conditions, _CONDITIONS, "conditions", path)
    for key, value in conditions.items():
        if isinstance(value, bool) != (key == "clockwise") or not _CONDITIONS[key](value):
            raise CompareError(f"{path}: [conditions] {key}: {value!r} is not valid "
                               f"({'true or false' if key == 'clockwise' else 'a number > 0'})")
    return mapping, conditions


def read_csv_record(path: Path, mapping_path: Path, delta_p_pa: float | None = None,
                    speed_rpm: float | None = None) -> Record:
    """The CSV's mapped columns in SI units as a `Record` (see the module docstring)."""
    mapping, conditions = read_mapping(mapping_path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise CompareError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not rows:
        raise CompareError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    index = {}
    for name, (column, _, _) in mapping.items():
        if column not in header:
            raise CompareError(f"{path}: column {column!r} (for {name} in {mapping_path}) not found; "
                               f"the columns are: {', '.join(header)}")
        index[name] = header.index(column)
    data = {name: np.empty(len(rows) - 1) for name in mapping}
    for line, row in enumerate(rows[1:], start=2):
        for name, col in index.items():
            text = row[col].strip() if col < len(row) else ""
            try:
                data[name][line - 2] = float(text) if text else math.nan
            except ValueError:
                raise CompareError(f"{path}: line {line}, column {mapping[name][0]!r}: {text!r} is not a number") from None
    for name, (_, scale, offset) in mapping.items():
        data[name] = data[name] * scale + offset
    t = data.pop("t_s")
    if t.size < 2:
        raise CompareError(f"{path}: {t.size} data rows: nothing to compare")
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if not np.all(np.isfinite(t)) or bad.size:
        k = int(bad[0]) + 1 if bad.size else int(np.flatnonzero(~np.isfinite(t))[0])
        raise CompareError(f"{path}: line {k + 2}: time column {mapping['t_s'][0]!r} does not increase "
                           f"({t[k - 1] if k else math.nan:g} s, then {t[k]:g} s)")
    dp = delta_p_pa if delta_p_pa is not None else conditions.get("delta_p_pa", math.nan)
    rpm = speed_rpm if speed_rpm is not None else conditions.get("speed_rpm", math.nan)
    speed = rpm_to_rad_s(rpm, conditions.get("clockwise", True))
    return Record(str(path), t, data, np.full(t.size, float(dp)), np.full(t.size, speed),
                  metadata={"conditions": conditions, "columns": str(mapping_path)})
