"""Fault injection between the bus and the application, and in the rig node.

A `Fault` is one kind of trouble on one channel over a time window (optionally repeating):

    drop          the frames carrying the channel are not delivered
    delay         they are delivered `delay_s` late (stamped on delivery, as a receiving interface would)
    bad_checksum  their checksum byte is inverted
    wrong_dlc     they lose their last byte (DLC one short)
    freeze        the channel keeps the value it had when the fault began (counter and checksum stay good)
    out_of_range  the channel reads `value`, by default the end of its range (a transducer saturated,
                  a broken wire: full scale)
    nan           the channel reads NaN (value layer only: a CAN signal cannot carry NaN)
    flood         foreign ids (not in the DBC) at `rate_hz`, 10 kHz by default: ten times the 1 kHz
                  sensor rate (already more than a 1 Mbit/s bus carries beside the rig's own frames)
    stop_rig      the rig node stops: no frames at all, no heartbeat
    offset        the channel reads `value` (SI units) more than the sensor gives (a transducer's zero moved)
    drift         the channel reads `value` per second of the fault's age more (a zero that wanders)
    gain          the channel reads `value` times what the sensor gives (a transducer's span off: 0.93 reads 7 % low;
                  gauge pressures scale about the atmosphere, as a transducer's span does)
    leak          plant: internal leakage across the actuator pistons, cap ↔ rod, `value` in m³/(s·Pa)
    stick         plant: the DAM's friction (O-rings and pins) multiplied by `value`
    valve_null    plant: the servo valve's null shifted by `value` of full command (-1 … 1)

Sensor faults inside the ranges (offset, drift, gain) stay within every limit alarm on purpose: the
residuals of the twin (`vdlm_hil.twin`) are what see them. Plant faults change the simulated rig
itself (`plant.rig.Rig.set_plant_faults`): where the rig runs (`sim`, the `virtual` node, the rig node
process) applies them; a backend on a real rig refuses them.

Two layers apply them. `FaultyBus`, a python-can bus (a `can.BusABC`) around another, works on
frames (drop, delay, bad_checksum, wrong_dlc, freeze, out_of_range, flood): on what the rig node sends
(`side="send"`, the node's own faults) or on what the application receives (`side="recv"`, in front
of `CanDaq` on a real bus). `FaultyDaq`, a `DaqBackend` around another, works on the `Measurement`
(freeze, out_of_range, nan, drop, stop_rig), so the in-process `sim` backend has them too.
`with_faults(backend, faults, on_event)` gives each fault to the layer that applies it: the kinds the
backend declares (`DaqBackend.fault_kinds`: frame faults on a bus backend, `stop_rig` in the virtual
rig node) to the backend itself, the rest to a `FaultyDaq` around it; a kind neither can apply is
refused with one line. Each fault's start and end are reported through `on_event(t_s, fault,
started)`, for the run's event log; times are those passed to `read` (the loop's), or on the clock a
`FaultyBus` is given.

A fault is written on the command line as `KIND[:CHANNEL][@START_S[+DURATION_S]][,key=value...]`
(keys: delay_s, value, rate_hz, every_s), e.g. `drop:actuator_stroke_m@0.5+0.2`, `flood@0+0.5,every_s=1`.
Nothing in a fault spec is evaluated: numbers are parsed as floats, names checked against fixed lists.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, fields, replace
from enum import StrEnum
from pathlib import Path

import can

from drivers.calibration import ATMOSPHERE_PA
from drivers.codec import HEARTBEAT_TIMEOUT_S, SENSOR_SIGNALS, checksum, load_database
from drivers.daq import CHANNEL_INDEX, CHANNELS, DaqBackend, Measurement, Readiness
from plant.errors import UserError


class FaultKind(StrEnum):
    """The kinds of fault (module docstring); the values are the names in fault specs and campaign files."""

    DROP = "drop"
    DELAY = "delay"
    BAD_CHECKSUM = "bad_checksum"
    WRONG_DLC = "wrong_dlc"
    FREEZE = "freeze"
    OUT_OF_RANGE = "out_of_range"
    NAN = "nan"
    FLOOD = "flood"
    STOP_RIG = "stop_rig"
    OFFSET = "offset"
    DRIFT = "drift"
    GAIN = "gain"
    LEAK = "leak"
    STICK = "stick"
    VALVE_NULL = "valve_null"


K = FaultKind
KINDS = tuple(FaultKind)
FRAME_KINDS = frozenset((K.DROP, K.DELAY, K.BAD_CHECKSUM, K.WRONG_DLC, K.FREEZE, K.OUT_OF_RANGE, K.FLOOD))
"""Kinds `FaultyBus` applies to frames."""
SENSOR_KINDS = frozenset((K.OFFSET, K.DRIFT, K.GAIN))
"""Sensor faults inside the ranges: a changed reading, `value` required."""
VALUE_KINDS = frozenset((K.FREEZE, K.OUT_OF_RANGE, K.NAN, K.DROP, K.STOP_RIG)) | SENSOR_KINDS
"""Kinds `FaultyDaq` applies to any backend's measurement."""
PLANT_KINDS = frozenset((K.LEAK, K.STICK, K.VALVE_NULL))
"""Faults of the simulated rig itself, applied where it runs (`value` required)."""
NO_CHANNEL_KINDS = frozenset((K.FLOOD, K.STOP_RIG)) | PLANT_KINDS
FLOOD_RATE_HZ = 10_000.0
FOREIGN_IDS = tuple(range(0x300, 0x340))
"""Ids the flood uses: none of them is in drivers/vdlm_rig.dbc."""


