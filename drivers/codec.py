"""The rig's wire format (drivers/vdlm_rig.dbc) through cantools: frames out with their rolling
counter and checksum, frames in checked and counted by kind, sensor frames into a `Measurement`.

The DBC is the one source of truth: every payload is packed and unpacked by cantools. The checksum
(the DBC's comment says which) is computed over the bytes cantools packed with the Checksum
signal at 0 and written into its byte (a whole byte, scale 1: the same bytes as packing it again).

A received frame is rejected, and counted under its kind (`drivers.daq.ERROR_KINDS`), when it is an
error frame, has an id the DBC does not know (`unknown_id`), a length other than the DBC's
(`wrong_dlc`), a payload cantools cannot decode (`decode_error`), a checksum that does not match
(`bad_checksum`) or the same counter as the frame before (`counter_stale`: a repeated or stuck
frame). A counter that skips (`counter_jump`: frames were lost) is counted and the frame kept; a
signal outside its DBC range (`out_of_range`, half a raw step of slack) is counted and dropped, the
frame's other signals kept. Frames the DBC knows but this node does not consume are ignored. The
application's decoder drops a frame stamped inf or NaN (`bad_timestamp`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import numpy as np

from drivers.daq import CHANNEL_INDEX, CHANNELS, ERROR_KINDS, Measurement

DBC_PATH = Path(__file__).with_name("vdlm_rig.dbc")

SENSOR_SIGNALS = {
    "Actuator1CapPressure": "actuator1_cap_pa",
    "Actuator1RodPressure": "actuator1_rod_pa",
    "Actuator2CapPressure": "actuator2_cap_pa",
    "Actuator2RodPressure": "actuator2_rod_pa",
    "CylinderPressure": "cylinder_pa",
    "ActuatorStroke": "actuator_stroke_m",
    "PistonTravel": "piston_travel_m",
    "ShaftAngle": "shaft_angle_rad",
    "ShaftSpeed": "shaft_speed_rad_s",
}
"""DBC sensor signal → measured channel (`drivers.daq.CHANNELS`)."""
SENSOR_FRAMES = ("RigActuator1", "RigActuator2", "RigMotorCylinder", "RigShaft")
"""The rig's 1 kHz sensor frames."""
RIG_STATES = {"Starting": 0, "Running": 1, "SafeValve": 2, "Stopping": 3}
HIL_STATES = {"Starting": 0, "Running": 1, "Stopping": 2}
HEARTBEAT_TIMEOUT_S = 0.35
"""The rig is not alive when its heartbeat (every 100 ms) has not come for this long."""
_BOOKKEEPING = ("Counter", "Checksum")


@functools.cache
def load_database(path: str | Path = DBC_PATH) -> cantools.database.can.Database:
    """The DBC, parsed once per path."""
    return cantools.database.load_file(str(path))


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8 = _crc8_table()


def _crc8_update(crc: int, data) -> int:
    table = _CRC8
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def crc8_sae_j1850(data) -> int:
    """CRC-8 SAE J1850: polynomial 0x1D, initial value 0xFF, final XOR 0xFF (check value 0x4B)."""
    return _crc8_update(0xFF, data) ^ 0xFF


def _id_crc(frame_id: int) -> int:
    """The CRC register after the id's two bytes: where every frame of that id starts."""
    return _crc8_update(0xFF, (frame_id & 0xFF, (frame_id >> 8) & 0xFF))


def checksum(frame_id: int, payload: bytes | bytearray) -> int:
    """The frames' checksum: CRC-8 SAE J1850 over the id's two low bytes, little-endian, then the payload."""
    return _crc8_update(_id_crc(frame_id), payload) ^ 0xFF


@dataclass(frozen=True)
class _Frame:
    """What the codec needs of one DBC message, looked up once."""

    message: cantools.database.can.Message
    checksum_byte: int  # index of the Checksum signal's byte in the payload
    ranges: tuple[tuple[str, float, float], ...]  # (signal, low, high) with half a raw step of slack
    id_crc: int  # the CRC register after the frame id
    has_choices: bool  # some signal has named values (decoded as names)


