"""Cylinder pressure dynamics (plant.cylinder_pressure, paper Eqs 12–14)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant import cylinder_pressure as cp
from plant.parameters import DEFAULT_PARAMETER_FILE, ParameterError, load_prototype
from plant.reference_motion import constant_motion

RPM_96 = 96.0 * 2.0 * math.pi / 60.0
DELTA_P = 33e6


def lobe_time(speed_rad_s: float, n_lobes: int = 7) -> float:
    return 2.0 * math.pi / n_lobes / abs(speed_rad_s)


def run(kin, speed_rad_s, duration_s, points, delta_p=DELTA_P, **kw):
    t = np.linspace(0.0, duration_s, points)
    motion = constant_motion(t, kin.proto.motor.l14_full_m)
    return cp.motor_pressures(kin, speed_rad_s, delta_p, t, motion, **kw)


def test_step_refinement_converges(kin):
    """Halving the largest step shrinks the pressure error against a 1.25 µs reference by at least 2×
    (BDF2 is second order; 2× leaves room for the stiff valve transients), and the default step is
    within 50 kPa (0.15 % of Δp) everywhere over a lobe and a fifth, motoring at 96 rpm."""
    args = (kin, -RPM_96, 1.2 * lobe_time(RPM_96), 1201)
    reference = run(*args, max_step_s=1.25e-6).pressure_pa
    steps = (4e-5, 2e-5, 1e-5, 5e-6)
    errors = [np.max(np.abs(run(*args, max_step_s=h).pressure_pa - reference)) for h in steps]
    for coarse, fine in zip(errors, errors[1:]):
        assert fine < coarse / 2.0
    assert errors[steps.index(cp.DEFAULT_MAX_STEP_S)] < 50e3


@pytest.mark.parametrize("rpm", [40.0, 96.0, 148.0])
@pytest.mark.parametrize("delta_p", [22e6, 33e6])
def test_pressures_stay_between_the_port_pressures(kin, rpm, delta_p):
    """At 100 % the chosen timing neither over-compresses nor over-expands (see prototype.toml), so every
    pressure stays in [p_low, p_high]; 1 kPa (3e-5 of Δp) allows for round-off and integrator ringing."""
    speed = -rpm * 2.0 * math.pi / 60.0
    r = run(kin, speed, 7 * lobe_time(speed), 4001, delta_p=delta_p)
    assert np.all(r.pressure_pa >= r.p_low_pa - 1e3)
    assert np.all(r.pressure_pa <= r.p_high_pa + 1e3)


def _trapped_expansion(proto):
    """A cylinder held between its ports' windows (stroke phase 175°) and expanded by 3 mm in 5 ms from 35 MPa."""
    trapped = np.deg2rad(175.0)  # between the inlet's close (170°) and the outlet's open (180°)
    shaft = -trapped / proto.motor.n_lobes  # cylinder 0 at stroke phase 175° when turning clockwise
    duration, stroke = 5e-3, 3e-3
    return cp.integrate_pressures(
        proto, np.linspace(0.0, duration, 501),
        lambda t: np.tile(0.010 + stroke * t / duration, (5, 1)),
        lambda t: np.full((5, t.size), stroke / duration),
        lambda t: np.full(t.size, shaft),
        rotation=-1, p_high_pa=35e6, p_low_pa=2e6, p_start_pa=np.full(5, 35e6), max_step_s=1e-6,
    )


