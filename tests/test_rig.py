"""The simulated rig: reproducible, obeys its valve, settles under a simple controller."""

import numpy as np
import pytest

from plant.parameters import AsBuilt, ParameterError
from plant.rig import Rig


@pytest.fixture(scope="module")
def rig_args(proto, kin):
    return dict(proto=proto, speed_rpm=40.0, delta_p_pa=5e6, kin=kin)


def test_same_seed_same_rig(rig_args):
    """Two rigs with one seed give identical truth and readings; another seed other readings."""
    rigs = [Rig(**rig_args, seed=s) for s in (4, 4, 5)]
    for rig in rigs:
        for k in range(50):
            rig.step(0.2 * np.sin(k / 10), 1e-3)
    a, b, c = (r.sensors() for r in rigs)
    assert a == b and rigs[0].truth().l14_m == rigs[1].truth().l14_m
    assert a != c and rigs[0].truth().l14_m == rigs[2].truth().l14_m  # only the sensors differ


def test_open_valve_moves_the_actuator_at_the_valve_flow(rig_args):
    """Quasi-steady valve flow: once accelerated, the cap side takes K·x·sqrt(p_s - p_cap) = A_cap·l̇14
    (within 3 %: chamber compression and leakage take the rest). Low Δp (1 MPa), so that the servo
    can balance the motor's load at the start."""
    rig = Rig(**dict(rig_args, delta_p_pa=1e6), l14_m=0.125)
    c = rig.circuit
    assert c.tank_pa < rig.truth().cap_pressure_pa < c.supply_pa  # started balanced, at rest
    for _ in range(12):  # spool open (8 ms), the DAM at speed, still far from the end stop
        rig.step(0.2, 1e-3)
    tr = rig.truth()
    assert not tr.stuck and tr.l14_dot_m_s > 0
    flow = c.gain * tr.spool * np.sqrt(c.supply_pa - tr.cap_pressure_pa)
    assert c.cap_area_m2 * tr.l14_dot_m_s == pytest.approx(flow, rel=0.03)


def test_end_stop_holds_the_actuator(rig_args):
    rig = Rig(**rig_args, l14_m=0.148)
    for _ in range(200):
        rig.step(1.0, 1e-3)
    tr = rig.truth()
    assert tr.l14_m == pytest.approx(rig.kin.l14_range_m[1]) and tr.l14_dot_m_s == 0.0


def run_pi(rig, target_l14_m, steps, kp=150.0, ki=2000.0):
    """The run's loop (`ControlLoop` on the sim backend, standard alarms) with a PI on the Hall
    sensor's reading at 1 kHz (gains per metre of l14 error, anti-windup by conditional integration):
    the first period's setpoint where the rig is (the loop's bumpless start from a centred valve),
    then the target; returns the measured l14 of every period."""
    from drivers.sim import SimDaq
    from vdlm_hil.run.controller import PiController, PiGains
    from vdlm_hil.run.estimator import Estimator
    from vdlm_hil.run.loop import ControlLoop, LoopConfig, Outcome
    from vdlm_hil.run.safety import Safety, SafetyConfig
    from vdlm_hil.run.samples import EventLog, SampleRing

    est, events, ring = Estimator(rig.kin), EventLog(), SampleRing(steps + 1)
    loop = ControlLoop(SimDaq(rig, 1e-3), est, Safety(SafetyConfig(), est, events, 1e-3),
                       PiController(PiGains(kp, ki), 1e-3), ring, events, LoopConfig(1e-3))
    reference = np.r_[rig.l14, np.full(steps - 1, target_l14_m)]
    assert loop.run_step(reference, 0).outcome is Outcome.COMPLETED and not events.all()  # no alarm
    records = ring.buffer[:ring.count]
    return records["actuator_stroke_m"] + rig.proto.servo.actuator_retracted_l14_m


