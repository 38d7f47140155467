"""`vdlm-hil run`: the default campaign passes on the sim backend in simulated time and on the can
backend with the rig node in another process; failing, aborted and signalled runs exit non-zero and
still leave their summary and logs."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.recording.mcap_log import read_run
from vdlm_hil.run.runner import execute
from campaign_texts import HOLD_100, campaign, can_steps, step as campaign_step


SHORT = campaign("short", campaign_step(criteria="hold_within = {hold}\n"), campaign_step("later", 0.2), tables="{safety}\n")


def short(tmp_path, hold=HOLD_100, safety=""):
    path = tmp_path / "short.toml"
    path.write_text(SHORT.format(hold=hold, safety=safety))
    return load_campaign(path)


def test_default_campaign_passes_on_sim_in_simulated_time(tmp_path):
    """Every step passes: the hold at constant conditions within 10 of the Hall sensor's 0.025 mm steps
    (100 %, 40 and 96 rpm; as displacement ±1 %, the map being 3.4 % per mm of l14 there), the
    100 → 50 % and 50 → 100 % adjustments settle within 250 ms, the force within 10 % of the model.
    The run folder holds both summaries and both logs; the MCAP file carries the run's metadata."""
    result = execute(load_campaign(DEFAULT_CAMPAIGN), out=tmp_path)
    s = json.loads((result.run_dir / "summary.json").read_text())
    assert result.exit_code == 0 and s["status"] == "passed" and s["stop_reason"] == "completed"
    assert [st["status"] for st in s["steps"]] == ["pass"] * 5
    hold = {st["name"]: st["criteria"][0]["measured"] for st in s["steps"] if st["criteria"][0]["criterion"].startswith("hold")}
    from plant.kinematics import MotorKinematics
    from plant.parameters import load_prototype

    proto = load_prototype()
    full, step = proto.motor.l14_full_m, proto.sensors.hall_resolution_m
    per_step = abs(float(np.diff(MotorKinematics(proto).fractional_displacement([full, full + step]))[0]))
    assert hold["hold 100 % at 40 rpm"] <= 10 * per_step and hold["hold 100 % at 96 rpm"] <= 10 * per_step
    down = s["steps"][1]
    assert down["settling"]["measured_s"] <= 0.25 and down["settling"]["predicted_s"] > 0
    assert s["pacing"] == "simulated" and s["timing"]["overruns"] == 0
    assert s["loop_time_s"] == pytest.approx(6.0)  # how fast it ran is the host's (bench/), only its arithmetic here
    assert s["wall_time_s"] > 0 and s["realtime_factor"] == pytest.approx(s["loop_time_s"] / s["wall_time_s"])
    md = (result.run_dir / "summary.md").read_text()
    step_rows = [line.split("|") for line in md.splitlines() if line.startswith("| ") and line.split("|")[1].strip().isdigit()]
    assert "PASSED" in md and [row[3].strip() for row in step_rows] == ["pass"] * 5
    assert md.count("| pass |") == 5 + 8  # and each of the 8 criteria passed
    samples, events, meta = read_run(result.run_dir / "run.mcap")
    assert len(samples) == 6000 and meta["complete"] and meta["stop"]["reason"] == "completed"
    assert meta["campaign"]["text"] == DEFAULT_CAMPAIGN.read_text() and meta["backend"] == "sim"
    for key in ("software_version", "host", "start_time", "rig_config", "calibration", "controller", "alarms"):
        assert meta[key], key
    assert [e.cause for e in events if e.kind == "phase"][0] == "step 1: hold 100 % at 40 rpm"
    assert (result.run_dir / "run.rrd").stat().st_size > 0


def test_failed_step_exits_1(tmp_path):
    result = execute(short(tmp_path, hold=1e-6), out=tmp_path, logs=False)
    s = result.summary
    assert result.exit_code == 1 and s["status"] == "failed"
    assert [st["status"] for st in s["steps"]] == ["fail", "pass"]  # a failed criterion does not stop the run
    row = s["steps"][0]["criteria"][0]
    assert row["criterion"] == "hold within ±" and row["measured"] > row["limit"] == 1e-6
    assert (result.run_dir / "summary.md").exists()


def test_abort_stops_the_run_and_exits_3(tmp_path):
    """An abort alarm (here an extra one that trips at once) ends the run in its first period; the rest
    of the campaign is not run, and the summary and the MCAP file say why."""
    safety = '[[safety.alarm]]\nname = "always"\nsignal = "shaft_angle_rad"\nhigh = -1e9\naction = "abort"\n'
    result = execute(short(tmp_path, safety=safety), out=tmp_path)
    s = result.summary
    assert result.exit_code == 3 and s["status"] == "aborted" and s["stop_reason"].startswith("aborted: always")
    assert [st["status"] for st in s["steps"]] == ["fail", "not run"]
    assert s["timing"]["periods"] == 1
    samples, events, meta = read_run(result.run_dir / "run.mcap")
    assert meta["stop"]["exit_status"] == "abort" and samples["safe_state"][0]
    assert any(e.kind == "alarm" and e.action == "abort" for e in events)


