"""Text from files and operators made safe to show: control characters written as visible escapes.

A campaign's name, a step's name, an operator's note, a stop reason or a file's path may hold
control characters: an ANSI escape that recolours or clears the operator's terminal, a carriage
return that overwrites the line before, a newline that forges a row of a table, a bidirectional
override that shows a name reversed. Every text output (the console, summary.md, report.html,
`vdlm-hil runs`, `vdlm-hil ctl`, the one-line errors) passes such text through `printable`, which
writes each one as its Python escape (`\\x1b`, `\\n`, `\\u202e`); JSON escapes them by its own rules.
"""

from __future__ import annotations

import html
import unicodedata

_HIDDEN = frozenset(("Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"))
"""Unicode categories shown as escapes: controls, format characters (bidi overrides, zero-width),
surrogates, private use, unassigned, line and paragraph separators. Spaces (Zs) stay."""
_NAMED = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def _escape(c: str) -> str:
    if c in _NAMED:
        return _NAMED[c]
    code = ord(c)
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}"


def printable(text: object) -> str:
    """`text` (str() of it) with every control or format character as a visible escape; a backslash
    stays as it is (the text is for reading, not for parsing back)."""
    s = str(text)
    if s.isprintable():  # the common case: nothing to escape (isprintable is stricter than _HIDDEN)
        return s
    return "".join(_escape(c) if unicodedata.category(c) in _HIDDEN else c for c in s)


def html_text(text: object) -> str:
    """`printable(text)` escaped for HTML (`&`, `<`, `>` and both quotes): for element text and attributes."""
    return html.escape(printable(text))
