"""Fault injection: the fault matrix row by row (expectations from the README's table), faults from a
campaign step and from the command line, and a 10 kHz foreign-id flood in simulated time: what it
changes in a run and what each foreign frame costs read(). The flood against the real-time loop
across processes is measured by bench/bench_flood.py. The matrix's tests are `slow` (CI's slow set):
its runs take about a minute and a half; tests/test_safety.py and tests/test_twin.py trip the alarms
in the fast suite."""

from __future__ import annotations

import math
import subprocess
import sys

import can
import numpy as np
import pytest

from drivers.codec import FrameCodec
from drivers.faults import FaultError, FaultyBus, parse_fault
from vdlm_hil.run.campaign import CAMPAIGNS_DIR, CampaignError, load_campaign
from vdlm_hil.analysis.fault_matrix import FAULT_DURATION_S, run_matrix
from vdlm_hil.run.runner import execute

PERIOD_S = 1e-3
FAULTS = CAMPAIGNS_DIR / "faults.toml"


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    return {row["fault"]: row for row in run_matrix(tmp_path_factory.mktemp("faults"), nominal_runs=2)}


@pytest.mark.slow
def test_reference_run_raises_no_alarm(matrix):
    ref = matrix["none"]
    assert ref["ok"] and ref["alarms"] == []


HALL_FRAME = ("actuator1_cap_pa", "actuator1_rod_pa", "actuator_stroke_m")
"""The channels of the Hall sensor's frame, RigActuator1 (README, drivers/vdlm_rig.dbc)."""

# The README's fault matrix, written out here (not taken from vdlm_hil.analysis.fault_matrix): fault
# -> (the alarm that detects it first, the channels it may name or None, stated latency [ms], action).
README_MATRIX = {
    "drop:actuator_stroke_m": ("stale", HALL_FRAME, 22, "safe state"),
    "delay:actuator_stroke_m,delay_s=0.05": ("stale", HALL_FRAME, 22, "safe state"),
    "bad_checksum:actuator_stroke_m": ("bad_frames", None, 2, "safe state"),
    "wrong_dlc:actuator1_cap_pa": ("bad_frames", None, 2, "safe state"),
    "freeze:actuator_stroke_m": ("frozen", ("actuator_stroke_m",), 51, "safe state"),
    "freeze:actuator1_cap_pa": ("frozen", ("actuator1_cap_pa",), 51, "safe state"),
    "out_of_range:actuator1_cap_pa": ("over_pressure", ("actuator1_cap_pa",), 2, "safe state"),
    "nan:actuator1_rod_pa": ("over_pressure", ("actuator1_rod_pa",), 2, "safe state"),
    "out_of_range:actuator_stroke_m": ("displacement_range", None, 2, "abort"),
    "nan:actuator_stroke_m": ("displacement_range", None, 2, "abort"),
    "flood": ("foreign_frames", None, 2, "carry on"),
    "stop_rig": ("stale", None, 22, "safe state"),
}


@pytest.mark.slow
def test_the_matrix_runs_are_tagged_and_left_out_of_the_runs_listing(matrix):
    """`vdlm-hil faults` tags each of its runs fault-matrix in the catalog (the session's, set by
    the conftest): `vdlm-hil runs` leaves them out, `--tag fault-matrix` lists them."""
    from vdlm_hil.catalog.store import Catalog

    with Catalog.open() as catalog:  # the stick row runs the default campaign: every campaign's runs
        tagged = catalog.runs(tag="fault-matrix")
        listed = [r for r in catalog.runs(hidden=False)]
    assert len(tagged) >= len(matrix) and all(r["tags"] == ["fault-matrix"] for r in tagged)
    assert not {r["folder"] for r in tagged} & {r["folder"] for r in listed}


