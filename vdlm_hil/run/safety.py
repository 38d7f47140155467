"""Alarms checked every period, before the controller, and the actions they take.

An alarm watches one signal (a measured channel, an estimate, a channel's age in periods, how many
periods in a row a channel has read exactly the same value, the bad and the foreign frames received
in the period, the loop's overruns within the last `overrun_window_s`, the rig's heartbeat) against a low and a high limit. It trips when the signal has been
outside [low, high] for `persistence_s` (at least the period it is first seen in; NaN counts as outside)
and clears when the signal is back inside by the hysteresis. Actions:

- `indicate`: an event and the alarm's bit in the sample, nothing else;
- `safe_state`: the valve command of this same period is the safe value (centred valve: the
  zero-lapped servo holds the actuator where it is); latched until the runner releases it at the
  next step with no such alarm active;
- `abort`: safe state, and the run stops after this period.

Residual alarms (`residual:<what>`, `vdlm_hil.twin`): the twin decides them off the loop, in the
recorder (its thresholds, persistence and clearing are the twin's); `residual_alarm` hands each
change over from the recorder's thread, and the next `check` takes it like any other alarm's trip or
clear (one change per alarm per period, so a trip and its clear in one drain still show), with the
action `[safety] residual_action` (`indicate` by default).

Every trip and clear goes into the `EventLog` with time, channel, value, cause and action; an alarm
built from a setting names it in its cause (e.g. "… above 200.5 ([safety] overrun_budget = 200 …)").

Overrun budget: an overrun is a period whose work ended after the next period's deadline (one per
such period, however many deadlines it skipped: `vdlm_hil.run.loop`). The `loop_overruns` alarm
watches how many fell within the last `overrun_window_s` of loop time and aborts when that exceeds
`overrun_budget`. A window, not a count over the whole run: a short stall of the OS must not end a
campaign after its first few, however long the campaign. The default, 200 within 1 s: a bare
sleep-and-spin loop under SCHED_FIFO here overruns 70–115 times a minute with bursts of up to 27
within one second (`bench/bench_loop.py --load`: the stalls are this virtual machine's), and the
default campaign across processes with its logs (the README's recipe) saw up to 100 within one
second with every step passing; 200 leaves 2× that. A loop that cannot keep up overruns at least
every other period (an overrun skips the deadlines behind it) and is stopped within 0.4 s.

A channel's age counts from its last update, or, before its first one, from the first period
checked: a channel that never comes is stale after `stale_periods` like one that stopped, while a
rig whose first frames lack one value (the shaft speed needs two encoder readings) raises nothing.
`safe_cause` is the cause of the alarm that took the safe state (the runner's safe-state policy
and the console name it).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum

from drivers.daq import CHANNEL_INDEX, CHANNELS, Measurement
from vdlm_hil.run.estimator import Estimator
from vdlm_hil.run.samples import Event, EventKind, EventLog
from vdlm_hil.twin import ALARM_NAMES as RESIDUAL_ALARMS

class AlarmAction(StrEnum):
    """What an alarm does when it trips; the values are the names in campaign files and events."""

    INDICATE = "indicate"  # an event, nothing else
    SAFE_STATE = "safe_state"  # the safe valve command, latched until the next step with the alarm cleared
    ABORT = "abort"  # the safe state, and the run stops after this period


ACTIONS = tuple(AlarmAction)
ESTIMATES = ("displacement", "l14_m", "force_n", "force1_n", "force2_n")
"""Estimator outputs an alarm may watch."""
ACTUATOR_PRESSURES = ("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa")
CONTROL_CHANNELS = ("actuator_stroke_m", *ACTUATOR_PRESSURES)
"""Channels the controller and the force estimate need: a stale or frozen one takes the safe state."""
BAD_FRAME_KINDS = ("wrong_dlc", "bad_checksum", "counter_stale", "out_of_range", "decode_error", "error_frame")
"""Error kinds (`drivers.daq.ERROR_KINDS`) that mean a rig frame arrived broken: the `bad_frames` signal."""


def signal_names() -> tuple[str, ...]:
    """Every signal an alarm can watch."""
    return (*CHANNELS, *ESTIMATES, *(f"age_periods:{c}" for c in CHANNELS), *(f"frozen_periods:{c}" for c in CHANNELS),
            "bad_frames", "foreign_frames", "overruns", "rig_alive", *RESIDUAL_ALARMS)


@dataclass(frozen=True)
class AlarmSpec:
    """One alarm: see the module docstring; limits in the signal's SI unit."""

    name: str
    signal: str
    low: float = -math.inf
    high: float = math.inf
    hysteresis: float = 0.0
    persistence_s: float = 0.0
    action: AlarmAction = AlarmAction.INDICATE
    setting: str = ""  # the configuration that set the limits, named in the cause (e.g. "[safety] stale_periods = 20")

    def __post_init__(self):
        if self.signal not in signal_names():
            raise ValueError(f"alarm {self.name!r}: unknown signal {self.signal!r}")
        if self.action not in ACTIONS:
            raise ValueError(f"alarm {self.name!r}: action must be one of {', '.join(ACTIONS)}, got {self.action!r}")
        object.__setattr__(self, "action", AlarmAction(self.action))
        if not self.low < self.high:
            raise ValueError(f"alarm {self.name!r}: low must be < high, got {self.low!r}, {self.high!r}")
        if not (self.hysteresis >= 0 and self.persistence_s >= 0):
            raise ValueError(f"alarm {self.name!r}: hysteresis and persistence_s must be >= 0")


