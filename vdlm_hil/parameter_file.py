"""Which parameter file a run or a comparison used: its path and the SHA-256 of its bytes, so that a
later reader can tell whether the file at that path is still the one (`vdlm-hil identify` writes new
ones; an edited file keeps its path)."""

from __future__ import annotations

import hashlib
from pathlib import Path


def sha256(path: str | Path) -> str | None:
    """Hex SHA-256 of the file's bytes; None where there is no readable file (a model built in code)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except (OSError, ValueError):
        return None


def identity(path: str | Path) -> dict:
    """{"path", "sha256"} of a parameter file, the path as given."""
    return {"path": str(path), "sha256": sha256(path) if path else None}
