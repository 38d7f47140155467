"""The rig emulator node: safe valve state, bad command frames, and the node in another process
over the socketcand bus on 127.0.0.1, measured against the rig's truth."""

import signal
import socket
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from drivers import open_daq
from drivers.calibration import NodeSettings
from drivers.can_daq import CanDaq
from drivers.codec import FrameCodec
from drivers.daq import CHANNEL_INDEX
from drivers.rig_node import RigNode
from drivers.socketcand_server import SocketcandServerBus
from plant.rig import Rig
from plant.sensors import SensorSpecs
from vdlm_hil.run.rig_command import start_rig_process


@pytest.fixture(scope="module")
def rig(proto):
    return Rig(proto, seed=4)


def test_valve_goes_to_its_safe_command_when_commands_stop(rig):
    """Commands hold the valve; after command_timeout_s without one it is at the safe command and
    the heartbeat says SafeValve and the timeout is counted (not the start, before any command); the
    next command resumes. The application's clock is the ticks' own (`clock`), as the virtual
    backend's: on the wall clock, ticks that run faster than the times they are given send frames
    ahead of it, which the application holds back as out of step (seen under load: the SafeValve
    heartbeat held back)."""
    settings = NodeSettings(command_timeout_s=0.005, safe_valve_command=-0.05, heartbeat_period_s=1e-3)
    t = now_s = time.time()
    with can.Bus(interface="virtual", channel="test_rig_node_safe", preserve_timestamps=True) as bus, \
            CanDaq("virtual", "test_rig_node_safe", clock=lambda: now_s) as daq:
        node = RigNode(bus, rig, settings)

        def tick(at_s):
            nonlocal now_s
            now_s = at_s
            node.tick(at_s)

        tick(t)
        assert node.state == "SafeValve" and node.valve_command == -0.05  # none yet
        for k in range(1, 4):
            daq.write(0.0, 1e-3, 0.3)
            tick(t + k * 1e-3)
            assert node.state == "Running" and node.valve_command == pytest.approx(0.3, abs=1e-4)
        daq.read(0.0, 1e-3)
        assert daq.rig_state == "Running"
        for k in range(4, 9):  # 5 ms without a command: still within the timeout
            tick(t + k * 1e-3)
        assert node.valve_command == pytest.approx(0.3, abs=1e-4)
        assert node.command_timeouts == 0
        tick(t + 9.5e-3)
        assert node.state == "SafeValve" and node.valve_command == -0.05 and node.command_timeouts == 1
        daq.read(0.0, 1e-3)
        assert daq.rig_state == "SafeValve"
        daq.write(0.0, 1e-3, 0.1)
        tick(t + 10e-3)
        assert node.state == "Running" and node.valve_command == pytest.approx(0.1, abs=1e-4)


def test_a_stalled_node_stamps_the_ticks_it_catches_up_with_their_deadlines(proto):
    """`run` stalled 20 ms inside one tick: the delayed ticks go out in a burst, and every RigShaft
    frame is stamped with its tick's deadline, one period after the one before (within 1 µs, the
    float sum of the periods against the wall clock's resolution); its angle moved one period's
    worth of the rig's motion, not the stall's. Stamped at the moment they ran, the burst's frames
    shared one stamp over 20 periods of rig motion."""
    import threading

    node_rig = Rig(proto, seed=4)
    settings = NodeSettings()
    with can.Bus(interface="virtual", channel="test_rig_node_burst", preserve_timestamps=True) as bus, \
            can.Bus(interface="virtual", channel="test_rig_node_burst", preserve_timestamps=True) as listener:
        node = RigNode(bus, node_rig, settings)
        step, calls = node_rig.step, []

        def stalling_step(command, period_s):
            calls.append(None)
            if len(calls) == 30:
                time.sleep(0.02)
            step(command, period_s)

        node_rig.step = stalling_step
        node.run(threading.Event(), duration_s=0.08)
        shaft = node.codec.message("RigShaft").frame_id
        stamps = []
        while (msg := listener.recv(timeout=0.0)) is not None:
            if msg.arbitration_id == shaft:
                stamps.append(msg.timestamp)
    gaps = np.diff(stamps[1:])  # the first tick runs before the schedule starts
    assert node.late_periods >= 15 and node.schedule_resets == 0
    assert len(gaps) >= 70 and np.allclose(gaps, settings.period_s, rtol=0, atol=1e-6), gaps


