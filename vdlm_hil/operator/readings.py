"""Values in the units an operator reads: MPa, mm, kN, %, ms, rpm (SI everywhere else).

An alarm watches a signal (`vdlm_hil.run.safety.signal_names`); its unit is found in this order,
so that a new alarm (a `residual:<what>` of the model twin, a campaign's own) needs no entry here:
the signal's own entry or its prefix's in `SIGNAL_UNITS` (`age_periods:…` counts periods), then the
sample field it names (`FIELDS`: `actuator1_cap_pa` is Pa), then the unit suffix of its last part
(the house's naming rule: `residual:force_n` is in N, `l14_m` in m). `OPERATOR_UNITS` then maps the
SI unit to what the console shows; a period count is shown as time at the run's period.

`alarm_text` rewrites the cause `vdlm_hil.run.safety.Safety` gives an alarm (`name: 2.2854e+07 above
1.6e+07 [(setting)]`, its numbers in the signal's SI unit) into that unit, one line; a cause of
any other form is left as it is.
"""

from __future__ import annotations

import math
import re

from vdlm_hil.run.samples import FIELDS

SIGNAL_UNITS = {"age_periods": "periods", "frozen_periods": "periods", "rig_alive": "bool", "bad_frames": "frames",
                "foreign_frames": "frames", "overruns": "overruns"}
"""Signals (or the prefix before a signal's ':') whose unit is not a sample field's."""
SUFFIX_UNITS = (("_rad_s", "rad/s"), ("_pa", "Pa"), ("_n", "N"), ("_m", "m"), ("_s", "s"), ("_rad", "rad"))
"""A name's unit suffix (`pressure_pa`), longest first where two share an end."""
OPERATOR_UNITS = {"Pa": ("MPa", 1e-6, 2), "m": ("mm", 1e3, 2), "N": ("kN", 1e-3, 2), "1": ("%", 100.0, 2),
                  "s": ("ms", 1e3, 1), "rad/s": ("rpm", 60.0 / (2.0 * math.pi), 1), "rad": ("°", 180.0 / math.pi, 1),
                  "periods": ("ms", None, 1)}
"""SI unit → (unit shown, scale, decimals); a period count is scaled by the run's period (ms)."""
_CAUSE = re.compile(r"^(?P<name>.+?): (?P<value>\S+) (?P<side>above|below) (?P<limit>\S+)(?P<rest>( \(.*\))?)$")


def signal_unit(signal: str) -> str:
    """The SI unit of an alarm's signal ("" when none is known: a plain number)."""
    head, _, _ = signal.partition(":")
    last = signal.rsplit(":", 1)[-1]
    for key in (signal, head):
        if key in SIGNAL_UNITS:
            return SIGNAL_UNITS[key]
    if last in FIELDS:
        return FIELDS[last].unit
    return next((unit for suffix, unit in SUFFIX_UNITS if last.endswith(suffix)), "")


def reading(value: float, unit: str, period_s: float | None = None) -> str:
    """`value` (in SI `unit`) as the console shows it: "22.85 MPa", "20.0 ms", "not a number"."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "not a number"
    if unit == "bool":
        return "true" if value >= 0.5 else "false"
    shown = OPERATOR_UNITS.get(unit)
    if shown is None or (shown[1] is None and not period_s):
        return f"{value:.4g}" + (f" {unit}" if unit and unit != "1" else "")
    label, scale, decimals = shown
    return f"{value * (scale if scale is not None else 1e3 * period_s):.{decimals}f} {label}"


def alarm_text(cause: str, signal: str, period_s: float | None = None) -> str:
    """An alarm's cause with its value and limit in the signal's operator unit (module docstring):
    "over_pressure:actuator1_cap_pa: 22.85 MPa, above its limit of 16.00 MPa"."""
    m = _CAUSE.match(cause)
    if m is None:
        return cause
    try:
        value, limit = float(m["value"]), float(m["limit"])
    except ValueError:
        return cause
    unit = signal_unit(signal)
    shown, bound = reading(value, unit, period_s), reading(limit, unit, period_s)
    if unit == "bool":
        return f"{m['name']}: {shown}, expected {'false' if m['side'] == 'above' else 'true'}{m['rest']}"
    relation = "at" if shown == bound else m["side"]  # 20.000001 periods "above" 20: the same at this precision
    return f"{m['name']}: {shown}, {relation} its limit of {bound}{m['rest']}"
