"""Kinematics of the DAM and the main linkage: closure, displacement, derivatives, toggles, phases."""

import numpy as np
import pytest

from plant.geometry_design import TRANSMISSION_FLOOR_RAD, transmission_angles
from plant.reference_motion import step_motion

SPEED = -96 * 2 * np.pi / 60  # the paper's Fig 9: 96 rpm, clockwise


def _revolution_at_positions(kin, n_positions=11, points=720):
    m = kin.proto.motor
    l14 = np.repeat(np.linspace(m.l14_full_m, m.l14_half_m, n_positions), points)
    cam = np.tile(np.linspace(0, 2 * np.pi, points, endpoint=False), n_positions)
    return kin.solve(cam, l14), l14, cam


def test_loop_closure_below_a_nanometre(kin):
    """Eqs 1, 2 and both DAM loops, recomputed from the returned angles with the exact cam series.

    Bound 1e-9 m (the issue's); Newton stops below 1e-13 m, the cam table's error is < 1e-15 m.
    """
    state, l14, cam = _revolution_at_positions(kin)
    ln, dam, lk = kin.proto.links, state.dam, state.linkage
    e = lambda a: np.exp(1j * a)  # noqa: E731
    # DAM slider-rocker: L15 + L14 = L13.
    slider = kin.dam.actuator_pivot + l14 * e(dam.theta14) - ln.l13_m * e(dam.theta13)
    # Four-bar: L8 + L9 = L12 + L11 (and θ7 = θ9: the rocker pivot sits on the same pin).
    fourbar = kin.dam.pivot_1 + ln.l9_m * e(dam.theta9) - ln.l12_m * e(dam.theta12) - ln.l11_m * e(dam.theta11)
    assert np.max(np.abs(slider)) < 1e-9
    assert np.max(np.abs(fourbar)) < 1e-9
    local = cam[None, :] - kin.module_angles[:, None]
    pivot = kin.dam.pivot_1 + ln.l7_m * e(dam.theta9)[None, :]
    eq1 = pivot + ln.l4_m * e(lk.theta4) + ln.l3_m * e(lk.theta3) - lk.s - kin.tdc
    theta5 = lk.theta3 + np.pi + kin.coupler_angle
    eq2 = kin.tdc + lk.s + ln.l5_m * e(theta5) - kin.cam.series(lk.phi) * e(lk.phi + local)
    assert np.max(np.abs(eq1)) < 1e-9
    assert np.max(np.abs(eq2)) < 1e-9
    # The coupler is rigid: |B - C| = l6.
    joints = kin.joint_positions(state)
    assert np.max(np.abs(np.abs(joints.rocker_joint - joints.roller) - ln.l6_m)) < 1e-12


def test_motion_law_reproduced_at_full_displacement(kin):
    """At 100 % the piston follows the law the cam was made from, to the Fourier fit's error (1e-9 m)."""
    cam = np.linspace(0, 2 * np.pi, 3001)
    s = kin.solve(cam, kin.proto.motor.l14_full_m).linkage.s[0]
    assert np.max(np.abs(s - kin.motion_law(cam)[0])) < 1e-9


def test_stroke_and_displacement_at_the_paper_positions(kin):
    m = kin.proto.motor
    stroke = kin.stroke([m.l14_full_m, m.l14_half_m])
    assert stroke[0] == pytest.approx(0.012, abs=0.05e-3)
    assert stroke[1] == pytest.approx(0.006, abs=0.05e-3)
    volume = kin.displacement_m3([m.l14_full_m, m.l14_half_m])
    assert volume[0] == pytest.approx(296.9e-6, rel=0.01)
    assert volume[1] == pytest.approx(148.4e-6, rel=0.01)


def test_fractional_displacement_falls_monotonically(kin):
    m = kin.proto.motor
    frac = kin.fractional_displacement(np.linspace(m.l14_full_m, m.l14_half_m, 59))
    assert np.all(np.diff(frac) < 0)
    assert frac[0] == pytest.approx(1.0, abs=1e-4) and frac[-1] == pytest.approx(0.5, abs=5e-3)


def test_dead_centres_keep_their_phase(kin):
    """The valve cam is fixed to the shaft, so TDC and BDC must stay near lobe phase 0 and 180°
    at every displacement from 100 % to 50 %: within 9°, less than the 10° by which the inlet
    closes before BDC (6.5° with this geometry; 4.1° with the one before, which ignored the sizing)."""
    m = kin.proto.motor
    tdc, bdc = kin.dead_centre_phases(np.linspace(m.l14_full_m, m.l14_half_m, 13))
    wrap = lambda a: np.rad2deg(np.mod(a + np.pi, 2 * np.pi) - np.pi)  # noqa: E731
    assert np.max(np.abs(wrap(tdc))) < 9.0
    assert np.max(np.abs(wrap(bdc - np.pi))) < 9.0


def test_top_dead_centre_stays_inside_the_dead_volume(kin, proto):
    """TDC moves by a few millimetres with displacement (0.7 mm towards the head at the 119 mm end
    stop, 1.6 mm away from it near 70 %); the cylinder keeps at least a quarter of its dead volume."""
    m = proto.motor
    top, _ = kin.dead_centres(np.linspace(m.l14_min_m, m.l14_max_m, 17))
    assert np.max(np.abs(top)) < 6e-3
    assert proto.cylinder.dead_volume_m3 + m.piston_area_m2 * np.min(top) > 0.25 * proto.cylinder.dead_volume_m3


def _central_difference(f, t, h):
    return (f(t + h) - f(t - h)) / (2 * h)