class FaultError(UserError, ValueError):
    """A fault spec that cannot be used: one line naming it and what is wrong."""


@dataclass(frozen=True)
class Fault:
    """One fault over [start_s, start_s + duration_s), repeated every `every_s` if given."""

    kind: FaultKind
    channel: str = ""
    start_s: float = 0.0
    duration_s: float = math.inf
    delay_s: float = 0.05
    value: float | None = None
    rate_hz: float = FLOOD_RATE_HZ
    every_s: float | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise FaultError(f"fault kind {self.kind!r}: expected one of {', '.join(KINDS)}")
        object.__setattr__(self, "kind", FaultKind(self.kind))
        if self.kind in NO_CHANNEL_KINDS:
            if self.channel:
                raise FaultError(f"fault {self.kind}: takes no channel, got {self.channel!r}")
        elif self.channel not in CHANNEL_INDEX:
            raise FaultError(f"fault {self.kind}: channel {self.channel!r}: expected one of {', '.join(CHANNELS)}")
        for name in ("start_s", "duration_s", "delay_s", "rate_hz"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) or v < 0:
                raise FaultError(f"fault {self.kind}: {name} must be a number >= 0, got {v!r}")
        if not (self.duration_s > 0 and math.isfinite(self.start_s) and math.isfinite(self.delay_s)
                and 0 < self.rate_hz <= 1e6):
            raise FaultError(f"fault {self.kind}: needs duration_s > 0, finite start_s and delay_s, rate_hz in (0, 1e6]")
        if self.every_s is not None and not (isinstance(self.every_s, (int, float)) and self.every_s > self.duration_s
                                             and math.isfinite(self.every_s)):
            raise FaultError(f"fault {self.kind}: every_s must be a finite number > duration_s, got {self.every_s!r}")
        if self.value is not None and (not isinstance(self.value, (int, float)) or isinstance(self.value, bool)
                                       or not math.isfinite(self.value)):
            raise FaultError(f"fault {self.kind}: value must be a finite number, got {self.value!r}")
        if self.kind in SENSOR_KINDS | PLANT_KINDS and self.value is None:
            raise FaultError(f"fault {self.kind}: needs value=…")
        if self.kind in (K.LEAK, K.STICK, K.GAIN) and not self.value >= 0:
            raise FaultError(f"fault {self.kind}: value must be >= 0, got {self.value!r}")
        if self.kind is K.VALVE_NULL and not -1.0 <= self.value <= 1.0:
            raise FaultError(f"fault {self.kind}: value must lie in [-1, 1] (of full command), got {self.value!r}")

    @property
    def label(self) -> str:
        return f"{self.kind}:{self.channel}" if self.channel else self.kind

    def active(self, t_s: float) -> bool:
        dt = t_s - self.start_s
        if dt < 0:
            return False
        if self.every_s is not None:
            dt %= self.every_s
        return dt < self.duration_s

    def shifted(self, offset_s: float) -> Fault:
        """The same fault with its window moved by offset_s (a step's faults onto the run's clock)."""
        return replace(self, start_s=self.start_s + offset_s)

    def describe(self) -> str:
        v = self.value
        extra = {"delay": lambda: f", {self.delay_s * 1e3:g} ms late", "flood": lambda: f", {self.rate_hz:g} frames/s",
                 "out_of_range": lambda: f", reads {v:g}" if v is not None else ", reads full scale",
                 "offset": lambda: f", reads {v:+g} more", "drift": lambda: f", drifts {v:+g}/s",
                 "gain": lambda: f", reads ×{v:g}", "leak": lambda: f", {v:g} m³/(s·Pa) across the pistons",
                 "stick": lambda: f", DAM friction ×{v:g}", "valve_null": lambda: f", valve null {v:+g}"}
        end = f" for {self.duration_s:g} s" if math.isfinite(self.duration_s) else ""
        every = f" every {self.every_s:g} s" if self.every_s else ""
        return f"fault {self.label} from t = {self.start_s:g} s{end}{every}{extra[self.kind]() if self.kind in extra else ''}"


