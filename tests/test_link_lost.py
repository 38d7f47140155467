"""A lost link is a stop of its own: the rig node's process killed (SIGKILL) in the middle of a run
over socketcand ends the run within 0.1 s with the stop reason "link lost: …" (exit 3), the valve
safe and the bus shut down, instead of waiting 10 s for staleness to clear ("safe state did not
clear")."""

import threading
import time

from campaign_texts import campaign, can_steps
from drivers.can_daq import link_gone
from vdlm_hil.run.campaign import load_campaign
from vdlm_hil.run.loop import ControlLoop
from vdlm_hil.run.runner import execute

LINK_LOST_WITHIN_S = 0.1
"""The issue's bound, from the node's death to the loop's last period."""
KILL_AFTER_S = 0.8


def test_killing_the_rig_node_stops_the_run_as_link_lost(tmp_path, beside, monkeypatch):
    from vdlm_hil.run.rig_command import start_rig_process

    path = tmp_path / "can.toml"
    path.write_text(campaign("link", *can_steps(), tables="[safety]\nstale_periods = 20\n"))
    killed = {}
    start = ControlLoop.start

    def start_then_kill(loop):  # the run's loop starts (not the plan's, simulated): the node dies KILL_AFTER_S later
        start(loop)
        if not loop.config.realtime:
            return

        def kill():
            killed["wall_s"] = time.time()
            node.process.kill()
        threading.Timer(KILL_AFTER_S, kill).start()

    monkeypatch.setattr(ControlLoop, "start", start_then_kill)
    with start_rig_process() as node, beside:
        result = execute(load_campaign(path), backend="can", out=tmp_path, bus_options=node.daq_options)
    s = result.summary
    beside.judge_overruns(s)  # a machine that cannot keep time aborts it before the node dies
    assert result.exit_code == 3 and s["status"] == "aborted"
    assert s["stop_reason"].startswith("link lost: socketcand can0 (127.0.0.1:"), s["stop_reason"]
    assert "\n" not in s["stop_reason"]
    records = result.records
    # the rig's frames are stamped on the wall clock: the last one fresh is the node's last tick
    fresh = records[records["fresh_mask"] & 1 == 1]
    assert abs(fresh["daq_t_s"][-1] - killed["wall_s"]) < 0.05
    lost_s = records["t_s"][-1] - fresh["t_s"][-1]
    # before: 10 s of loop time more, then "safe state did not clear within 10 s (stale: …)"
    assert lost_s < LINK_LOST_WITHIN_S, f"the run went on {lost_s * 1e3:.0f} ms after the node died"
    stop = [e for e in result.events if e.kind == "stop"]  # the deactivation's safe valve command, after the loop
    assert stop and stop[-1].cause == s["stop_reason"] and stop[-1].action == "safe_valve"
    assert (result.run_dir / "summary.json").is_file() and (result.run_dir / "run.mcap").is_file()


def test_which_bus_errors_mean_a_link_gone_for_good():
    import errno

    import can

    assert link_gone(ConnectionResetError(errno.ECONNRESET, "Connection reset by peer"))
    assert link_gone(BrokenPipeError(errno.EPIPE, "Broken pipe"))
    assert link_gone(can.CanOperationError("Failed to transmit: Network is down", error_code=errno.ENETDOWN))
    wrapped = can.CanError("Failed to receive")
    wrapped.__cause__ = OSError(errno.ENODEV, "No such device")
    assert link_gone(wrapped)
    assert not link_gone(can.CanOperationError("Failed to transmit: No buffer space available", error_code=errno.ENOBUFS))
    assert not link_gone(can.CanError("Failed to receive: a bad line"))