@dataclass(frozen=True)
class SafetyConfig:
    """The standard alarms of the stand (built by `alarms()`) plus any extra ones. A campaign's values
    may only tighten the rig's own limits (the rig config's [limits], `drivers.calibration.RigLimits`;
    held against them by `vdlm_hil.run.campaign.check_rig_limits` before a run)."""

    safe_valve_command: float = 0.0
    stale_periods: int = 5  # a channel not updated for more than this many periods is stale
    max_actuator_pressure_pa: float = 16.0e6  # absolute; the supply is 10.44 MPa, braking raises the cap side above it
    position_margin_m: float = 1.5e-3  # the Hall reading beyond an end stop by more than this is wrong
    overrun_budget: int = 200  # abort once more periods than this overran within overrun_window_s (module docstring)
    overrun_window_s: float = 1.0
    # A control channel reading exactly the same value this many periods in a row is frozen: the
    # simulated transducers' noise (2 kPa, 0.8 Hall steps rms) changes the reading nearly every period,
    # so 50 identical ones (0.4^50 for the Hall sensor at rest) are a stuck sensor, not a still rig.
    frozen_periods: int = 50
    foreign_frames_per_period: float = 4.0  # more frames of ids not in the DBC than the rig's own: a flooded bus
    residual_action: AlarmAction = AlarmAction.INDICATE  # what a residual alarm of the twin does (module docstring)
    extra: tuple[AlarmSpec, ...] = field(default_factory=tuple)

    def __post_init__(self):
        if not -1.0 <= self.safe_valve_command <= 1.0:
            raise ValueError(f"safe_valve_command must lie in [-1, 1], got {self.safe_valve_command!r}")
        if self.stale_periods < 1 or self.overrun_budget < 0 or self.frozen_periods < 2:
            raise ValueError("stale_periods must be >= 1, overrun_budget >= 0 and frozen_periods >= 2")
        if not (self.overrun_window_s > 0 and math.isfinite(self.overrun_window_s)):
            raise ValueError(f"overrun_window_s must be > 0, got {self.overrun_window_s!r}")
        if not self.foreign_frames_per_period >= 0:
            raise ValueError("foreign_frames_per_period must be >= 0")
        if self.residual_action not in ACTIONS:
            raise ValueError(f"residual_action must be one of {', '.join(ACTIONS)}, got {self.residual_action!r}")
        object.__setattr__(self, "residual_action", AlarmAction(self.residual_action))
        if not (self.max_actuator_pressure_pa > 0 and self.position_margin_m >= 0):
            raise ValueError("max_actuator_pressure_pa must be > 0 and position_margin_m >= 0")

    def alarms(self, l14_range_m: tuple[float, float]) -> list[AlarmSpec]:
        """The standard alarms for an actuator with end stops at l14_range_m, then the extra ones.
        Displacement out of range is watched on the actuator length: the map from length to
        displacement is flat near 100 %, and a length beyond an end stop can only be a bad reading."""
        lo, hi = l14_range_m
        out = [AlarmSpec(f"over_pressure:{c}", c, high=self.max_actuator_pressure_pa, hysteresis=0.2e6,
                         action=AlarmAction.SAFE_STATE) for c in ACTUATOR_PRESSURES]
        out.append(AlarmSpec("displacement_range", "l14_m", lo - self.position_margin_m, hi + self.position_margin_m,
                             hysteresis=0.5e-3, action=AlarmAction.ABORT))
        out += [AlarmSpec(f"stale:{c}", f"age_periods:{c}", high=self.stale_periods,
                          action=AlarmAction.SAFE_STATE if c in CONTROL_CHANNELS else AlarmAction.INDICATE) for c in CHANNELS]
        out += [AlarmSpec(f"frozen:{c}", f"frozen_periods:{c}", high=self.frozen_periods - 0.5, action=AlarmAction.SAFE_STATE)
                for c in CONTROL_CHANNELS]
        out.append(AlarmSpec("bad_frames", "bad_frames", high=0.5, action=AlarmAction.INDICATE))
        out.append(AlarmSpec("foreign_frames", "foreign_frames", high=self.foreign_frames_per_period, action=AlarmAction.INDICATE))
        out.append(AlarmSpec("rig_heartbeat", "rig_alive", low=0.5, action=AlarmAction.SAFE_STATE))
        out.append(AlarmSpec("loop_overruns", "overruns", high=self.overrun_budget + 0.5, action=AlarmAction.ABORT,
                             setting=f"[safety] overrun_budget = {self.overrun_budget} overruns within "
                                     f"overrun_window_s = {self.overrun_window_s:g} s"))
        out += [AlarmSpec(name, name, high=0.5, action=self.residual_action,
                          setting=f"[safety] residual_action = {self.residual_action}") for name in RESIDUAL_ALARMS]
        return out + list(self.extra)


