"""The parameter file rewritten with identified values: every other line, comment and the layout kept.

A fitted key's line keeps its indentation and the column of its comment; its value becomes the
identified one and its comment `# <note>; was <BASE value> (<the old comment>)`, the note being
`identified: <run ids>, ±<1σ> <unit>`, so the provenance the file had is not lost. A block of comment lines after the file's
own header says when, from which runs, what was fitted and what was left as it was.
"""

from __future__ import annotations

import re
from pathlib import Path

from vdlm_hil.identify.targets import IdentifyError

_SECTION = re.compile(r"^\s*\[([A-Za-z0-9_]+)\]\s*(#.*)?$")
_KEY = re.compile(r"^(?P<indent>\s*)(?P<key>[A-Za-z0-9_]+)(?P<eq>\s*=\s*)(?P<value>[^#\s][^#]*?)(?P<gap>\s*)(?P<comment>#.*)?$")


def rewritten(text: str, changes: dict[tuple[str, str], tuple[float, str]], header: list[str]) -> str:
    """`text` with each (section, key) of `changes` set to (value, note), the note followed by the old
    value and comment; `header` lines (without the leading '# ') inserted after the file's first block of
    comment lines. IdentifyError if a key is missing."""
    lines = text.splitlines()
    section = None
    seen = set()
    for i, line in enumerate(lines):
        m = _SECTION.match(line)
        if m:
            section = m.group(1)
            continue
        k = _KEY.match(line)
        if not k or (section, k.group("key")) not in changes:
            continue
        value, note = changes[(section, k.group("key"))]
        old = (k.group("comment") or "").lstrip("#").strip()
        comment = f"{note}; was {k.group('value').strip()}" + (f" ({old})" if old else "")
        head = f"{k.group('indent')}{k.group('key')}{k.group('eq')}{value!r}"
        width = len(k.group("indent") + k.group("key") + k.group("eq") + k.group("value") + k.group("gap"))
        lines[i] = f"{head.ljust(width) if len(head) < width else head + ' '}# {comment}"
        seen.add((section, k.group("key")))
    missing = sorted(set(changes) - seen)
    if missing:
        sec, key = missing[0]
        raise IdentifyError(f"[{sec}] {key}: not found in the parameter file to write")
    top = 0
    while top < len(lines) and lines[top].startswith("#"):
        top += 1
    block = ["#"] + [f"# {h}" if h else "#" for h in header]
    return "\n".join(lines[:top] + block + lines[top:]) + "\n"


def write_parameter_file(base_path: str | Path, out: Path, changes: dict[tuple[str, str], tuple[float, str]],
                         header: list[str]) -> Path:
    """BASE's text with the identified values, written to `out` (its folder made)."""
    text = Path(base_path).read_text(encoding="utf-8")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(rewritten(text, changes, header), encoding="utf-8")
    return out
