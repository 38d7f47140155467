"""The `can` and `replay` backends in-process on python-can's `virtual` bus, with the rig node on
the other end ticked by hand (frames keep the node's timestamps, 1 ms apart)."""

import itertools
import math
import re
import time

import can
import numpy as np
import pytest

from drivers import open_daq
from drivers.calibration import RIGS_DIR, Calibration, NodeSettings, load_rig_config
from drivers.can_daq import CanDaq
from drivers.codec import FrameCodec, checksum
from drivers.daq import CHANNEL_INDEX, CHANNELS, ERROR_KINDS, BackendState, DaqError, Status
from drivers.replay import ReplayDaq
from drivers.rig_node import COUNT_FIELDS, RigNode
from plant.parameters import ParameterError
from plant.rig import Rig
from plant.sensors import Readings

_channels = itertools.count()
SPEED_STEP = 1e-3  # the DBC's ShaftSpeed resolution [rad/s]


@pytest.fixture
def channel():
    return f"test_can_daq_{next(_channels)}"


@pytest.fixture(scope="module")
def rig_factory(proto):
    from plant.kinematics import MotorKinematics

    kin = MotorKinematics(proto)
    return lambda seed=1: Rig(proto, seed=seed, kin=kin)


@pytest.fixture
def make_node():
    """A rig node on a virtual bus channel, the node's timestamps kept; shut down after the test."""
    buses = []

    def make(rig, channel, **settings):
        buses.append(can.Bus(interface="virtual", channel=channel, preserve_timestamps=True))
        return RigNode(buses[-1], rig, NodeSettings(**settings), keep_truth=True)

    yield make
    for bus in buses:
        bus.shutdown()


def _nominal(node):
    """The last period's readings in SI by the nominal calibration (what SimDaq gives)."""
    row = node._truth[-1]
    counts = dict(zip(COUNT_FIELDS, row[-len(COUNT_FIELDS) - 1:-1]))
    return node.rig.suite.to_si(Readings(t_s=0.0, **counts, shaft_window_s=row[-1]))


def test_measurement_equals_the_rig_readings(make_node, rig_factory, channel):
    """Every channel decodes to exactly the nominal SI value of the counts the rig read (the speed
    to the DBC's 1 mrad/s step), fresh each period; heartbeat seen; nothing rejected."""
    node = make_node(rig_factory(), channel)
    with CanDaq("virtual", channel) as daq:
        t0 = time.time()
        for k in range(40):
            node.tick(t0 + k * 1e-3)
            m = daq.read(0.0, 1e-3)
            si = _nominal(node)
            for name in CHANNELS[:-1]:
                assert m[name] == getattr(si, name), name
            assert m.t_s == t0 + k * 1e-3
            if k:
                assert m["shaft_speed_rad_s"] == pytest.approx(si.shaft_speed_rad_s, abs=SPEED_STEP / 2 + 1e-12)
            assert m.fresh.all() == bool(k)  # no speed before the window spans time
            assert m.rig_alive and daq.rig_state == "SafeValve"
        assert not any(m.errors.values()), m.errors
        assert np.all(m.age_s < 1.0)


def test_commands_and_operating_point_reach_the_rig(make_node, rig_factory, channel):
    node = make_node(rig_factory(), channel)
    with CanDaq("virtual", channel) as daq:
        daq.write(0.0, 1e-3, 0.5)
        daq.set_operating_point(96.0, 8e6)
        node.tick(time.time())
        assert node.valve_command == pytest.approx(0.5, abs=1 / 32767)
        assert node.state == "Running" and node.commands == 1
        assert abs(node.rig.omega) == pytest.approx(96.0 * 2 * math.pi / 60, abs=0.01 * 2 * math.pi / 60)
        assert node.operating_point == pytest.approx((96.0, 8e6))
        daq.write(0.0, 1e-3, 7.0)  # clipped to full opening
        node.tick(time.time())
        assert node.valve_command == 1.0
        with pytest.raises(ValueError, match="outside the DBC's range"):
            daq.set_operating_point(400.0, 8e6)
    assert not any(node.codec.errors.values()), node.codec.errors


