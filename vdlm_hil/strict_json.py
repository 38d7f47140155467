"""Strict JSON for every file the program writes: a number that is not finite (NaN, ±inf) is null.

Python's `json.dumps` writes `NaN` and `Infinity`, which no strict parser (JavaScript's JSON.parse,
jq, serde_json) accepts. Here NaN/inf become null, numpy scalars and arrays their Python values,
paths and other objects their text; `allow_nan=False` makes a value that slipped through an error
here rather than a file nobody can read.
"""

from __future__ import annotations

import json
import math
from pathlib import PurePath
from typing import Any

import numpy as np


def clean(value: Any) -> Any:
    """The value with NaN/inf as None, numpy values as Python ones, tuples as lists, paths as text."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, PurePath):
        return str(value)
    return str(value)


def dumps(value: Any, indent: int | None = 2, ensure_ascii: bool = False, **kwargs) -> str:
    """Strict JSON text of a value (see the module docstring); UTF-8 text unless `ensure_ascii`."""
    return json.dumps(clean(value), indent=indent, allow_nan=False, ensure_ascii=ensure_ascii, **kwargs)


def loads(text: str) -> Any:
    """Parse JSON strictly: `NaN`, `Infinity` and `-Infinity` are errors, as in every other parser."""
    def refuse(name: str):
        raise ValueError(f"not strict JSON: {name}")
    return json.loads(text, parse_constant=refuse)
