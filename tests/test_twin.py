"""The twin beside the run (vdlm_hil/twin.py): faults inside the ranges detected by the residual
alarms within the issue's latency goals where no limit alarm trips, no residual alarm on nominal runs,
the residual channels in run.mcap and run.rrd.

Fault sizes (the default campaign, simulated time, the recorder's twin deciding and the loop's safety
taking the alarm, the latency measured on the event the safety logs):

- offset 0.25 MPa on actuator 1's cap transducer: 4.8× its ±0.052 MPa accuracy, the smallest a pair
  of in-spec transducers (threshold 2 accuracies + noise: 0.108 MPa) sees whatever the other's error
  (> 2 thresholds); goal 0.3 s.
- gain 0.93 (7 % low) on actuator 1's cap transducer at the 100 % hold (cap ≈ 3.3 MPa): goal 0.3 s.
- offset 3 mm on the Hall stroke (3× its ±1 mm accuracy) in the 50 % hold: goal 0.3 s.
- drift 6 mm/s on the Hall stroke (3× its accuracy within 0.5 s): goal 0.6 s.
- leak 3.3e-12 m³/(s·Pa) across the pistons: 1 l/min at 5 MPa; goal 0.6 s.
- valve_null 0.02 (2 % of full command): goal 0.6 s.
- stick ×3 (the DAM's friction) from 2.6 s, in the 50 % hold, where the load's ripple at 22 MPa drives the
  DAM against its friction: the force residual, goal 0.6 s (measured 0.19 s: the twin decides 0.11 s
  after the fault, the window's 0.1 s mean and the smoothing's 10 ms; the safety takes it up to 40
  periods later, the loop's lead on the twin in simulated time). In the 100 % hold the stuck DAM's
  force stays inside the nominal band: there a binding pin shows at the next move only.
"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from drivers.faults import parse_fault
from vdlm_hil.recording.mcap_log import RESIDUAL_TOPIC
from vdlm_hil.recording.recover import rerun_cli
from vdlm_hil.run.campaign import CAMPAIGNS_DIR, DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.runner import execute
from vdlm_hil.twin import ALARM_NAMES, RESIDUALS, operating_points, recompute

POINTS = operating_points(load_campaign(DEFAULT_CAMPAIGN).steps)
BATCH_EXACT = [name for name in RESIDUALS if name != "force_n"]
"""The residuals formed bit for bit alike whatever the batches; the force's cylinder pressures restart
their integrator's two-step history at each batch (Eq 12 from the carried pressures): within
`FORCE_BATCH_N` of each other."""
FORCE_BATCH_N = 0.5
"""0.1 % of the force residual's ~0.5 kN limit (measured: 0.03 N)."""

FAULTS = {  # spec -> (the residual alarms that may detect it, latency goal [s])
    "offset:actuator1_cap_pa@1.0,value=2.5e5": (("residual:cap_pair",), 0.3),
    "gain:actuator1_cap_pa@1.0,value=0.93": (("residual:cap_pair",), 0.3),
    "offset:actuator_stroke_m@2.6,value=0.003": (("residual:stroke", "residual:cap_flow", "residual:rod_flow"), 0.3),
    "drift:actuator_stroke_m@2.6,value=0.006": (("residual:stroke", "residual:cap_flow", "residual:rod_flow",
                                                 "residual:force"), 0.6),  # the load tables at a DAM the Hall misplaces
    "leak@1.0,value=3.3e-12": (("residual:cap_flow", "residual:rod_flow"), 0.6),
    "valve_null@1.0,value=0.02": (("residual:cap_flow", "residual:rod_flow"), 0.6),
    "stick@2.6,value=3": (("residual:force",), 0.6),
}


def _alarms(result):
    return [e for e in result.events if e.kind == "alarm"]


FAST_FAULTS = ("offset:actuator1_cap_pa@1.0,value=2.5e5", "leak@1.0,value=3.3e-12", "stick@2.6,value=3")
"""One sensor, one servo and one linkage fault in the fast suite; the others ~12 s each, in the slow one."""


