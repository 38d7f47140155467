"""The PI controller: proportional and integral parts, saturation, anti-windup, bumpless start; the
references; the settling-time measure."""

import math

import numpy as np
import pytest

from plant.reference_motion import step_motion
from vdlm_hil.run.controller import PiController, PiGains, eq7_reference, hold_reference, settling_time

T = 1e-3


def test_proportional_and_integral_parts():
    c = PiController(PiGains(100.0, 2000.0), T)
    for k in range(1, 11):
        u = c.update(0.001, 0.0)  # a constant 1 mm error
        assert c.p == pytest.approx(0.1)
        assert c.i == pytest.approx(k * 2000.0 * T * 0.001)
        assert u == pytest.approx(c.p + c.i)


def test_output_saturates_and_the_integral_does_not_wind_up():
    """A long saturating error: the output holds the limit and the integral stops growing; when the
    error reverses the output leaves the limit in the same period. A plain integrator would have
    accumulated 500 periods of error and stayed saturated for hundreds of periods."""
    g = PiGains(50.0, 5000.0, u_min=-0.8, u_max=0.8)
    c = PiController(g, T)
    for _ in range(500):
        assert c.update(0.05, 0.0) == 0.8
    assert c.i <= 0.8 + 1e-12
    u = c.update(0.0, 0.01)  # now 10 mm past the target
    assert u < 0.8
    low = PiController(g, T)
    assert low.update(-1.0, 0.0) == -0.8


def test_bumpless_start():
    """After `reset` the first output equals the command already applied, whatever the error."""
    c = PiController(PiGains(150.0, 1500.0), T)
    c.reset(0.130, 0.128, applied_command=0.25)
    u = c.update(0.130, 0.128)
    assert u == pytest.approx(0.25 + 1500.0 * T * 0.002)  # the applied command plus one period's integral


def test_gains_are_checked():
    with pytest.raises(ValueError, match="gains must be >= 0"):
        PiGains(-1.0, 0.0)
    with pytest.raises(ValueError, match="output limits"):
        PiGains(1.0, 0.0, u_min=0.5, u_max=0.2)


def test_references():
    """Eq 7 sampled at the loop period: the plant's step motion at those instants, within 2 % of the
    move at the settling time, at the start value at t = 0."""
    ref = eq7_reference(0.121, 0.150, 0.15, 400, T)
    t = np.arange(400) * T
    assert np.array_equal(ref, step_motion(t, 0.121, 0.150, 0.15).l14_m)
    assert ref[0] == 0.121
    assert abs(ref[150] - 0.150) == pytest.approx(0.02 * 0.029, rel=1e-6)
    assert np.all(hold_reference(0.14, 5) == 0.14)


def test_settling_time():
    """A first-order response 1 − exp(−a·t) enters the 2 % band at ln(50)/a; never settling is NaN."""
    t = np.arange(2000) * T
    a = 40.0
    y = 1.0 - np.exp(-a * t)
    assert settling_time(t, y, 0.0, 1.0) == pytest.approx(math.log(50) / a, abs=T)
    assert math.isnan(settling_time(t, np.zeros_like(t), 0.0, 1.0))
    assert settling_time(t, np.ones_like(t), 0.0, 1.0) == 0.0
    y_down = 0.15 - 0.029 * (1.0 - np.exp(-a * t))  # a decreasing move
    assert settling_time(t, y_down, 0.15, 0.121) == pytest.approx(math.log(50) / a, abs=T)
