"""Fault injection: the fault matrix row by row, faults from a campaign step and from the command
line, and a 10 kHz foreign-id flood against the loop's timing across processes."""

from __future__ import annotations

import math
import subprocess
import sys

import can
import numpy as np
import pytest

from drivers.codec import FrameCodec
from drivers.faults import FaultError, FaultyBus, parse_fault
from vdlm_hil.run.campaign import CampaignError, load_campaign
from vdlm_hil.analysis.fault_matrix import FAULT_DURATION_S, run_matrix
from vdlm_hil.run.runner import execute

PERIOD_S = 1e-3
NODE_NICE = 10
"""The flood test's rig node runs at nice +10: the emulator stands in for separate hardware, whose
CPU the loop would not share (on these 2 cores it otherwise delays the loop's wake-ups, flood or not)."""


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    return {row["fault"]: row for row in run_matrix(tmp_path_factory.mktemp("faults"))}


def test_reference_run_raises_no_alarm(matrix):
    ref = matrix["none"]
    assert ref["ok"] and ref["alarms"] == []


@pytest.mark.parametrize("fault", [
    "drop:actuator_stroke_m", "delay:actuator_stroke_m,delay_s=0.05", "bad_checksum:actuator_stroke_m",
    "wrong_dlc:actuator1_cap_pa", "freeze:actuator_stroke_m", "freeze:actuator1_cap_pa",
    "out_of_range:actuator1_cap_pa", "out_of_range:actuator_stroke_m", "nan:actuator1_rod_pa", "nan:actuator_stroke_m",
    "flood", "stop_rig"])
def test_fault_matrix_row(matrix, fault):
    """Detected by the stated alarm within the stated latency (simulated time: exact, no machine
    noise), the action stated, the safe command in the very period of detection, the fault logged."""
    row = matrix[fault]
    assert row["detected_by"] is not None, f"{fault}: not detected"
    assert row["detected_by"].split(":")[0] == row["expected_detector"].split(":")[0], row["detected_by"]
    assert 0 <= row["detection_latency_s"] <= row["stated_latency_s"] + 1e-9
    assert row["action"].startswith({"indicate": "carry on", "safe_state": "safe state", "abort": "abort"}[
        row["expected_action"]])
    assert row["safe_band"] == "yes"
    if row["expected_action"] != "indicate":
        assert row["safe_within_one_period"] is True
    assert row["fault_events"] >= 1  # injected (and cleared, unless the run aborted first)
    assert row["ok"]


def test_matrix_data_lost_is_what_the_fault_took(matrix):
    window_ms = FAULT_DURATION_S * 1e3
    assert matrix["flood"]["data_lost"] == "none"
    assert f"{window_ms:g} ms of every channel" in matrix["stop_rig"]["data_lost"]
    assert f"{window_ms:g} ms of actuator_stroke_m" in matrix["drop:actuator_stroke_m"]["data_lost"]
    assert matrix["freeze:actuator1_cap_pa"]["data_lost"].startswith("none")


def test_parse_fault_gives_a_fault_or_one_line():
    f = parse_fault("delay:actuator_stroke_m@0.5+0.2,delay_s=0.03")
    assert (f.kind, f.channel, f.start_s, f.duration_s, f.delay_s) == ("delay", "actuator_stroke_m", 0.5, 0.2, 0.03)
    assert parse_fault("flood@1+0.5,every_s=2").active(3.2) and not parse_fault("flood@1+0.5,every_s=2").active(3.6)
    for bad, words in [("melt:actuator_stroke_m", "kind"), ("drop:nowhere", "channel"), ("drop", "channel"),
                       ("flood:actuator_stroke_m", "no channel"), ("drop:actuator_stroke_m@x", "not a number"),
                       ("drop:actuator_stroke_m@1+0", "duration_s"), ("drop:actuator_stroke_m,speed=3", "option")]:
        with pytest.raises(FaultError, match=words) as info:
            parse_fault(bad)
        assert "\n" not in str(info.value)


