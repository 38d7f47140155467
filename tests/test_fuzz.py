"""Bad input, generated: the campaign, rig-config and parameter loaders, fault specs, and the frame
decoder give a valid object or one clear error line — never a traceback, never a hang (each example
has a deadline)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.calibration import SIM_RIG, load_rig_config
from drivers.codec import FrameCodec, MeasurementDecoder, load_database
from drivers.daq import ERROR_KINDS
from drivers.faults import FaultError, parse_fault
from plant.parameters import DEFAULT_PARAMETER_FILE, ParameterError, load_prototype
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, CampaignError, load_campaign

FUZZ = settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])

_literal = st.one_of(
    st.integers(-10**20, 10**20).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(lambda v: {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(str(v), repr(v))),
    st.sampled_from(["true", "false", '""', '"x"', "[]", "{}", "[1, 2]", '{ a = 1 }', "1979-05-27", '"\\u0000"',
                     "0x1F", "1e400", "-0.0", '"sim"', '"drop"', '"actuator_stroke_m"']),
    st.text(max_size=12).map(lambda t: '"' + t.replace("\\", "\\\\").replace('"', '\\"') + '"'),
    st.text(max_size=12),  # not TOML at all
)


@st.composite
def mutated(draw, text: str):
    """The file with some `key = value` lines given other values, some lines dropped or repeated,
    and now and then an extra line or table."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        k = draw(st.integers(0, len(lines) - 1))
        what = draw(st.sampled_from(["value", "drop", "repeat", "insert"]))
        line = lines[k]
        if what == "value" and "=" in line and not line.lstrip().startswith("#"):
            key = line.split("=", 1)[0]
            lines[k] = f"{key}= {draw(_literal)}"
        elif what == "drop":
            del lines[k]
        elif what == "repeat":
            lines.insert(k, line)
        else:
            lines.insert(k, draw(st.sampled_from(["[step.fault]", "[[step]]", "[safety]", "[[safety.alarm]]",
                                                  "[step.criteria]", "[campaign]", "kind = \"nan\"", "x = 1"])))
        if not lines:
            lines = [""]
    return "\n".join(lines) + "\n"


def _one_line(exc: Exception) -> None:
    text = str(exc)
    assert text and "\n" not in text and "Traceback" not in text, repr(text)


def _load_text(loader, suffix: str, text: str):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"fuzz{suffix}"
        path.write_text(text, encoding="utf-8")
        return loader(path)


@FUZZ
@given(mutated(Path(DEFAULT_CAMPAIGN).read_text()))
def test_campaign_loader_gives_a_campaign_or_one_line(text):
    try:
        campaign = _load_text(load_campaign, ".toml", text)
    except CampaignError as exc:
        _one_line(exc)
    else:
        assert campaign.steps and campaign.period_s > 0


@FUZZ
@given(st.binary(max_size=300))
def test_campaign_loader_on_any_bytes(data):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "fuzz.toml"
        path.write_bytes(data)
        try:
            load_campaign(path)
        except CampaignError as exc:
            _one_line(exc)


@FUZZ
@given(mutated(Path(SIM_RIG).read_text()))
def test_rig_config_loader_gives_a_config_or_one_line(text):
    try:
        _load_text(load_rig_config, ".toml", text)
    except ParameterError as exc:
        _one_line(exc)


@settings(max_examples=40, deadline=5000, suppress_health_check=[HealthCheck.too_slow])
@given(mutated(Path(DEFAULT_PARAMETER_FILE).read_text()))
def test_parameter_loader_gives_parameters_or_one_line(text):
    try:
        _load_text(load_prototype, ".toml", text)
    except ParameterError as exc:
        _one_line(exc)


@FUZZ
@given(st.one_of(st.text(max_size=60),
                 st.builds(lambda k, c, a, b, o: f"{k}{c}{a}{b}{o}",
                           st.sampled_from(["drop", "delay", "freeze", "nan", "flood", "stop_rig", "out_of_range", "x"]),
                           st.sampled_from(["", ":actuator_stroke_m", ":cylinder_pa", ":", ":nope"]),
                           st.sampled_from(["", "@0", "@1.5", "@-1", "@nan", "@inf", "@x"]),
                           st.sampled_from(["", "+0.2", "+0", "+inf", "+-1", "+"]),
                           st.sampled_from(["", ",delay_s=0.1", ",every_s=0.1", ",value=nan", ",rate_hz=1e9", ",x=1", ",,"]))))