def test_trapped_expansion_never_goes_negative(proto):
    """A closed cylinder expanded by 19 % from 35 MPa (oil alone would lose ~300 MPa) keeps a positive
    pressure that falls below 0.1 MPa: the entrained air takes up the volume (check valves held shut
    by a cracking pressure of 1 GPa). The trapped mass V/v(p) is conserved to 1e-6 (integration error
    of a smooth expansion at 1 µs steps)."""
    shut = dataclasses.replace(proto, cylinder=dataclasses.replace(proto.cylinder, check_cracking_pa=1e9))
    cyl = shut.cylinder
    r = _trapped_expansion(shut)
    assert r.area_in_m2[0].max() == 0.0 and r.area_out_m2[0].max() == 0.0
    p = r.pressure_pa[0]
    assert np.all(p > 0.0) and np.all(np.diff(p) < 0.0)
    assert p[-1] < 0.1e6
    v = (1 - cyl.air_fraction) * np.exp((cyl.reference_pressure_pa - p) / cyl.oil_bulk_modulus_pa) + cyl.air_fraction * (
        cyl.reference_pressure_pa / p
    ) ** (1.0 / cyl.polytropic_index)
    mass = r.volume_m3[0] / v
    assert np.max(np.abs(mass / mass[0] - 1.0)) < 1e-6


def test_make_up_check_valve_catches_a_trapped_expansion(proto):
    """The same expansion with the make-up check: the pressure stops falling within the check's
    range, p_low − crack − the drop for the piston's flow (1.8 MPa at 0.42 l/s through 12 mm²), and
    the check's flow is what the piston displaces once it is open."""
    r = _trapped_expansion(proto)
    cyl = proto.cylinder
    piston_flow = float(r.piston_flow_m3_s[0].max())
    floor, _ = cp.pressure_bounds_pa(35e6, 2e6, piston_flow, cyl)
    p = r.pressure_pa[0]
    assert np.all(p >= floor - 1e3)
    assert p[-1] < 2e6 - cyl.check_cracking_pa
    assert r.q_makeup_m3_s[0, -1] == pytest.approx(piston_flow, rel=0.02)


PAPER_GRID = [(rpm, dp, start, end) for rpm in (96.0, 148.0) for dp in (22e6, 33e6)
              for start, end in (("full", "half"), ("half", "full"))]


@pytest.mark.parametrize("rpm, delta_p, start, end", PAPER_GRID)
def test_pressures_stay_physical_over_the_paper_grid(kin, rpm, delta_p, start, end):
    """The paper's fastest adjustments (T_s 19 ms) at both pressures and its two higher speeds: every
    cylinder pressure stays inside [floor, bound] of the check valves (`pressure_bounds_pa` for the
    largest flow a piston displaces, A_p·max|ds/dt|): never below 0 Pa absolute, never above p_high +
    crack + that flow's drop; and in practice within 8 MPa of p_high (42 MPa at 33 MPa: the usual peak
    rating of a 35 MPa radial-piston motor is 40-45 MPa). Without the checks trapped oil reaches ~480 MPa."""
    from plant.reference_motion import step_motion

    m, cyl = kin.proto.motor, kin.proto.cylinder
    l14 = {"full": m.l14_full_m, "half": m.l14_half_m}
    speed = -rpm * 2.0 * math.pi / 60.0
    lobe = lobe_time(speed)
    t = np.arange(0.0, 2 * lobe + 0.019 + lobe, 5e-5)
    motion = step_motion(t, l14[start], l14[end], 0.019, 2 * lobe)
    r = cp.motor_pressures(kin, speed, delta_p, t, motion)
    floor, bound = cp.pressure_bounds_pa(r.p_high_pa, r.p_low_pa, float(np.max(np.abs(r.piston_flow_m3_s))), cyl)
    p = r.pressure_pa[:, t > lobe]
    assert floor >= 0.0 and np.all(p > floor)
    assert np.max(p) <= bound, f"{np.max(p) / 1e6:.1f} MPa above the bound {bound / 1e6:.1f} MPa"
    assert np.max(p) < r.p_high_pa + 8e6


def test_volume_bookkeeping(kin):
    """∫(Q_in − Q_out − v_p·A_p) dt equals ∫ V/β dp. Both are trapezoid sums on the integration grid;
    their mismatch, relative to the compressed volume's range, falls as the step is refined and is
    below 0.3 % at 3 µs steps (the valve-opening flow spikes dominate what remains)."""
    mismatch = []
    for points in (8001, 32001):
        r = run(kin, -RPM_96, lobe_time(RPM_96), points, max_step_s=1.0)
        inflow, stored = r.volume_balance()
        mismatch.append(np.max(np.abs(inflow - stored)) / np.ptp(stored))
    assert mismatch[1] < mismatch[0] / 2.0
    assert mismatch[1] < 3e-3