def test_step_fault_from_a_campaign_is_injected_at_the_step_time_and_logged(tmp_path):
    """A [step.fault] in the second step counts from that step's start; sim backend (value layer)."""
    text = (load_campaign("campaigns/faults.toml").text.replace('duration_s = 1.0', 'duration_s = 0.3')
            + '\n[[step]]\nname = "second"\nspeed_rpm = 40.0\ndelta_p_pa = 5.0e6\ndisplacement = 0.75\nduration_s = 0.3\n'
              '[step.fault]\nkind = "nan"\nchannel = "actuator1_rod_pa"\nstart_s = 0.1\nduration_s = 0.05\n')
    path = tmp_path / "c.toml"
    path.write_text(text)
    campaign = load_campaign(path)
    assert campaign.steps[1].faults[0].kind == "nan"
    result = execute(campaign, backend="sim", out=tmp_path / "logs", logs=False)
    injected = [e for e in result.events if e.kind == "fault" and e.action == "inject"]
    assert len(injected) == 1 and math.isclose(injected[0].t_s, 0.4, abs_tol=1e-9) and injected[0].step == 1
    alarm = next(e for e in result.events if e.kind == "alarm" and "over_pressure:actuator1_rod_pa" in e.cause)
    assert math.isclose(alarm.t_s, 0.4, abs_tol=1e-9)
    r = result.records
    k = int(np.argmax(r["t_s"] >= 0.4 - 1e-9))
    assert r["safe_state"][k] and r["valve_command"][k] == campaign.safety.safe_valve_command
    assert any(e["kind"] == "fault" for e in result.summary["events"])


@pytest.mark.parametrize("table, words", [
    ('kind = "melt"', "kind"), ('kind = "drop"\nchannel = "actuator_stroke_m"\nstart_s = 5.0', "start_s"),
    ('kind = "drop"\nchannel = 3', "channel: must be a string"), ('kind = "drop"\nwhen = 1', "when: unknown key")])
def test_bad_step_fault_is_one_line_naming_the_step(tmp_path, table, words):
    text = load_campaign("campaigns/faults.toml").text + "[step.fault]\n" + table + "\n"
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(CampaignError, match=words) as info:
        load_campaign(path)
    assert "[[step]] 1" in str(info.value) and "\n" not in str(info.value)


def test_bad_fault_on_the_command_line_exits_2_with_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "run", "campaigns/faults.toml", "--out", str(tmp_path),
                           "--fault", "drop:nowhere"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "channel 'nowhere'" in proc.stderr
    assert not any(tmp_path.iterdir())


