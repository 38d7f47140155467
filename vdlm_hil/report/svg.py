"""Small line plots as inline SVG text for report.html: no image files, no external resource, a
few milliseconds per plot (a run writes its report when it ends, so this sits on every run's path).

Long traces are thinned to the minimum and maximum of each pixel column, so a spike one sample wide
still shows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vdlm_hil.text import html_text as escape

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b")


@dataclass(frozen=True)
class Trace:
    """One line: label, y values (on the plot's x), colour, dash pattern (SVG stroke-dasharray or "")."""

    label: str
    y: np.ndarray
    color: str = COLORS[0]
    dash: str = ""


@dataclass(frozen=True)
class Band:
    """A shaded region between two edges (arrays on the plot's x, or constants)."""

    label: str
    low: np.ndarray | float
    high: np.ndarray | float
    color: str = "#ff7f0e"


@dataclass(frozen=True)
class Marker:
    """A vertical line at x with a hover text (an event on a timeline)."""

    x: float
    text: str
    color: str = "#d62728"


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About n round tick values (1, 2, 5 × 10^k apart) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo] if math.isfinite(lo) else []
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    return [round(first + k * step, 12) for k in range(int((hi - first) / step + 1e-9) + 1)]


def _thin(x: np.ndarray, y: np.ndarray, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """At most 2 points per pixel column: each column's minimum and maximum (a NaN in a column
    breaks the line there)."""
    if x.size <= 2 * columns:
        return x, y
    edges = np.unique(np.linspace(0, x.size, columns + 1).astype(int)[:-1])
    lo, hi = np.minimum.reduceat(y, edges), np.maximum.reduceat(y, edges)
    xs = x[edges]
    return np.repeat(xs, 2), np.column_stack([lo, hi]).ravel()


def _fmt_tick(v: float) -> str:
    return f"{v:.6g}"


def line_plot(x: np.ndarray, traces: list[Trace], *, title: str = "", xlabel: str = "", ylabel: str = "",
              bands: list[Band] = (), markers: list[Marker] = (),
              spans: list[tuple[float, float, str, str, str]] = (), y_axis: bool = True,
              width: int = 760, height: int = 190) -> str:
    """An inline <svg> plot of traces over x, with shaded bands, vertical markers and background
    spans (x0, x1, colour, label written in it, hover text); NaN breaks a line; `y_axis` False for
    a timeline (no y ticks)."""
    left, right, top, bottom = 64, 150, 22, 34
    pw, ph = width - left - right, height - top - bottom
    x = np.asarray(x, dtype=float)
    ys = [np.asarray(t.y, dtype=float) for t in traces]
    for b in bands:
        ys += [np.broadcast_to(np.asarray(b.low, dtype=float), x.shape), np.broadcast_to(np.asarray(b.high, dtype=float), x.shape)]
    finite = np.concatenate([y[np.isfinite(y)] for y in ys]) if ys else np.array([])
    x0, x1 = (float(np.nanmin(x)), float(np.nanmax(x))) if x.size else (0.0, 1.0)
    for m in markers:
        x0, x1 = min(x0, m.x), max(x1, m.x)
    if x1 <= x0:
        x1 = x0 + 1.0
    y0, y1 = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if y1 <= y0:
        y0, y1 = y0 - 0.5 * (abs(y0) or 1.0), y1 + 0.5 * (abs(y1) or 1.0)
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def px(v):
        return left + (np.asarray(v, dtype=float) - x0) / (x1 - x0) * pw

    def py(v):
        return top + (y1 - np.asarray(v, dtype=float)) / (y1 - y0) * ph

    out = [f'<svg class="plot" width="{width}" height="{height}" viewBox="0 0 {width} {height}" role="img">']
    if title:
        out.append(f'<text x="{left}" y="14" class="t">{escape(title)}</text>')
    for a, b, color, label, text in spans:
        out.append(f'<rect x="{px(a):.1f}" y="{top}" width="{max(px(b) - px(a), 0.5):.1f}" height="{ph}" fill="{color}">'
                   f'<title>{escape(text)}</title></rect>'
                   f'<text x="{px(a) + 3:.1f}" y="{top + 12}" class="lg">{escape(label)}</text>')
    for v in nice_ticks(y0, y1) if y_axis else ():
        yy = py(v)
        out.append(f'<line x1="{left}" x2="{left + pw}" y1="{yy:.1f}" y2="{yy:.1f}" class="g"/>'
                   f'<text x="{left - 4}" y="{yy + 3:.1f}" class="yt">{_fmt_tick(v)}</text>')
    for v in nice_ticks(x0, x1, 8):
        xx = px(v)
        out.append(f'<line x1="{xx:.1f}" x2="{xx:.1f}" y1="{top}" y2="{top + ph}" class="g"/>'
                   f'<text x="{xx:.1f}" y="{top + ph + 13}" class="xt">{_fmt_tick(v)}</text>')
    legend = []
    for b in bands:
        lo = np.broadcast_to(np.asarray(b.low, dtype=float), x.shape)
        hi = np.broadcast_to(np.asarray(b.high, dtype=float), x.shape)
        xs, los = _thin(x, lo, pw)
        _, his = _thin(x, hi, pw)
        if xs.size:
            pts = [f"{a:.1f},{c:.1f}" for a, c in zip(px(xs), py(his))] + \
                  [f"{a:.1f},{c:.1f}" for a, c in zip(px(xs[::-1]), py(los[::-1]))]
            out.append(f'<polygon points="{" ".join(pts)}" fill="{b.color}" fill-opacity="0.25" stroke="none"/>')
        legend.append((b.label, b.color, "band"))
    for t, y in zip(traces, ys):
        xs, yv = _thin(x, y, pw)
        runs, cur = [], []
        for a, c in zip(px(xs), py(yv)):
            if math.isfinite(c):
                cur.append(f"{a:.1f},{c:.1f}")
            elif cur:
                runs.append(cur)
                cur = []
        if cur:
            runs.append(cur)
        dash = f' stroke-dasharray="{t.dash}"' if t.dash else ""
        for run in runs:
            out.append(f'<polyline points="{" ".join(run)}" fill="none" stroke="{t.color}" stroke-width="1.1"{dash}/>')
        legend.append((t.label, t.color, "line"))
    for m in markers:
        xx = px(m.x)
        out.append(f'<line x1="{xx:.1f}" x2="{xx:.1f}" y1="{top}" y2="{top + ph}" stroke="{m.color}" stroke-width="1.5">'
                   f'<title>{escape(m.text)}</title></line>')
    out.append(f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#444"/>')
    out.append(f'<text x="{left + pw / 2:.0f}" y="{height - 4}" class="xl">{escape(xlabel)}</text>')
    out.append(f'<text x="12" y="{top + ph / 2:.0f}" class="yl" transform="rotate(-90 12 {top + ph / 2:.0f})">'
               f'{escape(ylabel)}</text>')
    for k, (label, color, kind) in enumerate(legend):  # beside the plot, never on the traces
        ly = top + 10 + 15 * k
        mark = (f'<rect x="{left + pw + 10}" y="{ly - 7}" width="14" height="8" fill="{color}" fill-opacity="0.35"/>'
                if kind == "band" else
                f'<line x1="{left + pw + 10}" x2="{left + pw + 24}" y1="{ly - 3}" y2="{ly - 3}" stroke="{color}" stroke-width="2"/>')
        out.append(mark + f'<text x="{left + pw + 28}" y="{ly}" class="lg">{escape(label)}</text>')
    out.append("</svg>")
    return "".join(out)