class _Alarm:
    __slots__ = ("spec", "bit", "read", "needed", "count", "active")

    def __init__(self, spec: AlarmSpec, bit: int, read, needed: int):
        self.spec, self.bit, self.read, self.needed = spec, bit, read, needed
        self.count = 0
        self.active = False


class Safety:
    """Checks every alarm once per period; `check` returns the valve override or None."""

    def __init__(self, config: SafetyConfig, estimator: Estimator, events: EventLog, period_s: float):
        specs = config.alarms((float(estimator.map.l14_m[0]), float(estimator.map.l14_m[-1])))
        if len(specs) > 32:
            raise ValueError(f"at most 32 alarms (one bit each in the sample), got {len(specs)}")
        self.config = config
        self.events = events
        self.period_s = period_s
        self.overruns = 0  # the loop's count over the run; the alarm watches those within the window
        self._overrun_times: deque[float] = deque()
        self._overruns_seen = 0
        self._window_s = config.overrun_window_s
        self._est = estimator
        self._m: Measurement | None = None
        self._alarms = [_Alarm(s, k, self._reader(s.signal), max(1, math.ceil(s.persistence_s / period_s - 1e-9)))
                        for k, s in enumerate(specs)]
        self._frozen = [CHANNEL_INDEX[a.spec.signal.split(":", 1)[1]] for a in self._alarms
                        if a.spec.signal.startswith("frozen_periods:")]
        self._same = [0] * len(CHANNELS)  # periods in a row each watched channel read the same value
        self._last = [math.nan] * len(CHANNELS)
        self._bad_total = self._foreign_total = 0
        self.bad_frames = self.foreign_frames = 0  # received in the last period checked
        self.alarm_bits = 0
        self._t0_s = math.nan  # the first period checked
        self._checked_s = math.inf  # time since it, plus one period: the age of a channel never seen
        self.safe_state = False
        self.safe_cause = ""
        self.last_safe_alarm_s = -math.inf  # the last trip or clear of a safe-state or abort alarm
        self.abort = False
        self.abort_cause = ""
        self._residual = dict.fromkeys(RESIDUAL_ALARMS, 0.0)  # 1.0 while the twin holds the alarm active
        self._residual_cause = dict.fromkeys(RESIDUAL_ALARMS, "")
        self._residual_pending: deque[tuple] = deque()  # the twin's changes not yet taken

    def residual_alarm(self, change: tuple) -> None:
        """A residual alarm's change from the twin, (name, active, t_s, since_s, value, limit), from any
        thread: taken by the next `check`."""
        self._residual_pending.append(change)

    def _take_residual_changes(self) -> None:
        pending, seen = self._residual_pending, set()
        while pending and pending[0][0] not in seen:
            name, active, t_s, since_s, value, limit = pending.popleft()
            seen.add(name)
            self._residual[name] = 1.0 if active else 0.0
            self._residual_cause[name] = (f"{name}: {value:.4g} beyond ±{limit:.4g} since t = {since_s:.3f} s, "
                                          f"decided at t = {t_s:.3f} s" if active else "")

    def _reader(self, signal: str):
        if signal in CHANNEL_INDEX:
            k = CHANNEL_INDEX[signal]
            return lambda: float(self._m.values[k])
        if signal in ESTIMATES:
            return lambda: getattr(self._est, signal)
        if signal.startswith("age_periods:"):
            k = CHANNEL_INDEX[signal.split(":", 1)[1]]
            inv = 1.0 / self.period_s
            return lambda: min(float(self._m.age_s[k]), self._checked_s) * inv
        if signal.startswith("frozen_periods:"):
            k = CHANNEL_INDEX[signal.split(":", 1)[1]]
            return lambda: float(self._same[k] + 1)
        if signal == "bad_frames":
            return lambda: float(self.bad_frames)
        if signal == "foreign_frames":
            return lambda: float(self.foreign_frames)
        if signal == "overruns":
            return lambda: float(len(self._overrun_times))
        if signal in RESIDUAL_ALARMS:
            return lambda: self._residual[signal]
        return lambda: 1.0 if self._m.rig_alive else 0.0

    @property
    def specs(self) -> list[AlarmSpec]:
        return [a.spec for a in self._alarms]

    def enter_safe_state(self, cause: str) -> None:
        """Take the safe state without an alarm (an operator's pause with `on_pause = "safe_state"`);
        `release` leaves it like any other."""
        if not self.safe_state:
            self.safe_cause = cause
        self.safe_state = True

    def active_safe_alarms(self) -> list[str]:
        """Names of the active alarms that hold the safe state (what keeps `release` from leaving it)."""
        return [a.spec.name for a in self._alarms if a.active and a.spec.action is not AlarmAction.INDICATE]

    def release(self) -> bool:
        """Leave the latched safe state if no safe-state alarm is active; True if released."""
        if self.active_safe_alarms():
            return False
        self.safe_state = False
        self.safe_cause = ""
        return True

    def check(self, t_s: float, step: int, m: Measurement) -> float | None:
        """Evaluate every alarm on this period's measurement and estimate; the safe valve command if
        the safe state holds, else None."""
        self._m = m
        if self._residual_pending:
            self._take_residual_changes()
        times = self._overrun_times
        if self.overruns != self._overruns_seen:  # counted by the loop after its last check
            times.extend([t_s] * (self.overruns - self._overruns_seen))
            self._overruns_seen = self.overruns
        while times and times[0] <= t_s - self._window_s:
            times.popleft()
        if self._t0_s != self._t0_s:  # NaN: the first check
            self._t0_s = t_s
        self._checked_s = t_s - self._t0_s + self.period_s
        values, fresh = m.values, m.fresh
        for k in self._frozen:
            if fresh[k]:
                v = values[k]
                self._same[k] = self._same[k] + 1 if v == self._last[k] else 0
                self._last[k] = v
        errors = m.errors
        bad = 0
        for kind in BAD_FRAME_KINDS:
            bad += errors[kind]
        foreign = errors["unknown_id"]
        self.bad_frames, self._bad_total = bad - self._bad_total, bad
        self.foreign_frames, self._foreign_total = foreign - self._foreign_total, foreign
        bits = self.alarm_bits
        for a in self._alarms:
            s = a.spec
            value = a.read()
            if a.active:
                h = s.hysteresis
                if s.low + h <= value <= s.high - h:
                    a.active, a.count = False, 0
                    bits &= ~(1 << a.bit)
                    if s.action is not AlarmAction.INDICATE:
                        self.last_safe_alarm_s = t_s
                    self.events.append(Event(t_s, EventKind.ALARM_CLEARED, f"{s.name} back within limits", s.signal, value,
                                             s.action, step))
                continue
            if s.low <= value <= s.high:
                a.count = 0
                continue
            a.count += 1
            if a.count < a.needed:
                continue
            a.active = True
            bits |= 1 << a.bit
            if s.signal in self._residual_cause:
                cause = self._residual_cause[s.signal]
            elif value < s.low:
                cause = f"{s.name}: {value:.6g} below {s.low:.6g}"
            elif value > s.high:
                cause = f"{s.name}: {value:.6g} above {s.high:.6g}"
            else:
                cause = f"{s.name}: not a number"
            if s.setting:
                cause += f" ({s.setting})"
            self.events.append(Event(t_s, EventKind.ALARM, cause, s.signal, value, s.action, step))
            if s.action is not AlarmAction.INDICATE:
                self.last_safe_alarm_s = t_s
                if not self.safe_state:
                    self.safe_cause = cause
                self.safe_state = True
            if s.action is AlarmAction.ABORT and not self.abort:
                self.abort, self.abort_cause = True, cause
        self.alarm_bits = bits
        return self.config.safe_valve_command if self.safe_state else None