def test_unknown_matrix_row_is_one_line_before_any_run(tmp_path, capsys):
    from vdlm_hil.cli import main

    assert main(["faults", "--out", str(tmp_path), "--only", "nothing"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vdlm-hil: --only nothing: no row of the matrix") and err.count("\n") == 1
    assert not any(tmp_path.iterdir())


def test_faulty_bus_on_the_receiving_side_of_a_bus():
    """In front of the application (side="recv"): bad checksum counted by the codec, the flood's
    foreign ids counted as unknown, the other frames untouched."""
    clock = [0.0]
    tx = can.Bus(interface="virtual", channel="faults-recv", preserve_timestamps=True)
    rx = FaultyBus(can.Bus(interface="virtual", channel="faults-recv", preserve_timestamps=True),
                   [parse_fault("bad_checksum:actuator_stroke_m@0.01+0.01"), parse_fault("flood@0.03+0.002")],
                   lambda: clock[0], side="recv")
    node, app = FrameCodec(receives=()), FrameCodec(receives=("RigActuator1", "RigActuator2"))
    try:
        for k in range(40):
            clock[0] = k * PERIOD_S
            tx.send(node.encode("RigActuator1", {"Actuator1CapPressure": 1e6, "Actuator1RodPressure": 1e6,
                                                 "ActuatorStroke": 0.05}, timestamp=clock[0]))
            tx.send(node.encode("RigActuator2", {"Actuator2CapPressure": 1e6, "Actuator2RodPressure": 1e6},
                                timestamp=clock[0]))
            good = 0
            while (msg := rx.recv(timeout=0.0)) is not None:
                good += app.decode(msg) is not None
    finally:
        tx.shutdown()
        rx.shutdown()
    assert app.errors["bad_checksum"] == 10
    # 10 kHz, seen at the two periods inside the 2 ms window: one at its start, ten more 1 ms later.
    assert app.errors["unknown_id"] == rx.injected == 11
    assert app.errors["wrong_dlc"] == 0


def _block_p99s(lateness: np.ndarray, mask: np.ndarray) -> list[float]:
    """p99 lateness of each contiguous run of periods where mask holds (runs of 100 periods or more)."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return [float(np.percentile(lateness[a:b], 99)) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 100]


def _flood_run(path, tmp_path, campaign):
    """One real-time run against the flooding rig node: (median block p99 flooded, quiet) [s]."""
    from vdlm_hil.run.rig_command import start_rig_process

    with start_rig_process("--fault", "flood@0+0.5,every_s=1.0", nice=NODE_NICE) as node:
        result = execute(campaign, backend="can", out=tmp_path / "logs", logs=False, bus_options=node.daq_options)
        summary = node.stop()
    assert result.summary["stop_reason"] == "completed", result.summary["stop_reason"]
    r = result.records
    names = [a.name for a in campaign.safety.alarms((0.12, 0.15))]  # the order (the bits) does not depend on the range
    flooded = (r["alarm_bits"] & (1 << names.index("foreign_frames"))) != 0
    # Smear the alarm over 20 ms either side: frames over TCP come in bursts, so the alarm flickers.
    smeared = np.convolve(flooded.astype(float), np.ones(41), mode="same") > 0
    assert 0.25 < smeared.mean() < 0.75, f"flooded share {smeared.mean():.2f}; node: {summary}"
    flood_blocks, quiet_blocks = _block_p99s(r["lateness_s"], smeared), _block_p99s(r["lateness_s"], ~smeared)
    assert len(flood_blocks) >= 3 and len(quiet_blocks) >= 3, (len(flood_blocks), len(quiet_blocks))
    p99_flood, p99_quiet = float(np.median(flood_blocks)), float(np.median(quiet_blocks))
    # Periods skipped are reported, not bounded: on 2 shared cores the node's process and the bus
    # trace's writer thread take their share of the CPU while the flood lasts (bench/bench_flood.py).
    jumps = np.diff(r["period"]) - 1
    print(f"median block p99 lateness flooded {p99_flood * 1e6:.0f} µs, quiet {p99_quiet * 1e6:.0f} µs; periods "
          f"skipped flooded {int(jumps[smeared[1:]].sum())} of {int(smeared.sum())}, quiet "
          f"{int(jumps[~smeared[1:]].sum())} of {int((~smeared).sum())}")
    return p99_flood, p99_quiet


def test_foreign_id_flood_keeps_the_loop_at_rate(tmp_path):
    """10 kHz of foreign ids (ten times the 1 kHz sensor rate) from the rig node's process, half of
    every second, against a real-time run over socketcand: the flooded periods' p99 lateness within
    2× that of the quiet periods of the same run. Each half-second block gets its own p99 and the
    median over blocks is compared (a stall of the shared machine spoils one block, not the
    figure); floored at 50 µs (a sleep-and-spin loop's p99 here is a few µs, and twice a few µs is
    noise, not the flood's cost). The flooded periods are those the foreign_frames alarm saw. Other
    jobs on the shared machine can load it for the length of a run: a run that misses is repeated,
    up to three runs, and one within the bound passes (a flood that really slows the loop misses in
    every run). Skipped only when the quiet blocks themselves miss by more than a period (the
    machine cannot keep time)."""
    # The overrun budget out of the way: this machine's own stalls overrun a few periods a second,
    # flood or not; what is measured here is the lateness.
    text = (load_campaign("campaigns/faults.toml").text.replace("duration_s = 1.0", "duration_s = 5.0")
            .replace("overrun_budget = 10", "overrun_budget = 100000")
            .replace("stale_periods = 20 ", "stale_periods = 250 "))  # a stall of the shared machine is no safe state here
    path = tmp_path / "flood.toml"
    path.write_text(text)
    campaign = load_campaign(path)
    runs = []
    for attempt in range(3):
        p99_flood, p99_quiet = _flood_run(path, tmp_path / f"run{attempt}", campaign)
        runs.append((p99_flood, p99_quiet))
        if p99_quiet <= PERIOD_S and p99_flood <= 2 * max(p99_quiet, 50e-6):
            return
    if all(quiet > PERIOD_S for _, quiet in runs):
        pytest.skip(f"the quiet periods' median block p99 lateness was {min(q for _, q in runs) * 1e3:.1f} ms or more, "
                    "more than a period: the machine cannot keep 1 kHz now, flood or not")
    pytest.fail(f"flooded vs quiet median block p99 lateness [s] in three runs: {runs}")


def test_a_frame_fault_on_the_sim_backend_is_refused(tmp_path):
    with pytest.raises(ValueError, match="bad_checksum:actuator_stroke_m: works on frames") as info:
        execute(load_campaign("campaigns/faults.toml"), backend="sim", out=tmp_path / "logs", logs=False,
                faults=[parse_fault("bad_checksum:actuator_stroke_m@0.1")])
    assert "\n" not in str(info.value) and not (tmp_path / "logs").exists()
