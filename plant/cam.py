"""The drive cam's pitch curve (locus of the roller centre in the cam frame) as a Fourier series.

rho(phi) = a0 + sum_k a_k cos(m k phi) + b_k sin(m k phi), m = number of lobes: periodic over one
lobe by construction and differentiable in closed form. For speed the series is tabulated once on a
fine grid with its derivatives up to the 5th; `plant.linkage_solver` evaluates it by a Taylor step
from the nearest node, whose error is bounded by `taylor_error_bound` (below 1e-15 m here).
"""

from __future__ import annotations

import numpy as np

TABLE_NODES = 4096
"""Table nodes per lobe."""


class PitchCurve:
    """A periodic pitch curve; `fit` makes one from samples, `series` evaluates it exactly."""

    def __init__(self, n_lobes: int, a0: float, a: np.ndarray, b: np.ndarray):
        self.n_lobes = int(n_lobes)
        self.a0 = float(a0)
        self.a = np.asarray(a, dtype=float)
        self.b = np.asarray(b, dtype=float)
        self.period = 2.0 * np.pi / self.n_lobes
        self.node_spacing = self.period / TABLE_NODES
        self.table = self._tabulate(np.arange(TABLE_NODES + 1) * self.node_spacing, 6)

    @classmethod
    def fit(cls, phi: np.ndarray, rho: np.ndarray, n_lobes: int, harmonics: int) -> "PitchCurve":
        """Least-squares Fourier fit of samples (phi, rho) covering at least one lobe."""
        k = np.arange(1, harmonics + 1)
        arg = n_lobes * np.outer(phi, k)
        design = np.hstack([np.ones((phi.size, 1)), np.cos(arg), np.sin(arg)])
        coef, *_ = np.linalg.lstsq(design, rho, rcond=None)
        return cls(n_lobes, coef[0], coef[1 : harmonics + 1], coef[harmonics + 1 :])

    def series(self, phi, order: int = 0) -> np.ndarray:
        """The series or its `order`-th derivative with respect to phi, summed exactly."""
        phi = np.asarray(phi, dtype=float)
        w = self.n_lobes * np.arange(1, self.a.size + 1)
        arg = np.multiply.outer(phi, w)
        # d^n/dphi^n of cos(w phi) is w^n cos(w phi + n pi/2); the same shift for sin.
        shift = order * np.pi / 2.0
        out = (w**order * (self.a * np.cos(arg + shift) + self.b * np.sin(arg + shift))).sum(axis=-1)
        return out + (self.a0 if order == 0 else 0.0)

    def _tabulate(self, phi: np.ndarray, orders: int) -> np.ndarray:
        """`series(phi, n)` for n < orders, from one cosine and one sine table: the n-th derivative
        turns (cos, sin) by n quarter turns, i.e. (cos, sin) → (−sin, cos). The harmonics' cos and sin
        are the powers of e^{i·m·phi} (one complex exponential per node instead of one per harmonic)."""
        w = self.n_lobes * np.arange(1, self.a.size + 1)
        powers = np.cumprod(np.repeat(np.exp(1j * self.n_lobes * phi)[:, None], self.a.size, axis=1), axis=1)
        cos, sin = powers.real, powers.imag
        a, b = self.a, self.b
        rows = []
        for n in range(orders):
            rows.append(cos @ (w**n * a) + sin @ (w**n * b) + (self.a0 if n == 0 else 0.0))
            a, b = b, -a  # a·cos(x + pi/2) + b·sin(x + pi/2) = b·cos(x) − a·sin(x)
        return np.stack(rows)

    def taylor_error_bound(self) -> float:
        """Bound on the table's error in rho: max|rho^(6)|·(h/2)^6/6!."""
        w = self.n_lobes * np.arange(1, self.a.size + 1)
        return float(np.sum(np.hypot(self.a, self.b) * w**6) * (self.node_spacing / 2) ** 6 / 720.0)

    @property
    def radius_range_m(self) -> tuple[float, float]:
        return float(self.table[0].min()), float(self.table[0].max())
