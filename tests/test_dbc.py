"""The rig's DBC: its conversions are the sensors' nominal calibration, its cycle times and
bookkeeping signals are as the issue asks, and every message survives encode → virtual bus → decode."""

import itertools

import can
import pytest

from drivers.codec import SENSOR_FRAMES, SENSOR_SIGNALS, FrameCodec, checksum, crc8_sae_j1850, load_database
from plant.sensors import SensorSpecs

# DBC signal → (analogue channel of plant.sensors, or the encoder)
SPEC_OF_SIGNAL = {
    "Actuator1CapPressure": "actuator1_cap", "Actuator1RodPressure": "actuator1_rod",
    "Actuator2CapPressure": "actuator2_cap", "Actuator2RodPressure": "actuator2_rod",
    "CylinderPressure": "cylinder_pressure", "ActuatorStroke": "actuator_stroke", "PistonTravel": "piston_travel",
}


@pytest.fixture(scope="module")
def db():
    return load_database()


@pytest.fixture(scope="module")
def specs(proto):
    return SensorSpecs.from_parameters(proto.sensors)


def _signal(db, name):
    return next(s for m in db.messages for s in m.signals if s.name == name)


def test_sensor_signals_carry_counts_with_the_nominal_calibration(db, specs):
    """Factor, offset and range of each raw signal are the sensor's count scale, count-0 value and
    output limits exactly (the DBC's text round-trips the floats), so cantools' conversion gives SI."""
    for signal_name, spec_name in SPEC_OF_SIGNAL.items():
        s, spec = _signal(db, signal_name), specs.analog[spec_name]
        assert s.scale == spec.scale_si_per_count, signal_name
        assert s.offset == spec.offset_si, signal_name
        assert s.unit == ("m" if signal_name in ("ActuatorStroke", "PistonTravel") else "Pa")
        assert s.minimum == pytest.approx(spec.to_si(spec.count_min), abs=1e-9 * spec.span_si)
        assert s.maximum == pytest.approx(spec.to_si(spec.count_max), abs=1e-9 * spec.span_si)
        raw_max = 2 ** (s.length - s.is_signed) - 1
        assert (spec.count_max <= raw_max) and (spec.count_min >= (-raw_max - 1 if s.is_signed else 0)), signal_name
    angle = _signal(db, "ShaftAngle")
    assert angle.scale == specs.encoder.rad_per_count and angle.offset == 0 and angle.unit == "rad"
    assert _signal(db, "ShaftSpeed").choices == {-32768: "NotAvailable"}
    assert set(SENSOR_SIGNALS) == set(SPEC_OF_SIGNAL) | {"ShaftAngle", "ShaftSpeed"}


def test_cycle_times_counters_and_checksums(db):
    cycle_ms = {m.name: m.cycle_time for m in db.messages}
    assert {name: cycle_ms[name] for name in (*SENSOR_FRAMES, "HilValveCommand")} == dict.fromkeys(
        (*SENSOR_FRAMES, "HilValveCommand"), 1)
    assert cycle_ms["RigHeartbeat"] == cycle_ms["HilHeartbeat"] == cycle_ms["HilOperatingPoint"] == 100
    for m in db.messages:
        assert m.cycle_time, f"{m.name} is periodic"
        assert [s.name for s in m.signals][-2:] == ["Counter", "Checksum"], m.name
        assert m.length <= 8 and not m.is_extended_frame, m.name
    assert {m.senders[0] for m in db.messages} == {"RIG", "HIL"}


def test_crc_check_value_and_the_id_is_covered():
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogued check value of CRC-8/SAE-J1850
    assert checksum(0x101, bytes(8)) != checksum(0x102, bytes(8))