@pytest.mark.parametrize("spec", [s if s in FAST_FAULTS else pytest.param(s, marks=pytest.mark.slow) for s in sorted(FAULTS)])
def test_fault_inside_the_ranges_is_a_residual_alarm_and_no_limit_alarm(tmp_path, spec):
    detectors, goal_s = FAULTS[spec]
    fault = parse_fault(spec)
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=tmp_path, faults=[fault])
    alarms = _alarms(result)
    assert alarms, f"{spec}: no alarm at all"
    assert all(a.channel.startswith("residual:") for a in alarms), [a.cause for a in alarms]  # no limit alarm
    first = alarms[0]
    assert first.channel in detectors, first.cause
    assert 0 < first.t_s - fault.start_s <= goal_s, (first.t_s - fault.start_s, first.cause)
    assert first.action == "indicate"
    if fault.kind == "leak":  # the oil balance recovers the leak's flow: -C·(p_cap − p_rod) out of the cap side
        _the_cap_balance_recovers_the_leak(result.records, fault.value)


def _the_cap_balance_recovers_the_leak(records, coefficient):
    """Over the rest of the 100 % hold (1.2–1.5 s), within 20 % (the Hall's steps over the window,
    the valve's own land leakage in the model)."""
    from plant.parameters import load_prototype

    r = recompute(records, load_prototype(), 1e-3)
    w = (records["t_s"] > 1.2) & (records["t_s"] < 1.5)
    cap = 0.5 * (records["actuator1_cap_pa"] + records["actuator2_cap_pa"])[w]
    rod = 0.5 * (records["actuator1_rod_pa"] + records["actuator2_rod_pa"])[w]
    expected = -coefficient * np.mean(cap - rod)
    assert np.mean(r["cap_flow_m3_s"][w]) == pytest.approx(expected, rel=0.2)
    assert np.mean(r["rod_flow_m3_s"][w]) == pytest.approx(-expected, rel=0.2)


@pytest.mark.slow
def test_residual_alarm_takes_the_safe_state_where_the_campaign_says_so(tmp_path):
    text = (DEFAULT_CAMPAIGN.read_text().replace("[safety]\n", '[safety]\nresidual_action = "safe_state"\n', 1))
    path = tmp_path / "safe.toml"
    path.write_text(text)
    result = execute(load_campaign(path), out=tmp_path, faults=[parse_fault("valve_null@1.0,value=0.02")])
    first = _alarms(result)[0]
    assert first.channel.startswith("residual:") and first.action == "safe_state"
    rec = result.records
    after = rec[rec["t_s"] > first.t_s + 1e-9][:5]
    assert np.all(after["safe_state"]) and np.all(after["valve_command"] == 0.0)


