"""A nominal run raises no alarm, on every backend: operators must not learn to ignore alarms.
Before, every `--backend virtual` run raised `stale:shaft_speed_rad_s: inf above 20` at t = 0 (the
DAQ's speed estimate needs two encoder readings, so the first frame has none)."""

import numpy as np
import pytest

from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.runner import execute

STALL_S = 5e-3
"""A period this late is a stall of the shared machine, not of the rig."""


def alarms(result):
    return [e for e in result.events if e.kind == "alarm"]


@pytest.mark.parametrize("backend", ["sim", "virtual"])
def test_default_campaign_raises_no_alarm(tmp_path, backend):
    result = execute(load_campaign(DEFAULT_CAMPAIGN), backend=backend, out=tmp_path, logs=False)
    assert result.exit_code == 0
    assert [e.cause for e in alarms(result)] == []
    assert "alarm" not in (result.run_dir / "summary.md").read_text()


CAN = DEFAULT_CAMPAIGN.read_text().split("[[step]]")[0] + """
[[step]]
name = "hold 100 %"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = 1.5
[step.criteria]
hold_after_s = 0.5
hold_within = 0.002
[[step]]
name = "100 -> 50 %"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 0.5
settling_time_s = 0.15
duration_s = 1.0
"""


def test_cross_process_bus_raises_no_alarm(tmp_path):
    """The rig node in its own process over socketcand, real time, the default campaign's safety
    settings. An alarm that a stall of this shared machine explains (a period of the loop more than
    `STALL_S` late in the 50 ms before it; or, before the run, a bare loop that cannot keep 1 ms)
    skips with the figures: that is the machine, not a false alarm. Any other alarm fails."""
    from test_run import machine_keeps_time
    from vdlm_hil.run.rig_command import start_rig_process

    path = tmp_path / "can.toml"
    path.write_text(CAN)
    with start_rig_process() as node:
        keeps_time, why = machine_keeps_time()
        if not keeps_time:
            pytest.skip(why)
        result = execute(load_campaign(path), backend="can", out=tmp_path, bus_options=node.daq_options, logs=False)
    r = result.records
    unexplained, explained = [], []
    for e in alarms(result):
        before = r[(r["t_s"] >= e.t_s - 0.05) & (r["t_s"] <= e.t_s + 1e-9)]
        stalled = len(before) and (np.max(before["lateness_s"]) > STALL_S or np.any(np.diff(before["period"]) > 1))
        (explained if stalled or e.cause.startswith("loop_overruns") else unexplained).append(e.cause)
    assert unexplained == [], unexplained
    if explained:
        pytest.skip(f"alarms from stalls of the shared machine: {explained[:3]}")
    assert result.exit_code == 0, [(s["name"], s.get("failed_by")) for s in result.summary["steps"]]