def test_bulk_modulus_limits_and_monotonicity(proto):
    """beta_eff rises strictly with pressure, stays below the oil's modulus, is within 0.5 % of it at
    35 MPa and 0.1 % at 100 MPa, and tends to n·p (the air's polytropic modulus) as p → 0 (1 % at 1 mPa)."""
    cyl = proto.cylinder
    p = np.logspace(-3, 8, 2000)
    beta = cp.bulk_modulus(p, cyl)
    assert np.all(np.diff(beta) > 0.0)
    assert np.all(beta < cyl.oil_bulk_modulus_pa)
    assert cp.bulk_modulus(35e6, cyl) / cyl.oil_bulk_modulus_pa > 0.995
    assert cp.bulk_modulus(100e6, cyl) / cyl.oil_bulk_modulus_pa > 0.999
    assert cp.bulk_modulus(1e-3, cyl) / (cyl.polytropic_index * 1e-3) == pytest.approx(1.0, rel=1e-2)
    assert cp.bulk_modulus(cyl.low_pressure_pa, cyl) < 0.8 * cp.bulk_modulus(35e6, cyl)
    with pytest.raises(ValueError):
        cp.bulk_modulus(0.0, cyl)


def test_orifice_flow_regularisation(proto):
    """The regularised flow is odd, strictly increasing, exactly the square-root law from the transition
    on (1e-14, round-off), continuous there (the two branches meet to round-off, 1e-14) with equal
    one-sided slopes (1e-4: their difference is the curvature times a step of 1e-6 of the transition),
    and has a finite slope at zero pressure drop (45/32 of the transition's secant; 1e-9, round-off)."""
    cyl = proto.cylinder
    area, dp_t = 1e-5, cyl.laminar_transition_pa
    gain = cyl.discharge_coefficient * area * math.sqrt(2.0 / cyl.density_kg_m3)
    dp = np.linspace(-20 * dp_t, 20 * dp_t, 40001)
    q = cp.orifice_flow(area, dp, cyl)
    assert np.all(np.diff(q) > 0.0)
    np.testing.assert_array_equal(q, -cp.orifice_flow(area, -dp, cyl))
    beyond = np.abs(dp) >= dp_t
    np.testing.assert_allclose(q[beyond], gain * np.sign(dp[beyond]) * np.sqrt(np.abs(dp[beyond])), rtol=1e-14)
    laminar_end, turbulent_start = cp.orifice_flow(area, np.array([np.nextafter(dp_t, 0.0), dp_t]), cyl)
    assert laminar_end == pytest.approx(turbulent_start, rel=1e-14)
    eps = 1e-6 * dp_t
    left, at, right = cp.orifice_flow(area, np.array([dp_t - eps, dp_t, dp_t + eps]), cyl)
    assert (at - left) / eps == pytest.approx((right - at) / eps, rel=1e-4)
    slope_zero = (cp.orifice_flow(area, eps, cyl) - cp.orifice_flow(area, -eps, cyl)) / (2 * eps)
    assert slope_zero == pytest.approx(45.0 / 32.0 * gain / math.sqrt(dp_t), rel=1e-9)