def test_nominal_default_run_has_no_residual_alarm_and_its_residuals_in_both_logs(default_run):
    from mcap.reader import make_reader

    from vdlm_hil.recording.mcap_log import read_run

    _, events, _ = read_run(default_run / "run.mcap")
    assert not [e for e in events if e.kind == "alarm"], [e.cause for e in events if e.kind == "alarm"]
    with open(default_run / "run.mcap", "rb") as f:
        counts = {}
        for _, channel, _ in make_reader(f).iter_messages(topics=[RESIDUAL_TOPIC]):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    samples, _, _ = read_run(default_run / "run.mcap")
    assert counts.get(RESIDUAL_TOPIC) == len(samples)
    for args in (["rrd", "verify", default_run / "run.rrd"], ["mcap", "check", default_run / "run.mcap"]):
        out = subprocess.run([rerun_cli(), *map(str, args)], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    listing = subprocess.run([rerun_cli(), "rrd", "print", "-v", str(default_run / "run.rrd")], capture_output=True, text=True,
                             timeout=120).stdout
    for name in RESIDUALS:
        assert f"/residual/{name}" in listing, name


def test_residuals_do_not_depend_on_the_batches_they_come_in(default_run, proto):
    """The logger process takes whole drains, the recorder's thread slices of 50, the summary all at
    once: the same residuals (the twin carries its windows from batch to batch)."""
    from vdlm_hil.recording.mcap_log import read_residuals, read_run

    samples = read_run(default_run / "run.mcap")[0][:3000]
    a = recompute(samples, proto, 1e-3, batch=50, points=POINTS)
    b = recompute(samples, proto, 1e-3, batch=137, points=POINTS)
    logged = read_residuals(default_run / "run.mcap")[:3000]  # and what the run's own twin logged
    for other in (b, logged):
        for name in BATCH_EXACT:
            assert np.allclose(other[name], a[name], rtol=1e-9, atol=0, equal_nan=True), name
        assert np.array_equal(np.isfinite(other["force_n"]), np.isfinite(a["force_n"]))
        assert np.count_nonzero(np.isfinite(a["force_n"])) > 2000  # formed after the pressures' start-up
        assert np.allclose(other["force_n"], a["force_n"], rtol=0, atol=FORCE_BATCH_N, equal_nan=True)


HOLD_FRACTION = 0.4
"""A healthy hold's mean force residual within 0.4 of its limit: the model gives the middle of the
friction band, a held DAM rests anywhere in it (measured: up to 0.30, the 50 % hold, where the load's
ripple makes it stick and slip)."""
SLIDE_TOLERANCE = 0.4
"""Friction ×3 against the healthy run where the DAM slides a whole window: the two runs' moves are
not the same trajectory (the controller's integral meets three times the friction: the DAM breaks
away later and faster, the chambers ring otherwise): measured 1.31 and 0.78 of the prediction."""


def test_force_residual_physics_holds_and_friction_x3_in_the_moves(default_run, proto, tmp_path):
    """Healthy: each hold's mean force residual within HOLD_FRACTION of its limit. Friction ×3 from
    1.0 s: where the DAM slides through a whole window (the 100 → 50 % move extends the actuator over
    1.52–1.62 s, the 50 → 100 % move retracts it over 3.52–3.62 s: the records at 1.63 s and 3.63 s carry
    those windows) the residual moves by what the friction model says: the DAM's friction, then three
    times the model's band half-width against the motion, less the nominal one the twin expects:
    2 × the band (the limit less the transducers' part), in the direction of the motion."""
    from vdlm_hil.model_uncertainty import Transducers
    from vdlm_hil.recording.mcap_log import read_residuals

    healthy = read_residuals(default_run / "run.mcap")
    t = healthy["t_s"]
    for a, b in ((0.6, 1.5), (2.7, 3.5), (4.7, 6.0)):  # the holds, after the pressures' start-up and the moves' end
        w = (t >= a) & (t < b) & np.isfinite(healthy["force_n"])
        assert abs(np.mean(healthy["force_n"][w])) <= HOLD_FRACTION * np.mean(healthy["force_limit_n"][w]), (a, b)
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=tmp_path, faults=[parse_fault("stick@1.0,value=3")],
                     logs=False)
    stuck = recompute(result.records, proto, 1e-3, points=POINTS)
    transducers_n = Transducers.from_prototype(proto).force_n
    for at_s, direction in ((1.63, 1.0), (3.63, -1.0)):
        k = int(np.argmin(np.abs(stuck["t_s"] - at_s)))
        assert abs(healthy["t_s"][k] - at_s) < 1e-9
        predicted = direction * 2 * (stuck["force_limit_n"][k] - transducers_n)
        moved = stuck["force_n"][k] - healthy["force_n"][k]
        assert moved == pytest.approx(predicted, rel=SLIDE_TOLERANCE), (at_s, moved, predicted)


def test_nominal_virtual_backend_has_no_residual_alarm(tmp_path):
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=tmp_path, backend="virtual")
    assert not [a.cause for a in _alarms(result)]


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(20))
def test_nominal_runs_over_20_seeds_of_the_sensors_raise_no_residual_alarm(tmp_path, seed):
    campaign = load_campaign(DEFAULT_CAMPAIGN)
    from dataclasses import replace

    result = execute(replace(campaign, seed=seed), out=tmp_path)
    assert not [a.cause for a in _alarms(result) if a.channel in ALARM_NAMES]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper_experiment", "identification"])
def test_every_shipped_nominal_campaign_raises_no_residual_alarm(tmp_path, name):
    """faults.toml injects faults on purpose: not a nominal campaign."""
    result = execute(load_campaign(CAMPAIGNS_DIR / f"{name}.toml"), out=tmp_path)
    assert not [a.cause for a in _alarms(result) if a.channel in ALARM_NAMES]


@pytest.mark.slow
def test_nominal_realtime_run_across_processes_raises_no_residual_alarm(tmp_path):
    """Real time: the twin in the logger process, its decisions down the pipe."""
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=tmp_path, pacing="realtime")
    assert not [a.cause for a in _alarms(result) if a.channel in ALARM_NAMES]