def _frame(message) -> _Frame:
    names = [s.name for s in message.signals]
    if names[-2:] != list(_BOOKKEEPING):
        raise ValueError(f"{DBC_PATH.name}: {message.name}: the last two signals must be Counter, Checksum; got {names[-2:]}")
    crc = message.get_signal_by_name("Checksum")
    if crc.start % 8 or crc.length != 8 or crc.byte_order != "little_endian" or (crc.scale, crc.offset) != (1, 0):
        raise ValueError(f"{DBC_PATH.name}: {message.name}: Checksum must be one whole byte, scale 1, offset 0")
    ranges = tuple((s.name, s.minimum - abs(s.scale) / 2, s.maximum + abs(s.scale) / 2)
                   for s in message.signals if s.name not in _BOOKKEEPING and s.minimum is not None and s.maximum is not None)
    return _Frame(message, crc.start // 8, ranges, _id_crc(message.frame_id), any(s.choices for s in message.signals))


class FrameCodec:
    """One node's frames: `encode` what it sends (counter, checksum), `decode` what it receives.

    `receives` names the messages this node consumes; others the DBC knows are ignored.
    `errors` counts rejected traffic by kind.
    """

    def __init__(self, receives: tuple[str, ...], db: cantools.database.can.Database | None = None):
        self.db = db or load_database()
        self.errors = dict.fromkeys(ERROR_KINDS, 0)
        self._frames = {m.frame_id: _frame(m) for m in self.db.messages}
        self._by_name = {f.message.name: f for f in self._frames.values()}
        unknown = set(receives) - set(self._by_name)
        if unknown:
            raise ValueError(f"{DBC_PATH.name}: no message named {sorted(unknown)}")
        self.receives = frozenset(self._by_name[name].message.frame_id for name in receives)
        """Ids of the messages this node consumes."""
        self._tx_counter: dict[int, int] = {}
        self._rx_counter: dict[int, int] = {}

    def message(self, name: str) -> cantools.database.can.Message:
        return self._by_name[name].message

    def encode(self, name: str, signals: dict, timestamp: float = 0.0, scaling: bool = True) -> can.Message:
        """A frame of message `name` with the next rolling counter and its checksum; `signals` without
        Counter and Checksum, physical values (or raw ones with scaling=False)."""
        f = self._by_name[name]
        m = f.message
        counter = self._tx_counter.get(m.frame_id, 0)
        self._tx_counter[m.frame_id] = (counter + 1) & 0xF
        # strict: ranges checked; the Checksum's byte packed as 0, then the checksum written into it
        data = bytearray(m.encode({**signals, "Counter": counter, "Checksum": 0}, scaling=scaling))
        data[f.checksum_byte] = _crc8_update(f.id_crc, data) ^ 0xFF
        return can.Message(timestamp=timestamp, arbitration_id=m.frame_id, is_extended_id=False, data=data)

    def decode(self, msg: can.Message) -> tuple[str, dict] | None:
        """(message name, physical signal values) of a good frame this node consumes, else None.
        Rejections are counted (see the module docstring); never raises for what is on the bus."""
        if msg.is_error_frame:
            self.errors["error_frame"] += 1
            return None
        f = self._frames.get(msg.arbitration_id) if not msg.is_extended_id else None
        if f is None:
            self.errors["unknown_id"] += 1
            return None
        if msg.arbitration_id not in self.receives or msg.is_remote_frame:
            return None
        m = f.message
        data = msg.data
        if len(data) != m.length or msg.dlc != m.length:
            self.errors["wrong_dlc"] += 1
            return None
        try:
            values = m.decode(data, decode_choices=f.has_choices)
        except Exception:  # cantools raises several types for payloads it cannot unpack
            self.errors["decode_error"] += 1
            return None
        k = f.checksum_byte
        crc = _crc8_update(_crc8_update(f.id_crc, data[:k]), b"\x00")
        if values["Checksum"] != _crc8_update(crc, data[k + 1:]) ^ 0xFF:
            self.errors["bad_checksum"] += 1
            return None
        counter, last = values["Counter"], self._rx_counter.get(m.frame_id)
        self._rx_counter[m.frame_id] = counter
        if last is not None:
            if counter == last:
                self.errors["counter_stale"] += 1
                return None
            if counter != (last + 1) & 0xF:
                self.errors["counter_jump"] += 1
        for name, low, high in f.ranges:
            value = values[name]
            if isinstance(value, (int, float)) and not low <= value <= high:
                self.errors["out_of_range"] += 1
                del values[name]
        return m.name, values


class MeasurementDecoder:
    """The application's side of the rig's frames: sensor frames into one `Measurement`, filled in
    place, with the calibration of the rig config applied on top of the DBC's conversion, and the
    rig's heartbeat. Times are the frames' timestamps (the bus clock)."""

    def __init__(self, calibration=None, heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S):
        self.codec = FrameCodec(receives=(*SENSOR_FRAMES, "RigHeartbeat"))
        self.calibration = None if calibration is None or calibration.is_identity else calibration
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.measurement = Measurement()
        self.measurement.errors = self.codec.errors  # the codec's counters are the measurement's
        self.stamp_s = np.full(len(CHANNELS), -np.inf)  # bus time of each channel's last update
        self.rig_state: str | None = None
        self.rig_bad_frames = 0
        self._heartbeat_s = -math.inf
        self._newest_s = math.nan
        self._slots = {signal: CHANNEL_INDEX[channel] for signal, channel in SENSOR_SIGNALS.items()}

    def begin_read(self) -> None:
        """Start a `read()`: nothing is fresh until a frame updates it."""
        self.measurement.fresh[:] = False

    def apply(self, msg: can.Message) -> None:
        """Take one received frame; bad ones are only counted (a stamp of inf or NaN: `bad_timestamp`)."""
        if not math.isfinite(msg.timestamp):
            self.codec.errors["bad_timestamp"] += 1
            return
        decoded = self.codec.decode(msg)
        if decoded is None:
            return
        name, values = decoded
        t = msg.timestamp
        if name == "RigHeartbeat":
            self._heartbeat_s = max(self._heartbeat_s, t)
            state = values.get("RigState")
            self.rig_state = str(state) if state is not None else self.rig_state
            self.rig_bad_frames = values.get("RigBadFrames", self.rig_bad_frames)
            return
        if not t <= self._newest_s:
            self._newest_s = t
        m = self.measurement
        cal = self.calibration
        for signal, value in values.items():
            k = self._slots.get(signal)
            if k is None or not isinstance(value, (int, float)):
                continue  # counter, checksum, or NotAvailable
            m.values[k] = value if cal is None else cal.apply(k, value)
            self.stamp_s[k] = t
            m.fresh[k] = True

    def shift_clock(self, delta_s: float) -> None:
        """The frames' clock stepped by delta_s: the times already taken (each channel's, the newest
        sample's, the heartbeat's) onto the new clock, so that ages go on as they were."""
        self.stamp_s += delta_s
        self._heartbeat_s += delta_s
        self._newest_s += delta_s

    def end_read(self, now_s: float) -> Measurement:
        """Finish a `read()` at bus time now_s: the newest sample's time, ages and the heartbeat."""
        m = self.measurement
        m.t_s = self._newest_s
        np.subtract(now_s, self.stamp_s, out=m.age_s)
        m.rig_alive = now_s - self._heartbeat_s <= self.heartbeat_timeout_s
        return m
