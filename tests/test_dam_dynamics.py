"""The DAM as one degree of freedom: tabulated load against the balances and against Lagrange."""

import numpy as np
import pytest

from plant.dam_dynamics import DamLoadMaps
from plant.dynamics import InverseDynamics


@pytest.fixture(scope="module")
def maps(kin):
    return DamLoadMaps(kin)


def test_tables_reproduce_the_balances(kin, maps):
    """Random states (any l14, l̇14, l̈14, cam angle, speed, pressures): the tabulated force equals the
    frictionless balance within 2e-4 of the largest force (~3 N of 16 kN, a sixtieth of the DAM's
    friction band): bilinear interpolation on a 0.275 mm grid, 1.3e-4 measured near 100 %, where this
    geometry's pressure coefficients bend fastest (its dead centres' slopes change sign there)."""
    rng = np.random.default_rng(1)
    n = 400
    l14 = rng.uniform(0.121, 0.150, n)
    v, a = rng.uniform(-2, 2, n), rng.uniform(-2000, 2000, n)
    cam, w = rng.uniform(0, 2 * np.pi, n), rng.choice([-15.5, -10.1, -4.2], n)
    p = rng.uniform(2e6, 35e6, (kin.n_modules, n))
    exact = InverseDynamics(kin).solve(kin.solve(cam, l14, v, a, w), p, friction=False).actuator_force_n
    tabulated = maps.load(l14, v, cam, w, p).force_n(a)
    assert np.max(np.abs(exact - tabulated)) < 2e-4 * np.max(np.abs(exact))


def test_effective_mass_is_twice_the_kinetic_energy_at_unit_speed(kin, maps):
    """Lagrange: with the cam held, T = M(l14)·l̇²/2, so M = 2·T(l̇ = 1). T comes from velocities alone."""
    dyn = InverseDynamics(kin)
    angle = np.arange(maps.mass.shape[1]) * maps.period / maps.mass.shape[1]
    for row in (0, 40, 120):
        l14 = np.full(angle.size, maps.l14_grid[row])
        energy = dyn.kinetic_energy_j(kin.solve(angle, l14, 1.0, 0.0, 0.0))
        assert np.max(np.abs(maps.mass[row] - 2 * energy)) < 1e-9 * maps.mass.max()
    rods = kin.proto.dynamics.n_actuators * (1 - kin.proto.dynamics.barrel_mass_fraction) * kin.proto.inertia.m14_kg
    assert rods < maps.mass.min() and maps.mass.max() < 8.0  # kg: at least the actuators' rods (1.83 kg), at most a sanity bound (3.5-4.3 kg here)


def test_velocity_term_is_half_the_mass_gradient(maps):
    """Lagrange: the l̇² coefficient is ½·∂M/∂l14 (cam held). Fourth-order central differences on the
    table's 0.275 mm grid, 1e-3 of the largest coefficient (the difference's truncation error; near
    the end stops this geometry's M bends too fast for the second-order difference's)."""
    h = maps.l14_grid[1] - maps.l14_grid[0]
    m = maps.mass
    gradient = (-m[4:] + 8 * m[3:-1] - 8 * m[1:-3] + m[:-4]) / (12 * h)
    assert np.max(np.abs(maps.c_ll[2:-2] - 0.5 * gradient)) < 1e-3 * np.max(np.abs(maps.c_ll))


def test_outside_the_end_stops_is_refused(maps):
    with pytest.raises(ValueError, match="outside the modelled range"):
        maps.load(0.2, 0.0, 0.0, -10.0, np.full((5, 1), 2e6))


def test_tabulated_pistons_match_the_kinematics(kin, maps):
    """Piston travel and speed from the tables, against the kinematic solve: 1 µm and 1e-3 of the
    largest speed (bilinear interpolation on a 0.27 mm × 0.7° grid)."""
    rng = np.random.default_rng(2)
    worst_s = worst_v = scale = 0.0
    for _ in range(50):
        l14, v, cam, w = rng.uniform(0.121, 0.150), rng.uniform(-1, 1), rng.uniform(0, 2 * np.pi), -15.5
        s, s_dot = maps.pistons(l14, v, cam, w)
        lk = kin.solve(cam, l14, v, 0.0, w).linkage
        worst_s = max(worst_s, np.max(np.abs(s - lk.s[:, 0])))
        worst_v = max(worst_v, np.max(np.abs(s_dot - lk.s_dot[:, 0])))
        scale = max(scale, np.max(np.abs(lk.s_dot)))
    assert worst_s < 1e-6 and worst_v < 1e-3 * scale