def test_pi_holds_100_percent_within_a_few_hall_steps(rig_args):
    """At 100 %, 40 rpm (the paper's Fig 8 run) a simple PI holds the measured actuator within ±5 of
    the Hall sensor's 0.025 mm steps of the setpoint over the last second (its noise is 0.02 mm rms,
    so a second's samples reach ±3 steps by themselves). The paper's ±0.2 % of displacement is
    ±0.06 mm with this geometry's map (3.4 % per mm of l14 at 100 %), inside that noise: the campaigns
    ask ±1 % there (prototype.toml's [geometry])."""
    rig = Rig(**rig_args, l14_m=0.121)
    measured = run_pi(rig, rig.proto.motor.l14_full_m, 1500)
    assert np.max(np.abs(measured[-1000:] - rig.proto.motor.l14_full_m)) <= 5 * rig.proto.sensors.hall_resolution_m + 1e-9


def test_pi_settles_100_to_50_percent(rig_args):
    """The same PI takes the DAM from 100 % to 50 % within 60 ms and then holds the measured
    displacement within ±0.5 %, the campaigns' hold criterion at 50 %: there the load's ripple pushes
    the DAM against its oil springs, and a millimetre of l14 is 2 % of displacement (0.7 % at 100 %);
    measured ±0.41 % with the identified geometry (±0.33 % with the one before)."""
    rig = Rig(**rig_args, l14_m=0.121)
    lo, hi = rig.kin.l14_range_m
    measured = run_pi(rig, rig.proto.motor.l14_half_m, 2000)
    frac = rig.kin.fractional_displacement(np.clip(measured[::4], lo, hi))
    assert np.max(np.abs(frac[60 // 4:] - 0.5)) < 0.005  # within 60 ms, and no late excursion beyond the band
    assert np.max(np.abs(frac[-250:] - 0.5)) < 0.005


def test_locked_dam_needs_the_inverse_models_force(proto, kin):
    """DAM pinned at 100 %, 40 rpm, 22 MPa (the paper's case): the force the rig's mechanism needs,
    sampled every 100 µs substep, has the inverse model's mean and extremes (within 0.5 %: the
    rig's backward-Euler cylinder steps against the model's BDF2; the tables' interpolation is 2e-5;
    the extremes to 0.5 % of the force's range, as the maximum lies near zero) and its ripple's
    strongest harmonic is a multiple of the 35th per revolution (this geometry's force has two maxima
    per period: the 70th)."""
    from plant.analysis import MotorModel, analyse
    from plant.dynamics import InverseDynamics

    rig = Rig(proto, speed_rpm=40.0, delta_p_pa=22e6, l14_m=0.121, kin=kin)
    rig.locked = True
    rig.step(0.0, 0.3)  # the pressures forget their start
    rev = int(round(1.5 / 1e-4))  # one revolution at 40 rpm
    force = np.empty(rev)
    for k in range(rev):
        rig.step(0.0, 1e-4)
        force[k] = rig.truth().load_force_n
    model = analyse(MotorModel(proto, kin, InverseDynamics(kin)), 40.0, 22e6, 0.121, dt_s=1e-4)
    ref = model.actuator_force_no_friction_n[model.window(model.t_step_s)]
    assert force.mean() == pytest.approx(ref.mean(), rel=5e-3)
    assert force.max() == pytest.approx(ref.max(), abs=5e-3 * np.ptp(ref))
    assert force.min() == pytest.approx(ref.min(), abs=5e-3 * np.ptp(ref))
    spectrum = np.abs(np.fft.rfft(force - force.mean()))
    assert np.argmax(spectrum) % 35 == 0


def test_centred_valve_holds_a_balanced_load(rig_args):
    """Shaft still and no pressure difference: the initial chambers balance the load (the DAM is
    stuck after the first step) and the centred valve lets it move no faster than its leakage
    allows, v = 2·C_l·(p_m·(A_cap - A_rod) - F_h)/(A_cap² + A_rod²) with F_h the load (the creep test
    below checks that rate within 5 %; here the chambers still relax, so 1.2× of it bounds the
    mean over 2 s). With the identified geometry the pistons' 2 MPa load is +0.49 kN here."""
    rig = Rig(**dict(rig_args, speed_rpm=0.0, delta_p_pa=0.0), l14_m=0.135)
    start = rig.l14
    rig.step(0.0, 1e-4)
    tr, c = rig.truth(), rig.circuit
    assert tr.stuck and tr.hydraulic_force_n == pytest.approx(tr.load_force_n, rel=1e-3, abs=5.0)
    mid = 0.5 * (c.supply_pa + c.tank_pa)
    bound = 2 * c.leakage * abs(mid * (c.cap_area_m2 - c.rod_area_m2) - tr.load_force_n) / (c.cap_area_m2**2 + c.rod_area_m2**2)
    rig.step(0.0, 2.0)
    assert abs(rig.l14 - start) <= 1.2 * bound * 2.0


def test_centred_valve_creeps_at_the_leakage_rate(rig_args):
    """Shaft still at Δp = 5 MPa: the centred valve's four leaking lands let the chambers move to
    p_m ∓ A·v/(2·C_l) (p_m mid-way supply/tank), so the DAM creeps at
    v = 2·C_l·(p_m·(A_cap - A_rod) - F_h)/(A_cap² + A_rod²), F_h = load - friction; measured over
    the last second of 4 s within 5 % (the chambers' compression takes the rest). The assumed
    leakage gives ~0.3 mm/s here (at l14 = 125 mm, where the relaxed chambers leave 0.9 kN: nearer
    50 % this geometry's load nearly balances p_m·ΔA); 10× the friction holds it."""
    rig = Rig(**dict(rig_args, speed_rpm=0.0, delta_p_pa=5e6), l14_m=0.125)
    rig.step(0.0, 3.0)
    start, t0 = rig.l14, rig.t
    rig.step(0.0, 1.0)
    tr, c = rig.truth(), rig.circuit
    creep = (rig.l14 - start) / (rig.t - t0)
    mid = 0.5 * (c.supply_pa + c.tank_pa)
    f_h = tr.load_force_n - tr.friction_force_n
    expected = 2 * c.leakage * (mid * (c.cap_area_m2 - c.rod_area_m2) - f_h) / (c.cap_area_m2**2 + c.rod_area_m2**2)
    assert abs(creep) > 1e-4 and creep == pytest.approx(expected, rel=0.05)
    held = Rig(**dict(rig_args, speed_rpm=0.0, delta_p_pa=5e6), l14_m=0.125, as_built=AsBuilt(friction_scale=10.0))
    held.step(0.0, 4.0)
    assert held.l14 == 0.125


def test_lobe_lift_errors_and_lengthening_show_lobe_by_lobe(proto, kin):
    """As built with lobe 2's lift 3 % high and every stroke 1 % long: module 0's piston, DAM
    pinned at 100 %, strokes 1.03·1.01 times the nominal rig's on lobe 2 and 1.01 times on the
    others (to 1e-3: the lobes' windows are cut at the nominal lobe boundaries)."""
    def strokes(as_built):
        rig = Rig(proto, speed_rpm=40.0, delta_p_pa=5e6, l14_m=0.121, kin=kin, as_built=as_built)
        rig.locked = True
        s, cam = [], []
        for _ in range(15000):
            rig.step(0.0, 1e-4)
            s.append(rig.piston_s[0])
            cam.append(rig.cam)
        lobe = (np.mod(np.array(cam), 2 * np.pi) // kin.lobe_period).astype(int)
        s = np.array(s)
        return np.array([np.ptp(s[lobe == k]) for k in range(kin.n_lobes)])

    errors = [0.0, 0.0, 0.03, 0.0, 0.0, 0.0, 0.0]
    ratio = strokes(AsBuilt(lobe_lift_errors=tuple(errors), stroke_lengthening=0.01)) / strokes(None)
    assert ratio == pytest.approx((1 + np.array(errors)) * 1.01, abs=1e-3)


@pytest.mark.parametrize("table, message", [
    ({"lobe_lift_errors": [0.01, 0.02]}, "lobe_lift_errors: must be a list of 7 numbers"),
    ({"friction_scale": -1}, "friction_scale: must be a number in [0.0, 10.0]"),
    ({"stroke_gain": 0.1}, "stroke_gain: unknown key"),
])
def test_bad_as_built_table_is_one_line(table, message):
    with pytest.raises(ParameterError) as err:
        AsBuilt.from_table(table, "rigs/sim.toml", n_lobes=7)
    assert message in str(err.value) and str(err.value).startswith("rigs/sim.toml: [as_built]")
    assert "\n" not in str(err.value)


def test_substep_refinement_converges(rig_args):
    """The same 30 ms of aggressive motion (0.6 m/s, then reversing) with substeps of 200, 100 and
    50 µs against 25 µs: the error in l14 falls with the step (first order: semi-implicit coupling),
    and at the default 100 µs stays below 0.1 mm."""
    def run(h):
        rig = Rig(**dict(rig_args, delta_p_pa=1e6), l14_m=0.125, substep_s=h)
        out = []
        for k in range(30):
            rig.step(0.2 if k < 15 else -0.1, 1e-3)
            out.append(rig.l14)
        return np.array(out)

    ref = run(25e-6)
    errors = [np.max(np.abs(run(h) - ref)) for h in (200e-6, 100e-6, 50e-6)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[1] < 1e-4


@pytest.mark.parametrize("l14_m", [0.121, 0.150])
def test_rig_starts_with_its_load_balanced(rig_args, l14_m):
    """At 100 % and at 50 % (a load the cap side alone cannot take with the rod side mid-way) the
    chambers start within tank … supply and their force equals the mechanism's load after the first
    substep (0.1 %, or 5 N for the small 100 % load at 5 MPa: the cylinder pressures move in
    those 100 µs)."""
    rig = Rig(**rig_args, l14_m=l14_m)
    c = rig.circuit
    cap, rod = rig.servo[2], rig.servo[3]
    assert c.tank_pa <= cap <= c.supply_pa and c.tank_pa <= rod <= c.supply_pa
    rig.step(0.0, 1e-4)
    tr = rig.truth()
    assert tr.stuck and tr.hydraulic_force_n == pytest.approx(tr.load_force_n, rel=1e-3, abs=5.0)


def test_rig_config_as_built_reaches_the_rig_and_names_its_file(tmp_path, proto, kin):
    """A rig config's [as_built] table is validated where it is read and, for the lobe count only
    the motor knows, where the rig is built: both errors name the file and the key."""
    from drivers.calibration import SIM_RIG, load_rig_config

    text = SIM_RIG.read_text()
    bad = tmp_path / "rig.toml"
    bad.write_text(text.replace("friction_scale = 1.0", "friction_scale = -2"))
    with pytest.raises(ParameterError, match=r"rig.toml: \[as_built\] friction_scale: must be a number"):
        load_rig_config(bad)
    bad.write_text(text.replace("lobe_lift_errors = []", "lobe_lift_errors = [0.01, 0.02]"))
    config = load_rig_config(bad)
    with pytest.raises(ParameterError, match=r"rig.toml: \[as_built\] lobe_lift_errors: needs 7 values"):
        Rig(proto, kin=kin, as_built=config.as_built)
    good = tmp_path / "lobe.toml"
    good.write_text(text.replace("lobe_lift_errors = []", "lobe_lift_errors = [0, 0, 0.03, 0, 0, 0, 0]"))
    rig = Rig(proto, kin=kin, as_built=load_rig_config(good).as_built)
    assert rig.lift_factor[2] == pytest.approx(1.03) and rig.lift_factor[0] == 1.0


def test_actuator_chambers_stay_physical_through_fast_moves(rig_args):
    """Sampled every 1 ms: the valve centred at 100 %, 22 MPa (the campaigns' hold), then half open to
    50 % and fully reversed to brake and return (harder than the campaigns' Eq 7 moves, also at
    22 MPa). Cap and rod pressure (all actuators as one) stay above 0 Pa absolute and below the
    campaigns' 16 MPa alarm limit (supply 10.44 MPa: a chamber exceeds it only while the DAM's
    inertia or load drives the actuator against a closing port)."""
    rig = Rig(**dict(rig_args, delta_p_pa=22e6), l14_m=0.121)
    pressures = []

    def run(command, ms, until=lambda: False):
        for _ in range(ms):
            rig.step(command, 1e-3)
            tr = rig.truth()
            pressures.extend((tr.cap_pressure_pa, tr.rod_pressure_pa))
            if until():
                return

    run(0.0, 300)
    run(0.5, 400, lambda: rig.l14 >= 0.148)
    assert rig.l14 >= 0.148
    run(-1.0, 400, lambda: rig.l14 <= 0.125)
    assert rig.l14 <= 0.125
    p = np.array(pressures)
    assert np.all(p > 0.0) and np.all(p < 16e6), (p.min(), p.max())