_SPEC_KEYS = ("delay_s", "value", "rate_hz", "every_s")


def parse_fault(text: str) -> Fault:
    """`KIND[:CHANNEL][@START_S[+DURATION_S]][,key=value...]` (see the module docstring)."""
    head, *options = text.strip().split(",")
    where, _, window = head.partition("@")
    kind, _, channel = where.partition(":")
    values: dict = {"kind": kind.strip(), "channel": channel.strip()}
    try:
        if window:
            start, _, duration = window.partition("+")
            values["start_s"] = float(start)
            if duration:
                values["duration_s"] = float(duration)
        for option in options:
            key, eq, value = option.partition("=")
            key = key.strip()
            if key not in _SPEC_KEYS or not eq:
                raise FaultError(f"fault {text!r}: option {option!r}: expected key=value with key one of {', '.join(_SPEC_KEYS)}")
            values[key] = float(value)
    except ValueError as exc:
        if isinstance(exc, FaultError):
            raise
        raise FaultError(f"fault {text!r}: not a number: {exc}".splitlines()[0]) from None
    try:
        return Fault(**values)
    except FaultError as exc:
        raise FaultError(f"fault {text!r}: {str(exc).removeprefix('fault ')}") from None


def fault_from_table(where: str, table: dict) -> Fault:
    """A fault from a campaign's `[step.fault]` table; FaultError naming `where` and the key."""
    allowed = tuple(f.name for f in fields(Fault))
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise FaultError(f"{where} {unknown[0]}: unknown key (expected one of {', '.join(allowed)})")
    if "kind" not in table:
        raise FaultError(f"{where} kind: missing")
    values = dict(table)
    for key in ("kind", "channel"):
        if key in values and not isinstance(values[key], str):
            raise FaultError(f"{where} {key}: must be a string, got {values[key]!r}")
    for key in ("start_s", "duration_s", "delay_s", "value", "rate_hz", "every_s"):
        v = values.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise FaultError(f"{where} {key}: must be a number, got {v!r}")
        if v is not None:
            values[key] = float(v)
    try:
        return Fault(**values)
    except FaultError as exc:
        raise FaultError(f"{where}: {exc}") from None


class FaultWindows:
    """The faults of the given kinds, and their start/end reported once each (`update` at each time)."""

    def __init__(self, faults, kinds: frozenset, on_event):
        self.faults = [f for f in faults if f.kind in kinds]
        self.on_event = on_event
        self.state = [False] * len(self.faults)

    def update(self, t_s: float) -> list[Fault]:
        active = []
        for k, f in enumerate(self.faults):
            now = f.active(t_s)
            if now != self.state[k]:
                self.state[k] = now
                if self.on_event is not None:
                    self.on_event(t_s, f, now)
            if now:
                active.append(f)
        return active


