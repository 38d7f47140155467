"""A nominal run raises no alarm, on every backend: operators must not learn to ignore alarms.
Before, every `--backend virtual` run raised `stale:shaft_speed_rad_s: inf above 20` at t = 0 (the
DAQ's speed estimate needs two encoder readings, so the first frame has none)."""

import pytest

from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.runner import execute
from campaign_texts import can_steps

def alarms(result):
    return [e for e in result.events if e.kind == "alarm"]


@pytest.mark.parametrize("backend", ["sim", "virtual"])
def test_default_campaign_raises_no_alarm(tmp_path, backend):
    result = execute(load_campaign(DEFAULT_CAMPAIGN), backend=backend, out=tmp_path, logs=False)
    assert result.exit_code == 0
    assert [e.cause for e in alarms(result)] == []
    assert "alarm" not in (result.run_dir / "summary.md").read_text()


CAN = DEFAULT_CAMPAIGN.read_text().split("[[step]]")[0] + "".join(can_steps())


def test_cross_process_bus_raises_no_alarm(tmp_path, beside):
    """The rig node in its own process over socketcand, real time under SCHED_FIFO (skipped, with the
    OS's reason, where it is refused, and with the machine's figure where it cannot keep 1 kHz:
    tests/conftest.py), the default campaign's safety settings: no alarm at all, and every step
    passes, unless the hypervisor stalled the loop, or the machine the rig node, past the staleness
    limit (then the test skips naming the time it took: `Beside.judge_stalls`)."""
    from vdlm_hil.run.rig_command import start_rig_process

    path = tmp_path / "can.toml"
    path.write_text(CAN)
    campaign = load_campaign(path)
    with start_rig_process() as node, beside:
        result = execute(campaign, backend="can", out=tmp_path, bus_options=node.daq_options, logs=False)
    beside.judge_overruns(result.summary)
    beside.judge_stalls(result, campaign.safety.stale_periods * campaign.period_s, node, no_alarm=True)
    assert [e.cause for e in alarms(result)] == []
    assert result.exit_code == 0, [(s["name"], s.get("failed_by")) for s in result.summary["steps"]]