def test_bad_command_frames_are_counted_by_the_node_and_reported(rig):
    codec = FrameCodec(receives=())
    with can.Bus(interface="virtual", channel="test_rig_node_bad") as bus, \
            can.Bus(interface="virtual", channel="test_rig_node_bad") as app, \
            CanDaq("virtual", "test_rig_node_bad") as daq:
        node = RigNode(bus, rig, NodeSettings())
        good = codec.encode("HilValveCommand", {"ValveCommand": 0.4})
        bad = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:3]) + b"\x00", is_extended_id=False)
        app.send(bad)
        app.send(can.Message(arbitration_id=0x555, data=b"\x01", is_extended_id=False))
        node.tick(time.time())
        assert node.codec.errors["bad_checksum"] == 1 and node.codec.errors["unknown_id"] == 1
        assert node.valve_command == 0.0 and node.commands == 0
        daq.read(0.0, 1e-3)
        assert daq.decoder.rig_bad_frames == 2


def test_socketcand_server_binds_loopback_by_default():
    bus = SocketcandServerBus(port=0)
    try:
        assert bus.address[0] == "127.0.0.1"
    finally:
        bus.shutdown()


def test_socketcand_server_is_a_bus():
    """A frame from one client reaches the server's node and the other client; the node's frame
    reaches both; a malformed command is counted and the connection goes on."""
    server = SocketcandServerBus(port=0)
    host, port = server.address
    a = can.Bus(interface="socketcand", channel="can0", host=host, port=port)
    b = can.Bus(interface="socketcand", channel="can0", host=host, port=port)
    try:
        time.sleep(0.2)  # past the server's guard after the handshake
        a.send(can.Message(arbitration_id=0x080, data=b"\x01\x02\x03\x04", is_extended_id=False))
        assert server.recv(2.0).data == b"\x01\x02\x03\x04"
        assert b.recv(2.0).arbitration_id == 0x080
        server.send(can.Message(arbitration_id=0x12345, data=b"\xff", is_extended_id=True, timestamp=123.25))
        for client in (a, b):
            msg = client.recv(2.0)
            assert (msg.arbitration_id, msg.is_extended_id, msg.data, msg.timestamp) == (0x12345, True, b"\xff", 123.25)
        with socket.create_connection((host, port)) as raw:
            assert raw.recv(64) == b"< hi >"
            raw.sendall(b"< open can9 >")
            assert raw.recv(64).startswith(b"< error")
            raw.sendall(b"< open can0 >")
            assert raw.recv(64) == b"< ok >"
            raw.sendall(b"< rawmode >")
            assert raw.recv(64) == b"< ok >"
            raw.sendall(b"< send 101 3 1 2 >< send 101 1 7 >")  # a DLC that does not match, then a good one
            assert server.recv(2.0).data == b"\x07"
            assert server.bad_commands == 1
    finally:
        a.shutdown()
        b.shutdown()
        server.shutdown()


def _truth_tolerances(proto):
    """± sensor accuracy per channel: the datasheet accuracy (the unit's errors, 5 sigma of noise
    and half a count stay within it by construction, plant/sensors.py); the encoder's accuracy plus
    half a count; the speed: one count plus twice the accuracy over the 20 ms window."""
    specs = SensorSpecs.from_parameters(proto.sensors)
    a = specs.analog
    enc = specs.encoder
    return {
        "actuator1_cap_pa": a["actuator1_cap"].accuracy_fs * a["actuator1_cap"].span_si,
        "actuator1_rod_pa": a["actuator1_rod"].accuracy_fs * a["actuator1_rod"].span_si,
        "cylinder_pa": a["cylinder_pressure"].accuracy_fs * a["cylinder_pressure"].span_si,
        "actuator_stroke_m": a["actuator_stroke"].accuracy_fs * a["actuator_stroke"].span_si,
        "piston_travel_m": a["piston_travel"].accuracy_fs * a["piston_travel"].span_si,
        "shaft_angle_rad": enc.accuracy_rad + enc.rad_per_count / 2,
        "shaft_speed_rad_s": (enc.rad_per_count + 2 * enc.accuracy_rad) / enc.speed_window_s,
    }


