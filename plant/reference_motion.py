"""The actuator's reference motion (paper Eqs 7–10): a critically damped second-order step."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq


@lru_cache(maxsize=None)
def settling_constant(tolerance_fraction: float = 0.02) -> float:
    """x = omega_n·T_s solving tf = exp(-x)(1 + x) (Eq 9); 5.8339 for tf = 0.02 (Eq 10)."""
    if not 0.0 < tolerance_fraction < 1.0:
        raise ValueError(f"tolerance_fraction must lie in (0, 1), got {tolerance_fraction!r}")
    # exp(-x)(1+x) falls monotonically from 1 at x = 0 to 0: one root, bracketed generously.
    return brentq(lambda x: np.exp(-x) * (1.0 + x) - tolerance_fraction, 1e-9, 200.0, xtol=1e-14, rtol=1e-15)


def natural_frequency(settling_time_s: float, tolerance_fraction: float = 0.02) -> float:
    """omega_n [rad/s] of the critically damped step that settles to within tf at T_s."""
    if settling_time_s <= 0:
        raise ValueError(f"settling_time_s must be > 0, got {settling_time_s!r}")
    return settling_constant(tolerance_fraction) / settling_time_s


FASTEST_FRACTION = 1.0 - 2.0 / np.e
"""Share of the step's amplitude covered when Eq 7's velocity peaks (t = 1/omega_n): 0.264."""


@dataclass(frozen=True)
class ActuatorMotion:
    """Actuator length and its first two time derivatives, arrays over time."""

    l14_m: np.ndarray
    l14_dot_m_s: np.ndarray
    l14_ddot_m_s2: np.ndarray


def step_motion(
    t_s: np.ndarray,
    start_m: float,
    end_m: float,
    settling_time_s: float,
    t_step_s: float = 0.0,
    tolerance_fraction: float = 0.02,
) -> ActuatorMotion:
    """Eq 7 with amplitude A_s = end - start, applied at t_step_s; constant before it."""
    wn = natural_frequency(settling_time_s, tolerance_fraction)
    tau = np.maximum(np.asarray(t_s, dtype=float) - t_step_s, 0.0)
    amplitude = end_m - start_m
    decay = np.exp(-wn * tau)
    c = 1.0 - decay * (1.0 + wn * tau)
    c_dot = wn**2 * tau * decay
    c_ddot = wn**2 * decay * (1.0 - wn * tau)
    started = np.asarray(t_s) >= t_step_s
    return ActuatorMotion(
        l14_m=start_m + amplitude * c,
        l14_dot_m_s=amplitude * c_dot,
        l14_ddot_m_s2=np.where(started, amplitude * c_ddot, 0.0),
    )


def constant_motion(t_s: np.ndarray, l14_m: float) -> ActuatorMotion:
    """The actuator held at one length."""
    t = np.asarray(t_s, dtype=float)
    return ActuatorMotion(np.full_like(t, l14_m), np.zeros_like(t), np.zeros_like(t))
