"""The campaign's safe-state policy on the issue's case, `--backend virtual --fault stop_rig@1+0.5`
(the rig node stops for 0.5 s during the first hold), and on a stop in the middle of the 100 -> 50 %
move: what the policy asked for happens, and leaving the safe state re-approaches along Eq 7."""

import numpy as np
import pytest
from scipy.signal import savgol_filter

from drivers.faults import parse_fault
from plant.reference_motion import natural_frequency, step_motion
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.runner import execute

SG_WINDOW = 41
"""Savitzky-Golay window (periods) of the measured acceleration: the Hall sensor's 25 µm steps
differentiated twice at 1 kHz are ±50 m/s² of noise; a 40 ms quadratic fit brings them below
1 m/s² while keeping the Eq 7 move's shape (its T_s is 300 ms)."""


def campaign(tmp_path, **policy):
    lines = "\n".join(f"{k} = {v!r}" for k, v in policy.items()).replace("'", '"')
    path = tmp_path / "policy.toml"
    path.write_text(DEFAULT_CAMPAIGN.read_text() + f"\n[safe_state]\n{lines}\n")
    return load_campaign(path)


def run(tmp_path, fault: str, **policy):
    return execute(campaign(tmp_path, **policy), backend="virtual", out=tmp_path, logs=False,
                   faults=[parse_fault(fault)])


def recovery(result, action):
    return [e for e in result.events if e.kind == "recovery" and e.action == action]


def test_continue_fails_only_the_step_of_the_drop(tmp_path):
    """policy continue (the default): step 1 fails, named by its safe state; the recovery waits for
    the rig and the other four steps pass (before: the drop failed three steps)."""
    r = run(tmp_path, "stop_rig@1+0.5")
    s = r.summary
    assert [st["status"] for st in s["steps"]] == ["fail", "pass", "pass", "pass", "pass"], s["steps"]
    assert s["steps"][0]["failed_by"].startswith("safe state: stale:") and r.exit_code == 1
    left = recovery(r, "reapproach")
    assert len(left) == 1 and left[0].t_s >= 1.5  # the rig came back at 1.5 s
    assert any(e["kind"] == "recovery" for e in s["events"])


def test_retry_runs_the_step_again_and_passes(tmp_path):
    r = run(tmp_path, "stop_rig@1+0.5", policy="retry", retries=2)
    s = r.summary
    assert r.exit_code == 0 and [st["status"] for st in s["steps"]] == ["pass"] * 5, s["steps"]
    assert [a["outcome"][:11] for a in s["steps"][0]["attempts"]] == ["safe state:"]
    assert len(recovery(r, "retry")) == 1


def test_abort_stops_the_run_with_the_safe_state_as_reason(tmp_path):
    r = run(tmp_path, "stop_rig@1+0.5", policy="abort")
    s = r.summary
    assert r.exit_code == 3 and s["status"] == "aborted"
    assert s["stop_reason"].startswith("aborted: safe state: stale:") and "policy abort" in s["stop_reason"]
    assert [st["status"] for st in s["steps"]] == ["fail"] + ["not run"] * 4
    assert r.records["safe_state"][-1] and r.records["t_s"][-1] < 1.1  # stopped at the trip, the valve safe


def reapproach_window(r, settling_s, proto_retracted_m):
    """The re-approach's records (2 T_s) and the 0.6 s from its start: times, measured l14 over the
    0.6 s, setpoint l14 (through the displacement map) over the re-approach, its start."""
    from plant.kinematics import MotorKinematics
    from plant.parameters import load_prototype
    from vdlm_hil.run.estimator import DisplacementMap

    (left,) = recovery(r, "reapproach")
    rec = r.records
    w = (rec["t_s"] >= left.t_s - 1e-9) & (rec["t_s"] < left.t_s + 2 * settling_s - 1e-9)
    wide = (rec["t_s"] >= left.t_s - 1e-9) & (rec["t_s"] < left.t_s + 0.6 - 1e-9)
    dmap = DisplacementMap(MotorKinematics(load_prototype()))
    measured = rec["actuator_stroke_m"] + proto_retracted_m
    start = measured[np.flatnonzero(w)[0] - 1]  # the reading the re-approach starts from
    setpoint = np.array([dmap.l14_at(f) for f in rec["setpoint"][w]])
    return rec["t_s"][w] - left.t_s, measured[wide], setpoint, start, dmap


@pytest.mark.parametrize("settling_s", [0.3, pytest.param(0.02, marks=pytest.mark.slow)])
def test_reapproach_after_a_stop_mid_move_follows_eq7(tmp_path, settling_s):
    """The rig stops 50 ms into the 100 -> 50 % move and comes back 0.3 s later: the setpoint goes from
    the measured length to step 3's start (50 %) along Eq 7 (within the map's 1e-6 m), and the measured
    l14's acceleration stays within 1.5 × Eq 7's peak ω_n²·|Δ| (the PI's lag and the ±0.15 mm load
    ripple add to the reference's own). With T_s 0.3 s that is ~8 m/s²; a near-step re-approach
    (T_s 20 ms, the slow case) must break the same bound computed for T_s 0.3 s: the test can fail."""
    from plant.parameters import load_prototype

    proto = load_prototype()
    r = run(tmp_path, "stop_rig@1.55+0.3", reapproach_settling_time_s=settling_s)
    t, measured, setpoint, start, dmap = reapproach_window(r, settling_s, proto.servo.actuator_retracted_l14_m)
    target = dmap.l14_at(0.5)
    assert abs(target - start) > 5e-3  # a real distance: the DAM stood between 100 % and 50 %
    eq7 = step_motion(t, start, target, settling_s).l14_m
    assert np.max(np.abs(setpoint - eq7)) < 1e-6
    bound = 1.5 * natural_frequency(0.3) ** 2 * abs(target - start)
    accel = savgol_filter(measured, SG_WINDOW, 2, deriv=2, delta=r.summary["period_s"])
    if settling_s == 0.3:
        assert np.max(np.abs(accel)) <= bound, (np.max(np.abs(accel)), bound)
        assert r.summary["steps"][2]["status"] == "pass"  # step 3 starts where its reference does
    else:
        assert np.max(np.abs(accel)) > bound, (np.max(np.abs(accel)), bound)


def test_stop_rig_on_the_sim_backend_fails_only_step_1_as_on_virtual(tmp_path):
    """The in-process rig after `stop_rig` (value layer: no data, then the heartbeat lost) is alive
    again once the fault ends: the recovery leaves the safe state and steps 2-5 pass, as on virtual
    (before: the heartbeat flag stayed false and the run aborted 10 s later)."""
    r = execute(campaign(tmp_path), backend="sim", out=tmp_path, logs=False, faults=[parse_fault("stop_rig@1+0.5")])
    s = r.summary
    assert [st["status"] for st in s["steps"]] == ["fail", "pass", "pass", "pass", "pass"], s["stop_reason"]
    assert s["steps"][0]["failed_by"].startswith("safe state: stale:") and r.exit_code == 1
    left = recovery(r, "reapproach")  # the rig back at 1.5 s, then clear for [safe_state] clear_for_s (0.5 s)
    assert len(left) == 1 and 2.0 <= left[0].t_s < 2.1