TRUTH_OF = {"actuator1_cap_pa": "actuator_cap_pa", "actuator1_rod_pa": "actuator_rod_pa", "cylinder_pa": "cylinder_pa",
            "actuator_stroke_m": "actuator_stroke_m", "piston_travel_m": "piston_travel_m",
            "shaft_angle_rad": "shaft_angle_rad", "shaft_speed_rad_s": "shaft_speed_rad_s"}


def test_application_and_rig_node_across_two_processes(proto, tmp_path):
    """`vdlm-hil rig` in a child process serving socketcand on 127.0.0.1; the `can` backend here
    runs a 1 kHz read/write loop for about a second. Each value read matches the rig's truth at the
    period its frame was stamped within the sensor's accuracy, and equals the nominal SI value of
    the counts the node sent; the valve commands reach the rig; SIGTERM stops the node cleanly."""
    truth_log = tmp_path / "truth.npz"
    samples = []
    with start_rig_process("--seed", "7", truth_log=truth_log) as node:
        assert node.host == "127.0.0.1"
        with open_daq("can", **node.daq_options) as daq:
            start = deadline = time.perf_counter()
            while len(samples) < 1000 and time.perf_counter() - start < 20:
                m = daq.read(0.0, 1e-3)
                if m.fresh.any():
                    samples.append((m.copy(), daq.decoder.stamp_s.copy()))
                daq.write(0.0, 1e-3, 0.02 if len(samples) < 500 else -0.02)
                deadline += 1e-3
                time.sleep(max(0.0, deadline - time.perf_counter()))
            assert daq.rig_state in ("Running", "SafeValve")  # SafeValve if this loop stalled for 20 ms
            assert not any(m.errors.values()), m.errors
            summary = node.stop()
            assert node.process.returncode == 0, summary
            assert "stopped after" in summary and "bad frames: none" in summary
            time.sleep(daq.decoder.heartbeat_timeout_s)
            m = daq.read(0.0, 1e-3)  # the node is gone: no exception, the rig is not alive, the ages grow
            assert not m.rig_alive and daq.rig_state == "Stopping" and m.age_s.min() >= 0.3
    assert len(samples) >= 900
    log = np.load(truth_log)
    stamps = log["t_bus_s"]
    tolerance = _truth_tolerances(proto)
    worst = dict.fromkeys(tolerance, 0.0)
    spec = SensorSpecs.from_parameters(proto.sensors)
    for m, stamp in samples:
        for channel, field in TRUTH_OF.items():
            k = CHANNEL_INDEX[channel]
            if not m.fresh[k]:
                continue
            i = int(np.searchsorted(stamps, stamp[k] - 5e-7))
            assert abs(stamps[i] - stamp[k]) < 1e-6, "every frame comes from a logged period"
            if channel == "shaft_speed_rad_s":
                if log["shaft_window_s"][i] < spec.encoder.speed_window_s - 1e-9:
                    continue  # the window is still filling
            worst[channel] = max(worst[channel], abs(m.values[k] - log[field][i]) / tolerance[channel])
            if channel == "actuator1_cap_pa":
                a = spec.analog["actuator1_cap"]
                assert m.values[k] == a.to_si(log["actuator1_cap_counts"][i])
    print("largest error / tolerance per channel:", {k: round(v, 3) for k, v in worst.items()})
    assert all(w <= 1.0 for w in worst.values()), worst
    assert all(w > 0.0 for w in worst.values()), worst  # every channel was compared
    commanded = log["valve_command"]
    assert np.any(np.isclose(commanded, 0.02, atol=1e-4)) and np.any(np.isclose(commanded, -0.02, atol=1e-4))