def test_derivatives_match_central_differences(kin):
    """Moving pivot (l14 on the reference motion) and turning cam; relative 1e-5 (the issue's bound).

    h = 1e-5 s: truncation ~h²·(d³x/dt³) and Newton's 1e-13 m noise/h both stay below 1e-7 relative.
    """
    def state(t):
        mo = step_motion(t, 0.121, 0.150, settling_time_s=0.05, t_step_s=0.01)
        return kin.solve(SPEED * t, mo.l14_m, mo.l14_dot_m_s, mo.l14_ddot_m_s2, SPEED)

    t = np.linspace(0.012, 0.08, 400)
    h = 1e-5
    s0, sp, sm = state(t), state(t + h), state(t - h)
    pairs = [
        ("linkage", "s", "s_dot"), ("linkage", "s_dot", "s_ddot"),
        ("linkage", "theta3", "omega3"), ("linkage", "omega3", "alpha3"),
        ("linkage", "theta4", "omega4"), ("linkage", "omega4", "alpha4"),
        ("linkage", "phi", "phi_dot"), ("linkage", "phi_dot", "phi_ddot"),
        ("dam", "theta13", "omega13"), ("dam", "omega13", "alpha13"),
        ("dam", "theta14", "omega14"), ("dam", "omega14", "alpha14"),
        ("dam", "theta9", "omega9"), ("dam", "omega9", "alpha9"),
        ("dam", "theta11", "omega11"), ("dam", "omega11", "alpha11"),
    ]
    for part, name, rate in pairs:
        value = lambda st: getattr(getattr(st, part), name)  # noqa: E731
        fd = (np.unwrap(value(sp)) - np.unwrap(value(sm))) / (2 * h) if name.startswith("theta") else (value(sp) - value(sm)) / (2 * h)
        exact = getattr(getattr(s0, part), rate)
        err = np.max(np.abs(fd - exact)) / np.max(np.abs(exact))
        assert err < 1e-5, f"{part}.{rate}: relative error {err:.2e}"


def test_identified_geometry_meets_its_kinematic_goals(kin, proto):
    """The goals of plant/geometry_design.py, measured by the kinematics' own functions (not the
    search's): 6.000 mm at l14 = 0.150 m within 0.01 mm (Table 1's 50 %, an equality of the search),
    dead-centre phase shift at most PHASE_LIMIT_DEG at every displacement from end stop to end stop
    (the search samples 5 displacements, so 0.2° of slack), transmission angles above the search's
    floor (its goal, 30°, is the price paid for the sizing: prototype.toml's [geometry])."""
    from plant.geometry_design import PHASE_LIMIT_DEG

    m = proto.motor
    assert float(kin.stroke(m.l14_half_m)[0]) == pytest.approx(0.006, abs=1e-5)
    tdc, bdc = kin.dead_centre_phases(np.linspace(m.l14_min_m, m.l14_max_m, 23))
    wrap = lambda a: np.rad2deg(np.mod(a + np.pi, 2 * np.pi) - np.pi)  # noqa: E731
    assert max(np.max(np.abs(wrap(tdc))), np.max(np.abs(wrap(bdc - np.pi)))) <= PHASE_LIMIT_DEG + 0.2
    assert transmission_angles(kin).worst() > TRANSMISSION_FLOOR_RAD


def test_no_toggle_in_the_working_range(kin):
    """Every joint at least the search's floor from a toggle, sampled more finely than the search
    does (96 phases, 11 lengths between the end stops)."""
    angles = transmission_angles(kin, points=96)
    assert angles.worst() > TRANSMISSION_FLOOR_RAD, angles


def test_modules_are_phase_shifted_copies(kin):
    """Module j at cam angle θ equals module 0 at θ - 2πj/5 (the ring is symmetric)."""
    cam = np.linspace(0, 2 * np.pi, 500)
    lk = kin.solve(cam, 0.135).linkage
    for j, shift in enumerate(kin.module_angles):
        ref = kin.solve(cam - shift, 0.135).linkage
        assert np.max(np.abs(lk.s[j] - ref.s[0])) < 1e-12


def test_moving_pivot_moves_the_dead_centre_envelope(kin):
    """The paper's Fig 9 top row: l14 from 100 % to 50 % in 0.3 s at 96 rpm while the cam turns.

    Over the first lobe the piston sweeps the 100 % stroke, over the last one the 50 % stroke (the
    actuator has settled to 2 % by then), within 0.05 mm.
    """
    t = np.linspace(0, 0.6, 60001)
    mo = step_motion(t, 0.121, 0.150, settling_time_s=0.3, t_step_s=0.05)
    s = kin.solve(SPEED * t, mo.l14_m, mo.l14_dot_m_s, mo.l14_ddot_m_s2, SPEED).linkage.s[0]
    lobe_time = 2 * np.pi / 7 / abs(SPEED)
    first = s[t < 0.05]
    last = s[t > 0.6 - lobe_time]
    assert first.max() - first.min() == pytest.approx(0.012, abs=0.05e-3)
    full_bdc = first.max()
    assert last.max() - last.min() == pytest.approx(float(kin.stroke(mo.l14_m[-1])[0]), abs=0.05e-3)
    top_end, bottom_end = kin.dead_centres(mo.l14_m[-1])
    assert abs(last.min() - top_end[0]) < 0.05e-3 and abs(last.max() - bottom_end[0]) < 0.05e-3
    # The stroke shrank by 6 mm, about its middle: bottom dead centre came in, top dead centre went out.
    assert last.max() < full_bdc - 4.0e-3 and last.min() > first.min() + 1.0e-3


def test_out_of_range_actuator_length_is_refused(kin):
    with pytest.raises(ValueError, match="outside the modelled range"):
        kin.solve(0.0, 0.2)
    with pytest.raises(ValueError, match="outside the modelled range"):
        kin.solve(0.0, np.nan)