def test_sigterm_stops_a_real_time_run_with_its_summary(tmp_path, beside, started):
    """The command in real time (SCHED_FIFO), the default safety limits, SIGTERM once its steps run:
    exit 3, the summary and a closed MCAP file (the loop's overruns judged against the machine's)."""
    path = tmp_path / "long.toml"
    path.write_text(SHORT.format(hold=HOLD_100, safety="").replace("duration_s = 0.3", "duration_s = 30.0"))
    out = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "run", str(path), "--pacing", "realtime",
                             "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=started.env)
    try:
        started.wait(proc, out)
        with beside:
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 3, stderr
    run_dir = next(out.iterdir())
    s = json.loads((run_dir / "summary.json").read_text())
    beside.judge_overruns(s)
    assert s["status"] == "aborted" and s["stop_reason"] == "SIGTERM" and 0.5 < s["loop_time_s"] < 25
    _, _, meta = read_run(run_dir / "run.mcap")
    assert meta["complete"] and meta["stop"]["reason"] == "SIGTERM"


@pytest.mark.slow
@pytest.mark.long_realtime
def test_default_campaign_passes_on_can_with_the_rig_node_in_another_process(tmp_path, beside):
    """The whole default campaign over the cross-process bus: the rig emulator node serves socketcand
    on 127.0.0.1 in a child process, the application runs in real time (SCHED_FIFO, both) with the
    `can` backend and the campaign's own limits, judged against the machine (tests/conftest.py).
    `slow` for its length (6 s of loop, ~30 s in all); its short form under load is in
    tests/test_realtime.py."""
    from vdlm_hil.run.rig_command import start_rig_process

    campaign = load_campaign(DEFAULT_CAMPAIGN)
    with start_rig_process() as node, beside:
        result = execute(campaign, backend="can", out=tmp_path, bus_options=node.daq_options, logs=False)
    s = result.summary
    beside.judge_overruns(s)
    beside.judge_stalls(result, campaign.safety.stale_periods * campaign.period_s, node)
    assert s["pacing"] == "realtime" and s["backend"] == "can"
    assert result.exit_code == 0, [(st["name"], st.get("criteria"), st.get("alarms", [])[:3]) for st in s["steps"]]
    assert (result.run_dir / "bus.blf").stat().st_size > 0  # python-can's own trace of the bus


CAN_SHORT = campaign("can-short", *can_steps(settle_within_s=0.3), tables=(
    "[safety]\n"
    "stale_periods = 20          # as campaigns/default.toml: the rig node's command timeout\n"
    "overrun_budget = 200        # as campaigns/default.toml\n"))


def test_campaign_over_can_with_the_rig_node_in_another_process(tmp_path, beside):
    """The cross-process path: the loop over the `can` backend against the rig node's process, both
    under SCHED_FIFO, with the shipped campaigns' staleness and overrun limits, completes, settles the
    Eq 7 move to 50 % within 300 ms (measured 170-205 ms) and holds 100 % within HOLD_100, ±1 %
    (measured 0.25 %: this geometry's map is 3.4 % per mm of l14 at 100 %); its overruns are judged
    against the machine's (tests/conftest.py). SCHED_FIFO does not stop this virtual machine's own
    stalls (its hypervisor's: up to ~250 ms, bench/bench_loop.py): a step is held to its criteria only
    if none of its periods stalled for the rig node's command timeout (20 ms), which leaves the last
    valve command applied that long (0.39 % off seen here once); such a step must still complete
    without alarms other than staleness. A run whose data went stale past the campaign's limit skips
    with the figure where the hypervisor's steal on the loop's CPU or the rig node's own stall
    explains it (`Beside.judge_stalls`, as in the strict form; seen under load: 25.9 ms without a cap
    reading). The must-show form under load, strict, is in tests/test_realtime.py."""
    from drivers.calibration import load_rig_config
    from vdlm_hil.run.rig_command import start_rig_process

    path = tmp_path / "can.toml"
    path.write_text(CAN_SHORT)
    campaign = load_campaign(path)
    with start_rig_process() as node, beside:
        result = execute(campaign, backend="can", out=tmp_path, bus_options=node.daq_options, logs=False)
    s = result.summary
    beside.judge_overruns(s)
    beside.judge_stalls(result, campaign.safety.stale_periods * campaign.period_s, node)  # the hypervisor's or the node's
    assert s["backend"] == "can" and s["pacing"] == "realtime" and s["bus"]["interface"] == "socketcand"
    assert s["stop_reason"] == "completed" and [st["outcome"] for st in s["steps"]] == ["completed"] * 2
    assert s["realtime"]["scheduler"] == "SCHED_FIFO"
    timeout_us = 1e6 * load_rig_config().node.command_timeout_s
    for step in s["steps"]:
        stall_us = max(step["timing"]["lateness_us"]["max"], step["timing"]["work_us"]["max"])
        if stall_us < timeout_us:  # the node's own account (its stalls, its valve's timeouts) for a failure
            assert step["status"] == "pass", (step["name"], step["criteria"], step["alarms"][:3], node.summary)
        else:
            assert all(c.startswith("stale:") for c in step["alarms"]), (step["name"], stall_us, step["alarms"])
    move = s["steps"][1]
    if max(move["timing"]["lateness_us"]["max"], move["timing"]["work_us"]["max"]) < timeout_us:
        assert move["settling"]["measured_s"] <= 0.3
    assert (result.run_dir / "bus.blf").stat().st_size > 0  # python-can's own trace of the bus