def test_the_node_stops_cleanly_on_sigint():
    """(SIGTERM: the two-process test above.) A plain python-can client sees the node's frames."""
    node = start_rig_process()
    with can.Bus(**node.daq_options) as bus:
        deadline = time.monotonic() + 5
        seen = set()
        while time.monotonic() < deadline and 0x701 not in seen:
            msg = bus.recv(timeout=0.5)
            if msg is not None:
                seen.add(msg.arbitration_id)
        assert {0x101, 0x102, 0x103, 0x104, 0x701} <= seen
        node.process.send_signal(signal.SIGINT)
        out, _ = node.process.communicate(timeout=10)
    assert node.process.returncode == 0 and "stopped after" in out


def test_rig_command_reports_a_bus_it_cannot_open():
    result = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "rig", "--interface", "nosuchinterface",
                             "--channel", "nowhere", "--duration-s", "1"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "'nosuchinterface'" in lines[0] and "'nowhere'" in lines[0], result.stderr


def test_two_servers_cannot_share_a_port():
    first = SocketcandServerBus(port=0)
    try:
        with pytest.raises(OSError):
            SocketcandServerBus(port=first.address[1])
    finally:
        first.shutdown()


def test_rig_command_whose_reader_has_gone_stops_cleanly(tmp_path):
    """The node's reader closes its end of stdout (a harness that read the first line): the closing line
    finds no reader, which is no crash (exit 0, no crash file), where it was a BrokenPipeError."""
    proc = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "rig", "--duration-s", "1"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("vdlm-hil rig:")
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert not list(tmp_path.glob("crash-*")) and "BrokenPipe" not in err


def _node_truth(tmp_path, name: str, *extra: str) -> dict:
    """1.2 s of `vdlm-hil rig` in its own process with no application (the valve at its safe
    command, 0), its truth log read back."""
    path = tmp_path / f"{name}.npz"
    with start_rig_process("--duration-s", "1.2", "--no-rt", *extra, truth_log=path) as node:
        node.process.wait(timeout=60)
    assert node.process.returncode == 0, node.stop()
    return dict(np.load(path))


@pytest.mark.slow
def test_the_node_applies_plant_faults_in_its_own_process(tmp_path):
    """`vdlm-hil rig --fault` puts a plant fault on its rig (times from the node's start): a valve
    null shifted by 2 % of full command from 0.5 s moves the DAM under the safe command as a 2 %
    command would (the stroke goes out, where a healthy node's stays), and a leak across the pistons
    from 0.5 s bleeds the cap-rod pressure difference; before 0.5 s each run is the healthy one,
    period for period (same seed)."""
    healthy = _node_truth(tmp_path, "healthy")
    null = _node_truth(tmp_path, "null", "--fault", "valve_null@0.5,value=0.02")
    leak = _node_truth(tmp_path, "leak", "--fault", "leak@0.5,value=1e-10")
    n = min(len(healthy["t_rig_s"]), len(null["t_rig_s"]), len(leak["t_rig_s"]))
    before = healthy["t_rig_s"][:n] < 0.4  # the node's ticks before its fault (0.5 s of wall time from its start)
    for run in (null, leak):
        assert np.array_equal(run["actuator_stroke_m"][:n][before], healthy["actuator_stroke_m"][:n][before])
    moved_m = null["actuator_stroke_m"][n - 1] - healthy["actuator_stroke_m"][n - 1]
    assert moved_m > 1e-4, moved_m  # out by more than the Hall's 25 µm steps four times over
    gap = lambda run: run["actuator_cap_pa"][n - 1] - run["actuator_rod_pa"][n - 1]  # noqa: E731
    assert abs(gap(leak)) < 0.5 * abs(gap(healthy)), (gap(leak), gap(healthy))