class PlantFaults:
    """The plant faults among `faults`, applied to a simulated rig at each time (`apply` before its step):
    the active ones together (friction factors multiplied, null shifts and leaks added)."""

    def __init__(self, faults, on_event=None):
        self.windows = FaultWindows(faults, PLANT_KINDS, on_event)
        self._applied = (1.0, 0.0, 0.0)

    def __bool__(self) -> bool:
        return bool(self.windows.faults)

    def apply(self, rig, t_s: float) -> None:
        friction, null, leak = 1.0, 0.0, 0.0
        for f in self.windows.update(t_s):
            if f.kind is K.STICK:
                friction *= f.value
            elif f.kind is K.VALVE_NULL:
                null += f.value
            else:
                leak += f.value
        if (friction, null, leak) != self._applied:
            self._applied = (friction, null, leak)
            rig.set_plant_faults(friction, null, leak)


def _channel_frames() -> dict[str, tuple[int, str]]:
    """Channel → (frame id, DBC signal) of the sensor frame that carries it."""
    db = load_database()
    out = {}
    for signal, channel in SENSOR_SIGNALS.items():
        for m in db.messages:
            if any(s.name == signal for s in m.signals):
                out[channel] = (m.frame_id, signal)
    return out


class FaultyBus(can.BusABC):
    """A python-can bus around another, with frame faults applied on one side (see the module
    docstring). `clock()` gives the time the faults' windows are on (the owner's: the rig node's
    clock, or the time of the owning backend's current read)."""

    def __init__(self, bus: can.BusABC, faults, clock, *, side: str = "send", on_event=None, seed: int = 0):
        if side not in ("send", "recv"):
            raise ValueError(f"side must be 'send' or 'recv', got {side!r}")
        super().__init__(channel=bus.channel_info)
        self.channel_info = f"faults on {bus.channel_info}"
        self.bus, self.side, self.clock = bus, side, clock
        self.windows = FaultWindows(faults, FRAME_KINDS, on_event)
        self._db = load_database()
        self._where = _channel_frames()
        self._held: deque[tuple[float, can.Message]] = deque()  # delayed frames: (due, frame)
        self._frozen: dict[tuple[int, str], int] = {}
        self._flood_sent: dict[Fault, tuple[float, int]] = {}
        self._ready: deque[can.Message] = deque()  # recv side: frames waiting to be handed out
        rng = random.Random(seed)
        self._pool = [can.Message(arbitration_id=rng.choice(FOREIGN_IDS), is_extended_id=False,
                                  data=bytes(rng.getrandbits(8) for _ in range(8))) for _ in range(256)]
        self._pool_next = 0
        self.injected = 0  # foreign frames put on the bus / into the receive path

    # ------------------------------------------------------------------ the two sides
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.side != "send":
            self.bus.send(msg, timeout)
            return
        for out in self._through(msg, self.clock()):
            self.bus.send(out, timeout)

    def send_batch(self, msgs: list[can.Message]) -> None:
        """Several frames at once: through the faults, then in one write where the bus has `send_batch`."""
        if self.side != "send":
            out = list(msgs)
        else:
            now = self.clock()
            out = [o for msg in msgs for o in self._through(msg, now)]
        batch = getattr(self.bus, "send_batch", None)
        if batch is not None:
            batch(out)
        else:
            for msg in out:
                self.bus.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The next frame as the faults make it (recv side; the wrapped bus filtered it already)."""
        if self.side != "recv":
            return self.bus.recv(timeout), True
        while not self._ready:
            now = self.clock()
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                self._ready.extend(self._through(None, now))
                if not self._ready:
                    return None, True
                break
            self._ready.extend(self._through(msg, now))
        return self._ready.popleft(), True

    def pump(self) -> None:
        """Send side: put out what is due (delayed frames, the flood) without a frame of one's own."""
        if self.side == "send":
            for out in self._through(None, self.clock()):
                self.bus.send(out)

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()

    # ------------------------------------------------------------------ the faults
    def _through(self, msg: can.Message | None, now: float) -> list[can.Message]:
        """What leaves for `msg` arriving at `now`: due delayed frames, the flood, then msg as the faults make it."""
        active = self.windows.update(now)
        out: list[can.Message] = []
        while self._held and self._held[0][0] <= now:
            due, held = self._held.popleft()
            held.timestamp = max(held.timestamp, due)
            out.append(held)
        for f in active:
            if f.kind is K.FLOOD:
                out.extend(self._flood(f, now))
        for f in [f for f in self._flood_sent if f not in active]:
            del self._flood_sent[f]  # a repeating flood counts its frames afresh in each window
        if msg is None:
            return out
        for f in active:
            if f.kind is K.FLOOD:
                continue
            frame_id, signal = self._where[f.channel]
            if msg.arbitration_id != frame_id or msg.is_extended_id:
                continue
            if f.kind is K.DROP:
                return out
            if f.kind is K.DELAY:
                self._held.append((now + f.delay_s, msg))
                return out
            msg = self._changed(msg, f, frame_id, signal)
        out.append(msg)
        return out

    def _flood(self, f: Fault, now: float) -> list[can.Message]:
        t0, sent = self._flood_sent.setdefault(f, (now, 0))
        due = int((now - t0) * f.rate_hz) + 1 - sent
        self._flood_sent[f] = (t0, sent + max(due, 0))
        frames = []
        pool = self._pool
        for _ in range(max(due, 0)):
            template = pool[self._pool_next % len(pool)]
            self._pool_next += 1
            frames.append(can.Message(timestamp=now, arbitration_id=template.arbitration_id, is_extended_id=False,
                                      data=template.data))
        self.injected += len(frames)
        return frames

    def _changed(self, msg: can.Message, f: Fault, frame_id: int, signal: str) -> can.Message:
        m = self._db.get_message_by_frame_id(frame_id)
        data = bytes(msg.data)
        if f.kind is K.BAD_CHECKSUM:
            k = m.get_signal_by_name("Checksum").start // 8
            data = data[:k] + bytes([data[k] ^ 0xFF]) + data[k + 1:]
        elif f.kind is K.WRONG_DLC:
            data = data[:-1]
        elif f.kind in (K.FREEZE, K.OUT_OF_RANGE):
            try:
                raw = m.decode(data, decode_choices=False, scaling=False)
            except Exception:  # a frame already broken by another fault: leave it as it is
                return msg
            s = m.get_signal_by_name(signal)
            if f.kind is K.FREEZE:
                raw[signal] = self._frozen.setdefault((frame_id, signal), raw[signal])
            else:
                physical = f.value if f.value is not None else s.maximum
                raw[signal] = int(round(s.conversion.numeric_scaled_to_raw(physical)))
            raw["Checksum"] = 0
            raw["Checksum"] = checksum(frame_id, m.encode(raw, scaling=False, strict=False))
            data = m.encode(raw, scaling=False, strict=False)
        return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=False,
                           data=data, is_rx=msg.is_rx, channel=msg.channel)