def test_fault_spec_gives_a_fault_or_one_line(text):
    try:
        fault = parse_fault(text)
    except FaultError as exc:
        _one_line(exc)
    else:
        assert fault.duration_s > 0


_DB = load_database()
_IDS = [m.frame_id for m in _DB.messages]


@st.composite
def frames(draw):
    """Any frame a bus could carry: the DBC's ids (with any payload) or others, standard or extended,
    any length, error and remote frames (a good frame with bits flipped: the single-bit-flip test)."""
    if draw(st.booleans()):
        frame_id = draw(st.sampled_from(_IDS))
        data = bytearray(draw(st.binary(min_size=0, max_size=8)))
        extended = False
    else:
        extended = draw(st.booleans())
        frame_id = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
        data = bytearray(draw(st.binary(max_size=8)))
    return can.Message(arbitration_id=frame_id, is_extended_id=extended, data=bytes(data),
                       dlc=len(data) if draw(st.booleans()) else draw(st.integers(0, 15)),
                       is_error_frame=draw(st.booleans()) and draw(st.booleans()),
                       is_remote_frame=draw(st.booleans()) and draw(st.booleans()) and draw(st.booleans()),
                       timestamp=draw(st.floats(-1e9, 1e10, allow_nan=False)), check=False)


@FUZZ
@given(st.lists(frames(), min_size=1, max_size=30))
def test_frame_decoder_takes_any_frame_without_raising(msgs):
    """Every frame is either decoded or counted under one kind; the measurement stays usable."""
    decoder = MeasurementDecoder()
    decoder.begin_read()
    for msg in msgs:
        before = sum(decoder.codec.errors.values())
        decoded = decoder.codec.decode(msg)
        after = sum(decoder.codec.errors.values())
        if decoded is None:
            assert after - before <= 1
        else:
            name, values = decoded
            assert isinstance(name, str) and isinstance(values, dict)
        decoder.apply(msg)
    m = decoder.end_read(now_s=1e10)
    assert set(m.errors) == set(ERROR_KINDS) and len(m.values) == len(m.age_s)


@FUZZ
@given(st.integers(0, 7), st.integers(0, 255))
def test_any_single_bit_flip_in_a_good_frame_is_caught(byte, mask):
    """The CRC-8 catches every error of up to 8 bits in one byte: a flipped rig frame never passes."""
    node, app = FrameCodec(receives=()), FrameCodec(receives=("RigActuator1",))
    good = node.encode("RigActuator1", {"Actuator1CapPressure": 2e6, "Actuator1RodPressure": 1e6, "ActuatorStroke": 0.05})
    assert app.decode(good) is not None
    if mask == 0:
        return
    data = bytearray(good.data)
    data[byte] ^= mask
    bad = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=bytes(data))
    assert FrameCodec(receives=("RigActuator1",)).decode(bad) is None


def test_no_config_value_is_executed_or_unpickled():
    """Config files are read with tomllib and checked field by field: no module of the software
    evaluates text or unpickles a file (the logger process's pipe carries the application's own
    sample arrays, never file contents)."""
    import re

    root = Path(__file__).resolve().parent.parent
    pattern = re.compile(r"\b(eval|exec)\(|pickle\.loads?\(|marshal\.loads?\(|yaml\.load\(|shelve\.open\(")
    hits = [f"{p.relative_to(root)}:{n}" for folder in ("plant", "drivers", "vdlm_hil") for p in (root / folder).glob("*.py")
            for n, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert hits == []


def test_listeners_bind_loopback_unless_told_otherwise():
    """The rig node's socketcand server listens on 127.0.0.1 by default, and so does rigs/sim.toml."""
    from drivers.socketcand_server import SocketcandServerBus

    bus = SocketcandServerBus("can0", port=0)
    try:
        assert bus.address[0] == "127.0.0.1"
    finally:
        bus.shutdown()
    assert load_rig_config(SIM_RIG).bus_options["host"] == "127.0.0.1"