def _raw_frame(name, counts, counter, corrupt=None):
    """A sensor frame built like a faulty DAQ would: cantools without range checks, our checksum."""
    codec = FrameCodec(receives=())
    m = codec.message(name)
    values = {**counts, "Counter": counter, "Checksum": 0}
    values["Checksum"] = checksum(m.frame_id, m.encode(values, scaling=False, strict=False))
    data = bytearray(m.encode(values, scaling=False, strict=False))
    if corrupt:
        corrupt(data)
    return can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)


GOOD = {"Actuator1CapPressure": 20000, "Actuator1RodPressure": 30000, "ActuatorStroke": 1000}
BAD_FRAMES = {
    "unknown_id": lambda: [can.Message(arbitration_id=0x333, data=bytes(8), is_extended_id=False)],
    "wrong_dlc": lambda: [can.Message(arbitration_id=0x101, data=_raw_frame("RigActuator1", GOOD, 0).data[:6],
                                      is_extended_id=False)],
    "bad_checksum": lambda: [_raw_frame("RigActuator1", GOOD, 0, corrupt=lambda d: d.__setitem__(0, d[0] ^ 1))],
    "counter_stale": lambda: [_raw_frame("RigActuator1", GOOD, 0)] * 2,
    "counter_jump": lambda: [_raw_frame("RigActuator1", GOOD, 0), _raw_frame("RigActuator1", GOOD, 5)],
    "out_of_range": lambda: [_raw_frame("RigActuator1", {**GOOD, "ActuatorStroke": 5000}, 0)],
    "error_frame": lambda: [can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=True)],
}


@pytest.mark.parametrize("kind", sorted(BAD_FRAMES))
def test_each_bad_frame_kind_is_counted_and_read_keeps_working(kind, channel):
    """Inject one kind of bad traffic; it is counted under its kind only, the frame's bad part is
    not applied, and a good frame after it is read as usual."""
    stroke = CHANNEL_INDEX["actuator_stroke_m"]
    with can.Bus(interface="virtual", channel=channel) as injector, CanDaq("virtual", channel) as daq:
        for msg in BAD_FRAMES[kind]():
            injector.send(msg)
        m = daq.read(0.0, 1e-3)
        assert m.errors[kind] == 1 and sum(m.errors.values()) == 1, m.errors
        if kind == "out_of_range":  # the frame's other signals are kept
            assert m.fresh[CHANNEL_INDEX["actuator1_cap_pa"]] and not m.fresh[stroke]
        elif kind not in ("counter_stale", "counter_jump"):
            assert not m.fresh.any()
        counter = 6 if kind == "counter_jump" else 1
        injector.send(_raw_frame("RigActuator1", {**GOOD, "ActuatorStroke": 1234}, counter))
        m = daq.read(0.0, 1e-3)
        assert m["actuator_stroke_m"] == pytest.approx(1234 * 2.5e-5, abs=1e-12) and m.fresh[stroke]
        assert sum(m.errors.values()) == 1, m.errors
        assert set(m.errors) == set(ERROR_KINDS)


def test_random_traffic_never_raises(channel):
    """2000 frames of random ids (mostly the rig's), lengths and bytes: read() only counts."""
    rng = np.random.default_rng(5)
    ids = [0x101, 0x102, 0x103, 0x104, 0x701, 0x7FF, 0x000]
    with can.Bus(interface="virtual", channel=channel) as injector, CanDaq("virtual", channel) as daq:
        for _ in range(2000):
            n = int(rng.integers(0, 9))
            injector.send(can.Message(arbitration_id=int(rng.choice(ids)), data=rng.integers(0, 256, n).tobytes(),
                                      is_extended_id=False))
        m = daq.read(0.0, 1e-3)
        assert sum(m.errors.values()) > 1950  # nearly all rejected: 1 in 256 passes the checksum by chance
        assert m.errors["unknown_id"] > 0 and m.errors["wrong_dlc"] > 0 and m.errors["bad_checksum"] > 0