# The README's rows of the faults inside the ranges: fault -> (residual alarms that may detect it, goal [s]).
README_RESIDUAL_ROWS = {
    "offset:actuator1_cap_pa,value=2.5e5": (("residual:cap_pair",), 0.3),
    "gain:actuator1_rod_pa,value=0.93": (("residual:rod_pair",), 0.3),
    "offset:actuator_stroke_m,value=0.003": (("residual:stroke", "residual:cap_flow", "residual:rod_flow"), 0.3),
    "drift:actuator_stroke_m,value=0.006": (("residual:stroke", "residual:cap_flow", "residual:rod_flow", "residual:force"),
                                            0.6),
    "leak,value=1.5e-11": (("residual:cap_flow", "residual:rod_flow"), 0.6),
    "valve_null,value=0.02": (("residual:cap_flow", "residual:rod_flow"), 0.6),
    "stick,value=3": (("residual:force",), 0.6),
}
FALSE_ALARM_ROW = "none × 2 (seeds 0–1)"


@pytest.mark.slow
def test_the_matrix_has_the_readme_rows(matrix):
    assert set(matrix) == {"none", *README_MATRIX, *README_RESIDUAL_ROWS, FALSE_ALARM_ROW}


@pytest.mark.slow
@pytest.mark.parametrize("fault", sorted(README_RESIDUAL_ROWS))
def test_fault_inside_the_ranges_row(matrix, fault):
    """A residual alarm first, within the issue's goal; no limit alarm at all."""
    detectors, goal_s = README_RESIDUAL_ROWS[fault]
    row = matrix[fault]
    assert row["detected_by"] is not None and row["detected_by"].split(":")[0] + ":" + row["detected_by"].split(":")[1] in detectors
    assert 0 < row["detection_latency_s"] <= goal_s
    assert row["limit_alarms"] == "none" and row["ok"]


@pytest.mark.slow
def test_no_false_residual_alarm_over_the_nominal_runs(matrix):
    row = matrix[FALSE_ALARM_ROW]
    assert row["false_alarms"] == 0 and row["nominal_runs"] == 2 and row["ok"]


@pytest.mark.slow
@pytest.mark.parametrize("fault", sorted(README_MATRIX))
def test_fault_matrix_row(matrix, fault):
    """Detected by the README's alarm within its stated latency (simulated time: exact, no machine
    noise), the README's action, the safe command in the very period of detection, the fault logged;
    and the matrix's own verdict agrees."""
    detector, channels, latency_ms, action = README_MATRIX[fault]
    row = matrix[fault]
    assert row["detected_by"] is not None, f"{fault}: not detected"
    name, _, rest = row["detected_by"].partition(":")
    assert name == detector, row["detected_by"]
    if channels is not None:
        assert rest.split()[0].rstrip(":") in channels, row["detected_by"]
    assert 0 <= row["detection_latency_s"] <= latency_ms * 1e-3 + 1e-9, row["detection_latency_s"]
    assert row["action"].startswith(action), row["action"]
    assert row["safe_band"] == "yes"
    if action != "carry on":
        assert row["safe_within_one_period"] is True
    assert row["fault_events"] >= 1  # injected (and cleared, unless the run aborted first)
    assert row["ok"]


