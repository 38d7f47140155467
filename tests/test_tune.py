"""`vdlm-hil tune`: the discrete models match the controller and the plant they stand for, the design
meets its request, and the settling time it predicts is what the simulated rig then does."""

import numpy as np
import pytest
from scipy.signal import lfilter

from drivers.sim import SimDaq
from plant.rig import Rig
from vdlm_hil.cli import main
from vdlm_hil.run.controller import PiController, PiGains, eq7_reference, hold_reference, settling_time
from vdlm_hil.run.estimator import DisplacementMap, Estimator
from vdlm_hil.run.loop import ControlLoop, LoopConfig
from vdlm_hil.run.safety import Safety, SafetyConfig
from vdlm_hil.run.samples import EventLog, SampleRing
from vdlm_hil.analysis.tune import design, linearise, pi_transfer, plant_model, predict, tune_at

T = 1e-3


def as_filter(tf):
    num, den = np.atleast_1d(tf.num[0][0]), np.atleast_1d(tf.den[0][0])
    return np.r_[np.zeros(len(den) - len(num)), num], den


def test_pi_transfer_is_the_controller():
    """The transfer function the design uses gives the implemented controller's outputs exactly."""
    gains = PiGains(40.0, 900.0)
    c = PiController(gains, T)
    e = np.random.default_rng(0).normal(0, 1e-3, 300)
    u = [c.update(x, 0.0) for x in e]
    assert np.allclose(lfilter(*as_filter(pi_transfer(gains, T)), e), u, rtol=0, atol=1e-12)


def test_plant_model_is_an_integrator_behind_the_spool(proto):
    """A unit command: after the spool's lag the modelled actuator moves at Kv per second."""
    y = lfilter(*as_filter(plant_model(2.5, proto, T)), np.ones(100))
    assert np.diff(y)[-10:] == pytest.approx(2.5 * T, rel=1e-6)


@pytest.fixture(scope="module")
def valve_gain(proto, kin):
    return linearise(proto, kin, 40.0, 5e6, 0.135, T)


def test_linearisation_finds_both_valve_gains(proto, kin, valve_gain):
    """The two gains follow the orifice law: with the ports' drops K²·Q² and the load F on the piston,
    v² ∝ p_s·A_cap − p_t·A_rod − F extending and p_s·A_rod − p_t·A_cap + F retracting (the same
    constant), so the gains' ratio is the root of those two; measured within 5 % (the 25 ms pulses
    also accelerate the DAM against its friction). At l14 = 135 mm, 5 MPa the load is +1.1 kN:
    extending is the faster by ~7 %, the cap being 1.5 times the rod side's area."""
    rig = Rig(proto, 40.0, 5e6, l14_m=0.135, kin=kin)
    rig.locked = True
    rig.step(0.0, 0.3)
    loads = []
    for _ in range(100):
        rig.step(0.0, 1e-3)
        loads.append(rig.truth().load_force_n)
    load = np.mean(loads)
    c = rig.circuit
    expected = np.sqrt((c.supply_pa * c.cap_area_m2 - c.tank_pa * c.rod_area_m2 - load)
                       / (c.supply_pa * c.rod_area_m2 - c.tank_pa * c.cap_area_m2 + load))
    assert 1.0 < valve_gain.extend_m_s < 6.0 and 1.0 < valve_gain.retract_m_s < 6.0
    assert valve_gain.extend_m_s / valve_gain.retract_m_s == pytest.approx(expected, rel=0.05)
    assert valve_gain.towards(0.0) == pytest.approx(0.5 * (valve_gain.extend_m_s + valve_gain.retract_m_s))


def test_design_meets_the_request(proto, valve_gain):
    kv = valve_gain.towards(0.0)
    plant = plant_model(kv, proto, T)
    r = design(plant, kv, T, settling_time_s=0.1)
    assert r.predicted_settling_s == pytest.approx(0.1, rel=0.05) and r.phase_margin_deg > 45 and r.gain_margin > 2
    assert r.gains.ki_per_m_s == pytest.approx(r.gains.kp_per_m * r.crossover_rad_s / 5)
    fast = design(plant, kv, T, bandwidth_hz=20.0)
    assert fast.bandwidth_hz == pytest.approx(20.0, rel=0.1)
    with pytest.raises(ValueError, match="exactly one"):
        design(plant, kv, T)


@pytest.mark.parametrize("start, end, tolerance", [(0.140, 0.130, 0.15), (0.130, 0.140, 0.45)],
                         ids=["retracting", "extending"])
def test_measured_settling_is_the_predicted_one(proto, kin, start, end, tolerance):
    """Design for 100 ms at 40 rpm, 5 MPa, half-way through a 10 mm move and in its direction; run the
    move as a setpoint step on the simulated rig (2 % band: 0.2 mm). Retracting the rig settles within
    15 % of the prediction (measured 102-113 ms against 101 ms). Extending it settles slower than
    predicted, by up to 45 % (measured 136 ms against 101 ms, whatever the gain): the load resists
    extension, so the overshoot is larger than the linear model's and the DAM's friction slows its return."""
    dmap = DisplacementMap(kin)
    r = tune_at(proto, kin, 40.0, 5e6, dmap.fraction_at(0.5 * (start + end)), T, settling_time_s=0.1,
                direction=np.sign(end - start))
    rig = Rig(proto, 40.0, 5e6, proto.motor.l14_full_m, seed=0, kin=kin)
    est, events, ring = Estimator(kin, dmap), EventLog(), SampleRing(4096)
    loop = ControlLoop(SimDaq(rig), est, Safety(SafetyConfig(), est, events, T), PiController(r.gains, T),
                       ring, events, LoopConfig(T))
    loop.run_step(eq7_reference(proto.motor.l14_full_m, start, 0.2, 1000, T), 0)
    l0 = est.l14_m
    ref = hold_reference(end, 800)
    loop.run_step(ref, 1)
    rec = ring.buffer[1000:ring.count]
    t = rec["t_s"] - rec["t_s"][0]
    measured = settling_time(t, rec["actuator_stroke_m"] + proto.servo.actuator_retracted_l14_m, start, end)
    predicted = settling_time(t, predict(r, ref, l0), l0, end)
    assert predicted == pytest.approx(0.1, rel=0.05)
    assert predicted * 0.95 < measured < predicted * (1 + tolerance)
    assert np.max(np.abs(rec["valve_command"])) < 1.0  # the linear range: no saturation
    assert not events.all()


def test_tune_command(tmp_path, capsys):
    assert main(["tune", "--settling-time-s", "0.08", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for text in ("kp_per_m = ", "ki_per_m_s = ", "gain margin", "phase margin", "predicted settling time (2 %) 8"):
        assert text in out
    assert (tmp_path / "tune.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, said", [
    (["--settling-time-s", "-1"], "--settling-time-s: must be > 0, got -1"),
    (["--bandwidth-hz", "0"], "--bandwidth-hz: must be > 0, got 0"),
])
def test_bad_goal_is_one_line(tmp_path, capsys, argv, said):
    from vdlm_hil.cli import main

    assert main(["tune", "--out", str(tmp_path / "tune"), *argv]) == 2
    assert capsys.readouterr().err == f"vdlm-hil: {said}\n"
    assert not (tmp_path / "tune").exists()
