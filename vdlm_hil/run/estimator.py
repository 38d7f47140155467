"""What the loop estimates from one measurement: the actuator length and fractional displacement from
the Hall stroke, and the actuator forces from the cap/rod pressures.

Displacement comes from the kinematic map (`MotorKinematics.fractional_displacement`), tabulated once
at construction (34 solves, a cubic spline through them resampled on a 10 µm grid; the spline is
within 1e-7 of the map) so that one period costs a table look-up and no allocation.
Force per actuator F_k = p_cap·A_cap − p_rod·A_rod with the measured absolute pressures and the
actuator's own areas ([dynamics] bore and rod diameters); the total is the sum of both.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline

from drivers.daq import CHANNEL_INDEX, Measurement
from plant.kinematics import MotorKinematics
from plant.servo_hydraulics import actuator_force_n

MAP_NODES = 34
"""Kinematic solves of the displacement map (about 1 mm apart over the end stops' span)."""
TABLE_STEP_M = 1e-5
"""Grid of the look-up table, 10 µm: below half the Hall sensor's 25 µm resolution."""


class DisplacementMap:
    """Fractional displacement ↔ actuator length l14 over the actuator's end stops (monotonic)."""

    def __init__(self, kin: MotorKinematics):
        lo, hi = kin.l14_range_m
        nodes = np.linspace(lo, hi, MAP_NODES)
        spline = CubicSpline(nodes, kin.fractional_displacement(nodes))
        n = int(math.ceil((hi - lo) / TABLE_STEP_M)) + 1
        self.l14_m = np.linspace(lo, hi, n)
        self.fraction = spline(self.l14_m)
        if not np.all(np.diff(self.fraction) < 0):
            raise ValueError("the displacement map is not monotonic between the actuator's end stops")
        self._lo, self._step, self._last = lo, (hi - lo) / (n - 1), n - 2
        self._table = self.fraction.tolist()  # Python floats: a scalar look-up without numpy overhead

    def fraction_at(self, l14_m: float) -> float:
        """Fractional displacement at actuator length l14_m [m], clamped to the end stops' span."""
        x = (l14_m - self._lo) / self._step
        if not x > 0.0:  # also NaN
            return self._table[0] if x <= 0.0 else math.nan
        k = int(x)
        if k > self._last:
            return self._table[-1]
        lo = self._table[k]
        return lo + (self._table[k + 1] - lo) * (x - k)

    def l14_at(self, fraction: float) -> float:
        """Actuator length [m] giving a fractional displacement; ValueError outside the reachable span."""
        f = self.fraction
        if not f[-1] <= fraction <= f[0]:
            raise ValueError(f"displacement {fraction!r} outside the reachable {f[-1]:.4f} … {f[0]:.4f}")
        return float(np.interp(fraction, f[::-1], self.l14_m[::-1]))


class Estimator:
    """Updated once per period from a `Measurement`; results as attributes (SI units)."""

    def __init__(self, kin: MotorKinematics, displacement_map: DisplacementMap | None = None):
        proto = kin.proto
        self.map = displacement_map or DisplacementMap(kin)
        d = proto.dynamics
        self.cap_area_m2, self.rod_area_m2 = d.actuator_cap_area_m2, d.actuator_rod_area_m2
        self.retracted_l14_m = proto.servo.actuator_retracted_l14_m
        self._stroke = CHANNEL_INDEX["actuator_stroke_m"]
        self._p = [CHANNEL_INDEX[n] for n in ("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa",
                                               "actuator2_rod_pa")]
        self.l14_m = math.nan
        self.displacement = math.nan
        self.force1_n = self.force2_n = self.force_n = math.nan

    def update(self, m: Measurement) -> None:
        v = m.values
        self.l14_m = float(v[self._stroke]) + self.retracted_l14_m
        self.displacement = self.map.fraction_at(self.l14_m)
        c1, r1, c2, r2 = self._p
        a_cap, a_rod = self.cap_area_m2, self.rod_area_m2
        self.force1_n = actuator_force_n(float(v[c1]), float(v[r1]), a_cap, a_rod)
        self.force2_n = actuator_force_n(float(v[c2]), float(v[r2]), a_cap, a_rod)
        self.force_n = self.force1_n + self.force2_n