def test_crc_agrees_with_an_independent_implementation(db):
    """The codec's table-driven CRC-8 SAE J1850 against crccheck's (installed with cantools): on
    random data of every length, on id + payload as `checksum` defines it, and on the checksum byte
    of every encoded frame (computed with that byte zero)."""
    import random

    from crccheck.crc import Crc8SaeJ1850

    rng = random.Random(17)
    for n in range(0, 65):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc8_sae_j1850(data) == Crc8SaeJ1850.calc(data), data.hex()
        frame_id = rng.randrange(0x800)
        assert checksum(frame_id, data) == Crc8SaeJ1850.calc(frame_id.to_bytes(2, "little") + data), (hex(frame_id), data.hex())
    codec = FrameCodec(receives=())
    for message in db.messages:
        msg = codec.encode(message.name, _mid_values(message))
        k = message.get_signal_by_name("Checksum").start // 8
        zeroed = bytearray(msg.data)
        zeroed[k] = 0
        assert msg.data[k] == Crc8SaeJ1850.calc(message.frame_id.to_bytes(2, "little") + bytes(zeroed)), message.name


def _mid_values(message):
    """A physical value of every signal, mid-range and off the raw grid's ends."""
    values = {}
    for s in message.signals:
        if s.name in ("Counter", "Checksum"):
            continue
        low, high = s.minimum, s.maximum
        values[s.name] = low + 0.37 * (high - low)
    return values


def test_every_message_round_trips_over_the_virtual_bus(db):
    """Encode → python-can virtual bus → decode for every message, three frames each so the
    counters roll; values come back within half a raw step, no frame is rejected."""
    tx_codec = FrameCodec(receives=())
    rx_codec = FrameCodec(receives=tuple(m.name for m in db.messages))
    with can.Bus(interface="virtual", channel="test_dbc_round_trip") as tx, \
            can.Bus(interface="virtual", channel="test_dbc_round_trip") as rx:
        for message, k in itertools.product(db.messages, range(3)):
            values = _mid_values(message)
            tx.send(tx_codec.encode(message.name, values))
            received = rx.recv(timeout=1.0)
            assert received is not None, message.name
            name, decoded = rx_codec.decode(received)
            assert name == message.name
            assert decoded["Counter"] == k
            for s in message.signals:
                if s.name in values:
                    got = getattr(decoded[s.name], "value", decoded[s.name])  # a state decodes to its named value
                    assert got == pytest.approx(values[s.name], abs=abs(s.scale) / 2 + 1e-12), s.name
    assert all(v == 0 for v in rx_codec.errors.values()), rx_codec.errors


def test_decoded_readings_equal_the_nominal_calibration(proto):
    """Raw counts of real rig readings, packed by cantools and decoded, give exactly what
    `SensorSpecs.to_si` gives (the sim backend's values): the same floats, not merely close."""
    from plant.rig import Rig

    rig = Rig(proto, seed=3)
    codec, rx = FrameCodec(receives=()), FrameCodec(receives=SENSOR_FRAMES)
    for _ in range(5):
        rig.step(0.2, 1e-3)
    r = rig.sensors()
    si = rig.suite.to_si(r)
    frames = {
        "RigActuator1": {"Actuator1CapPressure": r.actuator1_cap_counts, "Actuator1RodPressure": r.actuator1_rod_counts,
                         "ActuatorStroke": r.actuator_stroke_counts},
        "RigActuator2": {"Actuator2CapPressure": r.actuator2_cap_counts, "Actuator2RodPressure": r.actuator2_rod_counts},
        "RigMotorCylinder": {"CylinderPressure": r.cylinder_pressure_counts, "PistonTravel": r.piston_travel_counts},
        "RigShaft": {"ShaftAngle": r.shaft_counts, "ShaftSpeed": 0},
    }
    decoded = {}
    for name, counts in frames.items():
        decoded.update(rx.decode(codec.encode(name, counts, scaling=False))[1])
    for signal, channel in SENSOR_SIGNALS.items():
        if signal != "ShaftSpeed":
            assert decoded[signal] == getattr(si, channel), signal