@pytest.mark.slow
def test_across_processes_a_healthy_rig_raises_no_residual_alarm(tmp_path):
    """The can backend against `vdlm-hil rig` in its own process (socketcand), in real time."""
    from vdlm_hil.run.rig_command import start_rig_process

    with start_rig_process() as node:
        healthy = execute(load_campaign(DEFAULT_CAMPAIGN), backend="can", out=tmp_path, bus_options=node.daq_options)
    assert not [a.cause for a in _alarms(healthy) if a.channel in ALARM_NAMES]


def test_a_bad_residual_action_is_one_line_naming_the_key(tmp_path):
    from vdlm_hil.run.campaign import CampaignError

    path = tmp_path / "bad.toml"
    path.write_text(DEFAULT_CAMPAIGN.read_text().replace("[safety]\n", '[safety]\nresidual_action = "ignore"\n', 1))
    with pytest.raises(CampaignError) as err:
        load_campaign(path)
    assert "[safety] residual_action" in str(err.value) and "\n" not in str(err.value)


def _rig_records(proto, how: str, late=range(1125, 1145), period_s=1e-3):
    """1.5 s of the simulated rig under a 2 Hz valve command (±0.03, the actuator well inside its
    stroke), read once a period as a rig node's frames are, except in `late`: `gap`, the loop overran
    and read nothing while the rig ran on under the last command; `held`, the loop read but the rig's
    frames were late, its records hold the last reading (not fresh) while the commands go on."""
    from drivers.daq import CHANNELS
    from plant.rig import Rig
    from vdlm_hil.run.samples import SAMPLE_DTYPE

    rig, rows, last = Rig(proto, seed=1), [], None
    u = 0.0
    for k in range(1500):
        if not (how == "gap" and k in late):
            u = 0.03 * np.sin(2 * np.pi * 2.0 * k * period_s)
            if how == "held" and k in late:
                row = last.copy()
                row["fresh_mask"] = 0
            else:
                row = np.zeros((), SAMPLE_DTYPE)
                si = rig.suite.to_si(rig.sensors())
                row["daq_t_s"] = si.t_s
                for name in CHANNELS:
                    row[name] = getattr(si, name)
                row["fresh_mask"] = (1 << len(CHANNELS)) - 1
                last = row.copy()
            row["period"], row["t_s"], row["valve_command"] = k, k * period_s, u
            rows.append(row)
        rig.step(u, period_s)
    return np.array(rows)


@pytest.mark.parametrize("how", ["gap", "held"])
def test_the_oil_balance_holds_through_readings_that_come_late(proto, how):
    """20 ms of the rig's motion at the command's peak without a reading on time. The balance is on the
    DAQ's clock (`daq_t_s`): after an overrun's gap it is judged at once, within its limit; windows
    that hold a longer hole of held readings (`FLOW_MAX_HOLE`) are not judged, and once past it the
    balance is within its limit again. Before: it counted one period of valve flow per record, 1.8× its
    limit after the gap (an alarm) or across the held readings — what made `residual:rod_flow` trip
    across processes (the can backend against the rig node) where an overrun skipped deadlines."""
    from vdlm_hil.twin import FLOW_WINDOW_S, Twin

    records = _rig_records(proto, how)
    twin = Twin(proto, 1e-3)
    batches = [twin.process(records[k:k + 50]) for k in range(0, len(records), 50)]
    out = np.concatenate([b[0] for b in batches])
    assert not [c for b in batches for c in b[1]]
    t = out["t_s"]
    end = 1.145  # the first fresh reading after the late ones
    judged = (t >= end) & (t < 1.25) if how == "gap" else (t >= end + FLOW_WINDOW_S) & (t < 1.25)
    for name in ("cap_flow_m3_s", "rod_flow_m3_s"):
        ratio = np.abs(out[name]) / out[name.replace("_m3_s", "_limit_m3_s")]
        assert np.all(np.isfinite(ratio[judged])), name
        assert np.max(ratio[judged]) < 1.0, (name, np.max(ratio[judged]))
        if how == "held":
            assert not np.any(np.isfinite(ratio[(t >= 1.125) & (t < end + FLOW_WINDOW_S)])), name