class FaultyDaq(DaqBackend):
    """A DAQ backend around another, with value faults applied to its `Measurement` (see the module
    docstring) at the time passed to `read`. The lifecycle is the inner backend's; `inner` stays
    reachable."""

    def __init__(self, inner: DaqBackend, faults, on_event=None):
        """`faults`: all of `VALUE_KINDS` (`with_faults` sorts them)."""
        refused = [f for f in faults if f.kind not in VALUE_KINDS]
        if refused:
            raise FaultError(f"fault {refused[0].label}: works on frames, not on a measurement")
        self.inner = inner
        self.name = inner.name
        self.period_s = inner.period_s
        self.windows = FaultWindows(faults, VALUE_KINDS, on_event)
        self._held: dict[tuple[Fault, int], tuple[float, float, float]] = {}  # (fault, channel) → (start, value, age)
        self._alive_taken: tuple[Measurement, bool] | None = None  # the inner's rig_alive that stop_rig overrode
        db = load_database()
        frames = _channel_frames()
        self._full_scale = {c: db.get_message_by_frame_id(i).get_signal_by_name(s).maximum for c, (i, s) in frames.items()}
        self._zero = [ATMOSPHERE_PA if c.endswith("_pa") else 0.0 for c in CHANNELS]  # what a gain scales about

    # The lifecycle and what a run records are the inner backend's.
    def _follow(self, status):
        self.state, self.reason = self.inner.state, self.inner.reason
        return status

    def configure(self):
        return self._follow(self.inner.configure())

    def activate(self, readiness: Readiness = Readiness()):
        return self._follow(self.inner.activate(readiness))

    def deactivate(self):
        return self._follow(self.inner.deactivate())

    def close(self):
        return self._follow(self.inner.close())

    @property
    def bus_info(self) -> dict | None:
        return self.inner.bus_info

    @property
    def failure(self) -> str:
        return self.inner.failure

    def start_trace(self, folder: Path) -> Path | None:
        return self.inner.start_trace(folder)

    def _read(self, t_s: float, period_s: float) -> Measurement:
        if self._alive_taken is not None:  # given back before each read: the sim backend never sets it again itself
            (taken, alive), self._alive_taken = self._alive_taken, None
            taken.rig_alive = alive
        m = self.inner.read(t_s, period_s)
        t = t_s
        active = self.windows.update(t)
        for key in [key for key in self._held if key[0] not in active]:
            del self._held[key]
        for f in active:
            channels = range(len(CHANNELS)) if f.kind is K.STOP_RIG else (CHANNEL_INDEX[f.channel],)
            for k in channels:
                key = (f, k)
                if key not in self._held:
                    self._held[key] = (t, float(m.values[k]), float(m.age_s[k]))
                t0, value, age0 = self._held[key]
                if f.kind is K.FREEZE:
                    m.values[k] = value
                elif f.kind is K.OUT_OF_RANGE:
                    m.values[k] = f.value if f.value is not None else self._full_scale[CHANNELS[k]]
                elif f.kind is K.NAN:
                    m.values[k] = math.nan
                elif f.kind is K.OFFSET:
                    m.values[k] += f.value
                elif f.kind is K.DRIFT:
                    m.values[k] += f.value * (t - t0)
                elif f.kind is K.GAIN:
                    zero = self._zero[k]
                    m.values[k] = zero + f.value * (m.values[k] - zero)
                else:  # drop, stop_rig: no new data, the last value ageing
                    m.values[k] = value
                    m.fresh[k] = False
                    m.age_s[k] = age0 + (t - t0)
            if f.kind is K.STOP_RIG and t - self._held[(f, 0)][0] > HEARTBEAT_TIMEOUT_S:
                if self._alive_taken is None:
                    self._alive_taken = (m, m.rig_alive)
                m.rig_alive = False
        return m

    def _write(self, t_s: float, period_s: float, valve_command: float) -> None:
        self.inner.write(t_s, period_s, valve_command)

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        self.inner.set_operating_point(speed_rpm, delta_p_pa)


def with_faults(backend: DaqBackend, faults, on_event=None) -> DaqBackend:
    """`backend` with `faults` applied (module docstring): the kinds it declares in its own data path,
    the value kinds on its measurement by a `FaultyDaq` around it; FaultError (one line) for a fault
    neither can apply. Call before `configure`."""
    faults = list(faults)
    native = [f for f in faults if f.kind in backend.fault_kinds]
    rest = [f for f in faults if f.kind not in backend.fault_kinds]
    refused = [f for f in rest if f.kind not in VALUE_KINDS]
    if refused and refused[0].kind in PLANT_KINDS:
        raise FaultError(f"fault {refused[0].label}: a fault of the simulated rig; the {backend.name} backend's rig "
                         "applies its own (vdlm-hil rig --fault)")
    if refused:
        why = backend.no_frames_hint or f"the {backend.name} backend cannot apply it"
        raise FaultError(f"fault {refused[0].label}: works on frames; {why}")
    backend.apply_faults(native, on_event)
    return FaultyDaq(backend, rest, on_event) if rest else backend