def test_an_empty_bus_reads_no_rig():
    with CanDaq("virtual", "test_can_daq_empty") as daq:
        m = daq.read(0.0, 1e-3)
        assert math.isnan(m.t_s) and np.all(np.isinf(m.age_s)) and not m.fresh.any() and not m.rig_alive
        assert daq.rig_state is None


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_recorded_trace_replays_to_the_same_measurements(make_node, rig_factory, channel, tmp_path, suffix):
    """The live backend records the trace with python-can's writer; the replay backend, one
    period per read(), gives the same values, freshness and errors period by period."""
    node = make_node(rig_factory(seed=2), channel)
    trace = tmp_path / f"run{suffix}"
    live = []
    with CanDaq("virtual", channel, trace_path=trace) as daq:
        t0 = time.time()
        for k in range(60):
            node.tick(t0 + k * 1e-3)
            live.append(daq.read(0.0, 1e-3).copy())
            daq.write(0.0, 1e-3, 0.1)  # sent frames are in the trace too; replay ignores them
    frames = list(can.LogReader(str(trace)))
    received = [f.arbitration_id for f in frames if f.is_rx]
    sent = [f.arbitration_id for f in frames if not f.is_rx]
    assert len(received) == 60 * 4 + 1  # sensor frames and the rig's first heartbeat
    assert sent.count(0x080) == 60 and sent.count(0x702) >= 2  # commands; heartbeats every 100 ms and at close
    with ReplayDaq(trace) as replay:
        for k, expected in enumerate(live):
            m = replay.read(0.0, 1e-3)
            np.testing.assert_array_equal(m.values, expected.values, err_msg=f"period {k}")
            np.testing.assert_array_equal(m.fresh, expected.fresh, err_msg=f"period {k}")
            assert m.errors == expected.errors and m.rig_alive
            assert m.t_s - replay.start_s == pytest.approx(expected.t_s - t0, abs=1e-6)
        replay.read(0.0, 1e-3)
        assert replay.finished
    with ReplayDaq(trace) as replay:  # seek: straight to a time, the state there
        m = replay.seek(replay.start_s + 30.2e-3)
        np.testing.assert_array_equal(m.values, live[30].values)


def test_replay_of_a_missing_or_foreign_file_is_one_line(tmp_path):
    """Opening the file is the replay's configure: FAILURE with the line as its reason (DaqError from `with`)."""
    missing = ReplayDaq(tmp_path / "nothing.blf")
    assert missing.configure() is Status.FAILURE and missing.state is BackendState.UNCONFIGURED
    assert re.search(r"cannot replay .*nothing\.blf", missing.reason) and "\n" not in missing.reason
    (tmp_path / "x.unknownsuffix").write_text("")
    with pytest.raises(DaqError, match="cannot replay"):
        with ReplayDaq(tmp_path / "x.unknownsuffix"):
            pass


@pytest.mark.parametrize("interface, channel, options, said", [
    ("socketcan", "nosuchcan9", {}, None),  # here: no AF_CAN; with SocketCAN: no such device
    ("socketcand", "can0", {"host": "127.0.0.1", "port": 9}, "refused"),
    ("nosuchinterface", "x", {}, "Unknown interface"),
])
def test_a_bus_that_cannot_be_opened_is_one_line(interface, channel, options, said):
    """Opening the bus is the backend's configure: FAILURE, the backend still unconfigured, one line."""
    daq = CanDaq(interface, channel, **options)
    assert daq.configure() is Status.FAILURE and daq.state is BackendState.UNCONFIGURED
    text = daq.reason
    assert "\n" not in text and f"interface {interface!r}" in text and f"channel {channel!r}" in text
    assert len(text.split(": ", 1)[1]) > 5  # what the OS (or python-can) said
    if said:
        assert said in text


