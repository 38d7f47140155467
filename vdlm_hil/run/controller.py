"""PI displacement controller and its references.

The controller works on the actuator length l14 [m] (what the Hall sensor measures, and what the
paper's Eq 7 moves), its output is the servo valve command (−1 … 1). Integral by forward Euler at
the loop period; anti-windup by conditional integration (the integral does not grow while the output
is saturated in the direction the error pushes); bumpless start: `reset` sets the integral so that
the first output equals the valve command already applied.

References are arrays over a step's periods, computed before the run starts (no work or allocation
in the loop): a held value, or the paper's critically damped step (Eq 7, `plant.reference_motion`).
Where the rig is not where the plan expects it (leaving a safe state, resuming a pause) the
reference starts at the measured position and goes along Eq 7 again (`reapproach_reference`,
`resume_reference`): the setpoint never steps, its acceleration stays within Eq 7's
ω_n²·|distance| (ω_n = 5.8339/T_s), where a step released the controller into the valve's limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.reference_motion import step_motion


@dataclass(frozen=True)
class PiGains:
    """kp [1/m of l14 error], ki [1/(m·s)]; output limits of the valve command."""

    kp_per_m: float
    ki_per_m_s: float
    u_min: float = -1.0
    u_max: float = 1.0

    def __post_init__(self):
        if not (self.kp_per_m >= 0 and self.ki_per_m_s >= 0):
            raise ValueError(f"PI gains must be >= 0, got kp={self.kp_per_m!r}, ki={self.ki_per_m_s!r}")
        if not -1.0 <= self.u_min < self.u_max <= 1.0:
            raise ValueError(f"output limits must satisfy -1 <= u_min < u_max <= 1, got {self.u_min!r}, {self.u_max!r}")


class PiController:
    """Discrete PI at a fixed period; `update` once per period."""

    def __init__(self, gains: PiGains, period_s: float):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.gains = gains
        self.period_s = period_s
        self.p = 0.0
        self.i = 0.0

    def reset(self, reference_m: float, measured_m: float, applied_command: float) -> None:
        """Bumpless start: the next output with this error equals `applied_command`."""
        g = self.gains
        self.p = g.kp_per_m * (reference_m - measured_m)
        self.i = min(max(applied_command, g.u_min), g.u_max) - self.p

    def update(self, reference_m: float, measured_m: float) -> float:
        g = self.gains
        error = reference_m - measured_m
        p = g.kp_per_m * error
        i = self.i + g.ki_per_m_s * self.period_s * error
        u = p + i
        if u > g.u_max:
            u = g.u_max
            if error > 0.0:
                i = self.i  # conditional integration: hold the integral while saturated high
        elif u < g.u_min:
            u = g.u_min
            if error < 0.0:
                i = self.i
        self.p, self.i = p, i
        return u


def hold_reference(l14_m: float, n_periods: int) -> np.ndarray:
    """The actuator held at l14_m for n_periods."""
    return np.full(n_periods, float(l14_m))


def dither_reference(l14_m: float, amplitude_m: float, dither_period_s: float, n_periods: int,
                     period_s: float) -> np.ndarray:
    """The actuator held at l14_m with a triangle of `amplitude_m` and `dither_period_s` about it, starting
    upwards from l14_m: constant speed 4·amplitude/dither_period both ways, so the DAM slides in each
    direction (the friction band: the paper's §3.1 averages the two forces)."""
    phase = np.mod(np.arange(n_periods) * period_s / dither_period_s, 1.0)
    triangle = np.where(phase < 0.25, 4.0 * phase, np.where(phase < 0.75, 2.0 - 4.0 * phase, 4.0 * phase - 4.0))
    return float(l14_m) + amplitude_m * triangle


def eq7_reference(start_m: float, end_m: float, settling_time_s: float, n_periods: int, period_s: float,
                  tolerance_fraction: float = 0.02) -> np.ndarray:
    """The paper's critically damped adjustment (Eq 7) from start_m to end_m, sampled at each period."""
    t = np.arange(n_periods) * period_s
    return step_motion(t, start_m, end_m, settling_time_s, 0.0, tolerance_fraction).l14_m


REAPPROACH_SETTLING_TIMES = 2.0
"""A re-approach lasts this many settling times: Eq 7 is then within 1e-4 of the distance of its end
(3 µm over the full 29 mm stroke), so the step that follows starts where its reference does."""


def reapproach_reference(measured_m: float, target_m: float, settling_time_s: float, period_s: float,
                         tolerance_fraction: float = 0.02) -> np.ndarray:
    """From the measured actuator length to target_m along Eq 7, `REAPPROACH_SETTLING_TIMES`·T_s long."""
    n = max(1, int(round(REAPPROACH_SETTLING_TIMES * settling_time_s / period_s)))
    return eq7_reference(measured_m, target_m, settling_time_s, n, period_s, tolerance_fraction)


def resume_reference(measured_m: float, remaining_m: np.ndarray, settling_time_s: float, period_s: float,
                     tolerance_fraction: float = 0.02) -> np.ndarray:
    """The rest of a paused step: Eq 7 from the measured length to the step's last setpoint, over the
    step's remaining periods (from rest, as the DAM is held while paused; a move paused half-way
    starts again from where it stands instead of jumping to the planned speed)."""
    remaining_m = np.asarray(remaining_m, dtype=float)
    if not remaining_m.size:
        return remaining_m
    return eq7_reference(measured_m, float(remaining_m[-1]), settling_time_s, remaining_m.size, period_s,
                         tolerance_fraction)


def settling_time(t_s: np.ndarray, y: np.ndarray, start: float, target: float, tolerance_fraction: float = 0.02) -> float:
    """Time from t_s[0] after which y stays within tolerance_fraction·|target − start| of target
    (the 2 % band of Eq 9 and of python-control's step_info); NaN if the last sample is outside."""
    band = tolerance_fraction * abs(target - start)
    outside = np.flatnonzero(np.abs(np.asarray(y) - target) > band)
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(y) - 1:
        return float("nan")
    return float(t_s[outside[-1] + 1] - t_s[0])