def test_valve_areas_follow_the_ramps(proto):
    """Zero outside each port's window, the full area in its dwell, half of it mid-ramp; continuous with a
    zero slope at every ramp end (finite differences, 1e-6 of the area per 1e-5 rad: the quintic's
    slope is cubic in the distance from the end); the two ports are never open together."""
    cyl = proto.cylinder
    ramp = cyl.valve_ramp_rad
    phase = np.linspace(0.0, 2.0 * np.pi, 720001)
    a_in, a_out = cp.valve_areas(phase, cyl)
    assert np.all(a_in * a_out == 0.0)
    windows = (
        (cyl.inlet_open_rad, cyl.inlet_close_rad, cyl.inlet_area_max_m2),
        (cyl.outlet_open_rad, cyl.outlet_close_rad, cyl.outlet_area_max_m2),
    )
    for port, (area, (start, end, a_max)) in enumerate(zip((a_in, a_out), windows)):
        x = np.mod(phase - start, 2.0 * np.pi)
        assert np.all(area[x >= end - start] == 0.0)
        assert np.all(area[(x >= ramp) & (x <= end - start - ramp)] == a_max)
        assert np.max(np.abs(np.diff(area))) < a_max * 1.875 * (phase[1] - phase[0]) / ramp * 1.001
        mid = cp.valve_areas(np.array([start + ramp / 2, end - ramp / 2]), cyl)[port]
        np.testing.assert_allclose(mid, a_max / 2, rtol=1e-12)
        for edge in (start, start + ramp, end - ramp, end):
            near = cp.valve_areas(np.array([edge - 1e-5, edge + 1e-5]), cyl)[port]
            assert abs(near[1] - near[0]) < 1e-6 * a_max


@pytest.mark.parametrize("direction", [-1, 1])
def test_inlet_open_on_the_power_stroke(kin, direction):
    """Both directions at 100 %: wherever the inlet (high-pressure port) is open the piston moves away from
    TDC (ds/dt >= 0), wherever the outlet is open it returns; 1e-9 m/s tolerates the kinematics' round-off
    at the dead centres."""
    r = run(kin, direction * RPM_96, lobe_time(RPM_96), 20001)
    assert np.all(r.piston_flow_m3_s[r.area_in_m2 > 0] >= -1e-9 * kin.proto.motor.piston_area_m2)
    assert np.all(r.piston_flow_m3_s[r.area_out_m2 > 0] <= 1e-9 * kin.proto.motor.piston_area_m2)


def test_reversing_keeps_the_motor_motoring(kin):
    """Either direction the oil does work on the pistons: ∮p dV over a revolution is at least 95 % of
    Δp × displacement (the rest: port throttling, incomplete decompression), and the two directions agree
    to 1e-6 (mirror images: symmetric cam and valve, swapped ports)."""
    proto = kin.proto
    ideal = DELTA_P * proto.motor.displacement_full_m3
    work = []
    for direction in (-1, 1):
        r = run(kin, direction * RPM_96, 7 * lobe_time(RPM_96), 8001)
        work.append(np.sum(np.trapezoid(r.pressure_pa, r.volume_m3, axis=1)))
    assert work[0] > 0.95 * ideal
    assert work[1] == pytest.approx(work[0], rel=1e-6)


def test_inputs_are_checked(proto, kin):
    """Wrong shapes, directions and pressures are refused with a ValueError."""
    t = np.linspace(0.0, 0.01, 11)
    s = np.zeros((5, t.size))
    with pytest.raises(ValueError, match="rotation"):
        cp.integrate_pressures(proto, t, s, s, t, 0, 35e6, 2e6)
    with pytest.raises(ValueError, match="shape"):
        cp.integrate_pressures(proto, t, s[:4], s[:4], t, -1, 35e6, 2e6)
    with pytest.raises(ValueError, match="p_low_pa < p_high_pa"):
        cp.integrate_pressures(proto, t, s, s, t, -1, 2e6, 35e6)
    with pytest.raises(ValueError, match="non-zero"):
        cp.motor_pressures(kin, 0.0, DELTA_P, t, constant_motion(t, 0.121))


def test_overlapping_valve_windows_are_refused(tmp_path):
    """A parameter file whose outlet window overlaps the inlet's stops with one line: file, key, problem."""
    source = DEFAULT_PARAMETER_FILE.read_text(encoding="utf-8").replace("outlet_open_rad = 3.1416", "outlet_open_rad = 2.9")
    path = tmp_path / "bad.toml"
    path.write_text(source, encoding="utf-8")
    with pytest.raises(ParameterError) as err:
        load_prototype(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "[cylinder] outlet_open_rad" in message