def _config(tmp_path, calibration):
    """A rig config file: nominal calibration except the channels given (their TOML lines)."""
    lines = ["[bus]", 'interface = "virtual"', 'channel = "unused"']
    for ch in CHANNELS:
        lines += [f"[calibration.{ch}]", 'certificate = "test"', *calibration.get(ch, ["offset = 0.0", "scale = 1.0"])]
    path = tmp_path / "rig.toml"
    path.write_text("\n".join(lines) + "\n")
    return load_rig_config(path)


def test_the_rig_configs_calibration_is_applied_on_top_of_the_dbc(make_node, rig_factory, channel, tmp_path):
    """A certificate's offset and gain (and a polynomial) act on the DBC's SI value, in the can
    backend and the sim backend alike; the identity leaves values untouched."""
    config = _config(tmp_path, {"actuator1_cap_pa": ["offset = 1000.0", "scale = 2.0"],
                                "piston_travel_m": ["coefficients = [1e-4, 1.0, 3.0]"]})
    assert config.calibration.coefficients[CHANNEL_INDEX["actuator1_cap_pa"]] == (1000.0, 2.0)
    node = make_node(rig_factory(), channel)
    with open_daq("can", interface="virtual", channel=channel, config=config) as daq:
        node.tick(time.time())
        m = daq.read(0.0, 1e-3)
        si = _nominal(node)
        assert m["actuator1_cap_pa"] == 1000.0 + 2.0 * si.actuator1_cap_pa
        x = si.piston_travel_m
        assert m["piston_travel_m"] == pytest.approx(1e-4 + x + 3.0 * x * x, rel=1e-15)
        assert m["actuator1_rod_pa"] == si.actuator1_rod_pa
    sim = open_daq("sim", rig=rig_factory(), config=config)
    sim.configure()
    ms = sim.read(0.0, 1e-3)
    raw = rig_factory().suite.to_si(rig_factory().sensors())  # the same seed reads the same
    assert ms["actuator1_cap_pa"] == 1000.0 + 2.0 * raw.actuator1_cap_pa
    assert ms["actuator1_rod_pa"] == raw.actuator1_rod_pa


@pytest.mark.parametrize("edit, said", [
    (("[bus]\n", "[bus]\n[bogus]\n"), "unknown section"),
    (('interface = "socketcand"', "interface = 3"), "[bus] interface: must be a non-empty string"),
    (("seed = 0  ", "seed = -1  "), "[node] seed: must be >= 0"),
    (("port = 29536", 'port = "x"'), "[bus] port: must be an integer in 1 ... 65535, got 'x'"),
    (("offset = 0.0   # nominal: the DBC's conversion is the datasheet's\nscale = 1.0    # nominal", "scale = 1.0"),
     "[calibration.actuator1_cap_pa]: needs offset and scale"),
    (("[calibration.shaft_speed_rad_s]", "[calibration.shaft_sped]"), "[calibration.shaft_sped]: unknown channel"),
])
def test_rig_config_errors_are_one_line(tmp_path, edit, said):
    text = open(load_rig_config().source).read()
    assert edit[0] in text
    path = tmp_path / "rig.toml"
    path.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ParameterError) as exc:
        load_rig_config(path)
    assert said in str(exc.value) and str(path) in str(exc.value) and "\n" not in str(exc.value)


def test_the_prototype_rig_config_loads():
    config = load_rig_config(RIGS_DIR / "prototype.toml")
    assert config.bus == {"interface": "socketcan", "channel": "can0", "bitrate": 1000000}
    assert config.calibration.is_identity and all(config.calibration.certificates)


def test_open_daq_names_its_backends():
    with pytest.raises(ValueError, match="unknown DAQ backend 'serial'"):
        open_daq("serial")
    with open_daq("sim") as sim:  # the rig built from the rig config at configure
        assert isinstance(sim.read(0.0, 1e-3).values, np.ndarray)
    assert Calibration().is_identity