@pytest.mark.slow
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
    text = (load_campaign(FAULTS).text.replace('duration_s = 1.0', 'duration_s = 0.3')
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
    text = load_campaign(FAULTS).text + "[step.fault]\n" + table + "\n"
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(CampaignError, match=words) as info:
        load_campaign(path)
    assert "[[step]] 1" in str(info.value) and "\n" not in str(info.value)


def test_bad_fault_on_the_command_line_exits_2_with_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "run", "faults", "--out", str(tmp_path),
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


FLOOD_FRAMES_PER_PERIOD = 10
"""The flood's 10 kHz against the 1 kHz loop: ten foreign frames to read per period."""
READ_COST_PER_FOREIGN_FRAME_S = 20e-6
"""Bound on what one foreign frame adds to read(): ten per period then take at most 20 % of the 1 ms
period (measured ~3 µs, bench/bench_flood.py; the bound leaves room for a loaded machine)."""


def test_flood_on_the_virtual_backend_changes_nothing_but_the_alarm(tmp_path):
    """Simulated time, so exact: 500 ms of 10 kHz foreign ids in a 1 s hold leave every rig reading,
    every freshness bit and every valve command as in the same run without the flood; the
    foreign_frames alarm indicates (it does not act) and no other alarm trips."""
    campaign = load_campaign(FAULTS)
    quiet = execute(campaign, backend="virtual", out=tmp_path / "logs", logs=False, progress=False)
    flood = execute(campaign, backend="virtual", out=tmp_path / "logs", logs=False, progress=False,
                    faults=[parse_fault("flood@0.3+0.5")])
    a, b = quiet.records, flood.records
    assert len(a) == len(b) == 1000 and flood.summary["stop_reason"] == "completed"
    for field in ("valve_command", "actuator_stroke_m", "actuator1_cap_pa", "displacement", "fresh_mask", "safe_state"):
        assert np.array_equal(a[field], b[field], equal_nan=True), field
    def alarms(result):  # after the first period, which has no shaft speed yet in either run
        return [e for e in result.events if e.kind == "alarm" and e.t_s > 0.01]

    assert alarms(quiet) == [] and [e.cause.split(":")[0] for e in alarms(flood)] == ["foreign_frames"]
    (alarm,) = alarms(flood)
    assert alarm.action == "indicate" and 0.3 - 1e-9 <= alarm.t_s <= 0.302 + 1e-9


def test_read_cost_per_foreign_frame(tmp_path):
    """What a foreign frame costs the can backend's read(): periods with the rig's four sensor frames
    alone and with ten foreign frames besides, interleaved (so that the shared machine's load falls
    on both alike), on a python-can virtual bus in simulated time. Every foreign frame is counted as
    an unknown id, none spoils a rig reading, and the median difference per foreign frame stays
    under READ_COST_PER_FOREIGN_FRAME_S."""
    import time

    from drivers.can_daq import CanDaq
    from drivers.daq import Status

    clock = [0.0]
    channel = f"flood-cost-{id(tmp_path)}"
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    daq = CanDaq("virtual", channel, period_s=PERIOD_S, clock=lambda: clock[0], preserve_timestamps=True)
    assert daq.configure() is Status.SUCCESS, daq.reason
    node = FrameCodec(receives=())
    sensors = [("RigActuator1", {"Actuator1CapPressure": 1e6, "Actuator1RodPressure": 1e6, "ActuatorStroke": 0.05}),
               ("RigActuator2", {"Actuator2CapPressure": 1e6, "Actuator2RodPressure": 1e6})]
    foreign = [can.Message(arbitration_id=0x300 + k, data=bytes(8), is_extended_id=False)
               for k in range(FLOOD_FRAMES_PER_PERIOD)]
    cost = {True: [], False: []}
    try:
        for k in range(2000):
            clock[0] = k * PERIOD_S
            flooded = k % 2 == 1
            for name, values in sensors:
                tx.send(node.encode(name, values, timestamp=clock[0]))
            if flooded:
                for msg in foreign:
                    msg.timestamp = clock[0]
                    tx.send(msg)
            t0 = time.perf_counter_ns()
            m = daq.read(clock[0], PERIOD_S)
            cost[flooded].append(time.perf_counter_ns() - t0)
            assert m.values[0] == pytest.approx(1e6, rel=1e-3)
    finally:
        daq.close()
        tx.shutdown()
    assert daq.codec.errors["unknown_id"] == 1000 * FLOOD_FRAMES_PER_PERIOD
    assert daq.codec.errors["bad_checksum"] == daq.codec.errors["counter_stale"] == daq.codec.errors["counter_jump"] == 0
    per_frame_s = (np.median(cost[True]) - np.median(cost[False])) * 1e-9 / FLOOD_FRAMES_PER_PERIOD
    print(f"read(): {np.median(cost[False]) / 1e3:.1f} µs quiet, {np.median(cost[True]) / 1e3:.1f} µs with "
          f"{FLOOD_FRAMES_PER_PERIOD} foreign frames: {per_frame_s * 1e6:.2f} µs per foreign frame")
    assert per_frame_s < READ_COST_PER_FOREIGN_FRAME_S


def test_a_frame_fault_on_the_sim_backend_is_refused(tmp_path):
    with pytest.raises(ValueError, match="bad_checksum:actuator_stroke_m: works on frames") as info:
        execute(load_campaign(FAULTS), backend="sim", out=tmp_path / "logs", logs=False,
                faults=[parse_fault("bad_checksum:actuator_stroke_m@0.1")])
    assert "\n" not in str(info.value) and not (tmp_path / "logs").exists()
