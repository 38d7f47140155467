"""Campaign files (TOML): what a run does, step by step, and how each step is judged.

    [campaign]      name, operator, rig, description; period_s (loop period), seed and
                    initial_displacement (sim backend: the sensor units' seed and where the rig starts)
    [controller]    kp_per_m, ki_per_m_s, u_min, u_max        (vdlm_hil.run.controller.PiGains)
    [safety]        safe_valve_command, stale_periods, max_actuator_pressure_pa, position_margin_m,
                    overrun_budget, overrun_window_s, frozen_periods, foreign_frames_per_period, residual_action
                    (vdlm_hil.run.safety.SafetyConfig); [[safety.alarm]] extra alarms
                    (name, signal, low, high, hysteresis, persistence_s, action)
    [[step]]        name, speed_rpm, delta_p_pa, displacement (fraction of full), duration_s,
                    settling_time_s (optional: the move from the previous setpoint follows the paper's
                    Eq 7 and settles in this time; without it the setpoint steps), dither_amplitude_m
                    and dither_period_s (optional, together, in a step that holds: the setpoint
                    sweeps the actuator length at constant speed up to +amplitude, down to
                    −amplitude and back, a triangle about the held value starting upwards, so that
                    the DAM slides both ways and its friction band can be read: the paper's §3.1
                    averages the forces of the two directions; at most `MAX_DITHER_M`, and the
                    sweep must stay clear of the end stops), and [step.criteria]:
                    hold_within (|measured − setpoint| displacement, fraction of full: 0.002 = ±0.2 %),
                    hold_after_s (start of the hold window in the step; default settle_within_s,
                    else settling_time_s, else 0), settle_within_s (2 % settling of the measured l14
                    after the step's start), mean_force_within (a fraction: |mean force − model's| over
                    the hold window must stay within mean_force_within·|model's| + an absolute part that
                    holds where the force is small: the model's friction band half-width at that
                    operating point + the actuator transducers' accuracy;
                    `vdlm_hil.model_uncertainty.mean_force_limit_n`). [step.fault] (or [[step.fault]] for several): a fault
                    injected during the step (`drivers.faults.Fault`: kind, channel, start_s and
                    duration_s from the step's start, delay_s, value, rate_hz, every_s).
    [safe_state]    what a safe state (an alarm with action `safe_state`) does to the campaign:
                    policy = "abort" (the run stops, exit 3), "continue" (default: the step fails at
                    once and the campaign goes on with the next step) or "retry" (the step fails and
                    runs again from its start, at most `retries` times, default 1; once they are spent
                    the run aborts); clear_for_s (default 0.5: the safe-state alarms must have been
                    clear this long before the run leaves the safe state: a flapping alarm is not a
                    rig that came back); recovery_timeout_s (default 10: how long that may take, the
                    valve held safe, before the run aborts); reapproach_settling_time_s
                    (default 0.3: leaving the safe state, the setpoint goes from the measured position
                    to where the next step starts along the paper's Eq 7 with this settling time,
                    never as a step; twice the default campaign's moves: a recovery is no time to be
                    fast); on_pause = "hold" (default: an operator's pause holds the displacement
                    under control) or "safe_state" (the valve safe while paused); on_control_lost =
                    "abort" (default: the control socket of `vdlm-hil ctl` stopped answering, so the
                    operator's abort may no longer arrive: the run stops with the valve safe, exit 3)
                    or "continue" (the run goes on with the keys and SIGINT; the console and the
                    events say the socket is gone).

`load_campaign` checks everything before a run starts; the first problem raises `CampaignError`
with one line naming the file, the step and the key. Every number must lie in a sane finite range,
and a criterion must be able to mean something: a settling time or a settle limit not shorter than
its step, a hold band as wide as the displacement range (50 ... 100 %: no reading fails it), a
force band of 100 % or more (a rig that pushes nothing passes it), an overrun budget no loop can
exceed, an alarm that can never clear or never trip are refused. `check_rig_limits` then holds the
campaign against the rig config's `[limits]` (`drivers.calibration.RigLimits`): a campaign may
tighten the rig's limits, never loosen them (the runner calls it before anything runs).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from importlib.resources import files
from pathlib import Path

from drivers.faults import Fault, FaultError, fault_from_table
from plant.errors import UserError
from plant.parameters import shipped_names, shipped_or_path
from vdlm_hil.run.controller import PiGains
from vdlm_hil.run.safety import ACTIONS, AlarmSpec, SafetyConfig

CAMPAIGNS_DIR = Path(files("vdlm_hil") / "campaigns")
"""The campaigns shipped as package data; `load_campaign("NAME")` finds them by name."""
DEFAULT_CAMPAIGN = CAMPAIGNS_DIR / "default.toml"
MAX_CAMPAIGN_S = 600.0
"""Longest campaign: the loop's ring holds the whole run, judged after it (600 s at 1 kHz: 117 MB)."""
MAX_DITHER_M = 0.002
"""Largest dither amplitude [m of l14]: a dither is a small motion, and the end stops lie 2 mm beyond 100 % and 50 %."""
MIN_DITHER_PERIODS = 20
"""A dither's period spans at least this many loop periods (a triangle needs samples on each sweep)."""


class CampaignError(UserError, ValueError):
    """A campaign file is unreadable or wrong: one line naming file, step and key."""


SAFE_STATE_POLICIES = ("abort", "continue", "retry")
PAUSE_ACTIONS = ("hold", "safe_state")
CONTROL_LOST_ACTIONS = ("abort", "continue")
MAX_KP_PER_M = 1e4
"""Largest proportional gain: 0.1 mm of l14 error would open the valve fully (the shipped 49.3: 20 mm)."""
MAX_KI_PER_M_S = 1e6
"""Largest integral gain: 1 µm of error would open the valve fully within a second (the shipped 1446: 0.7 mm)."""
HOLD_RANGE = 0.5
"""Width of the displacement range (50 ... 100 %): a hold band this wide no reading can fail."""
CAN_FRAMES_PER_S = 1e6 / 47
"""The most frames a 1 Mbit/s CAN bus carries: 47 bits for a frame without data and its gap."""


@dataclass(frozen=True)
class SafeStatePolicy:
    """What a safe state does to the campaign and how the run leaves it (see the module docstring)."""

    policy: str = "continue"
    retries: int = 1
    clear_for_s: float = 0.5
    recovery_timeout_s: float = 10.0
    reapproach_settling_time_s: float = 0.3
    on_pause: str = "hold"
    on_control_lost: str = "abort"


@dataclass(frozen=True)
class Criteria:
    hold_within: float | None = None
    hold_after_s: float | None = None
    settle_within_s: float | None = None
    mean_force_within: float | None = None


@dataclass(frozen=True)
class Step:
    index: int
    name: str
    speed_rpm: float
    delta_p_pa: float
    displacement: float
    duration_s: float
    settling_time_s: float | None
    criteria: Criteria
    previous_displacement: float  # the setpoint before this step (the rig's start for the first one)
    faults: tuple[Fault, ...] = ()  # injected during the step, times from its start
    dither_amplitude_m: float | None = None  # a triangle about the held l14 (see the module docstring)
    dither_period_s: float | None = None

    @property
    def moves(self) -> bool:
        return not math.isclose(self.displacement, self.previous_displacement, abs_tol=1e-9)

    @property
    def hold_start_s(self) -> float:
        c = self.criteria
        for value in (c.hold_after_s, c.settle_within_s, self.settling_time_s):
            if value is not None:
                return value
        return 0.0


@dataclass(frozen=True)
class Campaign:
    path: str
    text: str
    name: str
    operator: str
    rig: str
    description: str
    period_s: float
    seed: int
    initial_displacement: float
    gains: PiGains
    safety: SafetyConfig
    steps: tuple[Step, ...]
    safe_state: SafeStatePolicy = SafeStatePolicy()

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.steps)


def _number(where: str, table: dict, key: str, default=None, *, check=None, problem="", integer=False):
    if key not in table:
        if default is _REQUIRED:
            raise CampaignError(f"{where} {key}: missing")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        raise CampaignError(f"{where} {key}: must be {'an integer' if integer else 'a number'}, got {value!r}")
    if not math.isfinite(value) or (check is not None and not check(value)):
        raise CampaignError(f"{where} {key}: {problem or 'not finite'}, got {value!r}")
    return int(value) if integer else float(value)


def _string(where: str, table: dict, key: str, default=None) -> str:
    value = table.get(key, default)
    if value is _REQUIRED:
        raise CampaignError(f"{where} {key}: missing")
    if not isinstance(value, str):
        raise CampaignError(f"{where} {key}: must be a string, got {value!r}")
    return value


def _table(where: str, data: dict, key: str, allowed: tuple[str, ...], required: bool = False) -> dict:
    table = data.get(key, None)
    if table is None:
        if required:
            raise CampaignError(f"{where}: missing section [{key}]")
        return {}
    if not isinstance(table, dict):
        raise CampaignError(f"{where}: [{key}] must be a table")
    _known_keys(where, table, allowed)
    return table


def _known_keys(where: str, table: dict, allowed: tuple[str, ...], prefix: str = "") -> None:
    """CampaignError naming the first key of `table` not in `allowed` (as `{where} {prefix}{key}`)."""
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise CampaignError(f"{where} {prefix}{unknown[0]}: unknown key (expected one of {', '.join(allowed)})")


_REQUIRED = object()
_CAMPAIGN_KEYS = ("name", "operator", "rig", "description", "period_s", "seed", "initial_displacement")
_CONTROLLER_KEYS = tuple(f.name for f in fields(PiGains))
_SAFETY_FIELDS = tuple(f for f in fields(SafetyConfig) if f.name not in ("extra", "residual_action"))  # numbers; [[safety.alarm]] gives `extra`
_SAFETY_KEYS = (*(f.name for f in _SAFETY_FIELDS), "residual_action", "alarm")
_ALARM_KEYS = tuple(f.name for f in fields(AlarmSpec) if f.name != "setting")  # `setting`: for the standard alarms only
_STEP_KEYS = ("name", "speed_rpm", "delta_p_pa", "displacement", "duration_s", "settling_time_s", "dither_amplitude_m",
              "dither_period_s", "criteria", "fault")
_CRITERIA_KEYS = tuple(f.name for f in fields(Criteria))


def _displacement(where, table, key, default=_REQUIRED):
    return _number(where, table, key, default, check=lambda v: 0.5 <= v <= 1.0, problem="must lie in [0.5, 1.0]")


def load_campaign(path: str | Path) -> Campaign:
    """Read and check a campaign file, or a shipped campaign by name (`plant.parameters.shipped_or_path`);
    `CampaignError` (one line) on the first problem."""
    path = shipped_or_path(path, CAMPAIGNS_DIR, "campaigns")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        shipped = ""
        if isinstance(exc, FileNotFoundError):
            shipped = f" (shipped campaigns: {', '.join(shipped_names(CAMPAIGNS_DIR))})"
        raise CampaignError(f"{path}: cannot read: {exc.strerror or exc}{shipped}") from None
    except UnicodeDecodeError as exc:
        raise CampaignError(f"{path}: not UTF-8 text: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - {"campaign", "controller", "safety", "safe_state", "step"})
    if unknown:
        raise CampaignError(f"{path}: [{unknown[0]}]: unknown section (expected campaign, controller, safety, "
                            "safe_state, step)")

    where = f"{path}: [campaign]"
    meta = _table(f"{path}: [campaign]", data, "campaign", _CAMPAIGN_KEYS, required=True)
    name = _string(where, meta, "name", _REQUIRED)
    if not name.strip():
        raise CampaignError(f"{where} name: must not be empty")
    period_s = _number(where, meta, "period_s", 1e-3, check=lambda v: 1e-4 <= v <= 0.1, problem="must lie in [1e-4, 0.1]")
    seed = _number(where, meta, "seed", 0, check=lambda v: v >= 0, problem="must be >= 0", integer=True)
    initial = _displacement(where, meta, "initial_displacement", 1.0)

    where = f"{path}: [controller]"
    ctl = _table(where, data, "controller", _CONTROLLER_KEYS, required=True)
    values = [_number(where, ctl, "kp_per_m", _REQUIRED, check=lambda v: 0 <= v <= MAX_KP_PER_M,
                      problem=f"must lie in [0, {MAX_KP_PER_M:g}] (1/m)"),
              _number(where, ctl, "ki_per_m_s", _REQUIRED, check=lambda v: 0 <= v <= MAX_KI_PER_M_S,
                      problem=f"must lie in [0, {MAX_KI_PER_M_S:g}] (1/(m·s))"),
              _number(where, ctl, "u_min", -1.0), _number(where, ctl, "u_max", 1.0)]
    try:
        gains = PiGains(*values)
    except ValueError as exc:
        raise CampaignError(f"{where}: {exc}") from None

    policy = _safe_state(path, data)
    steps = _steps(path, data, initial, period_s)
    safety = _safety(path, data, period_s, sum(st.duration_s for st in steps))
    return Campaign(str(path), text, name, _string(f"{path}: [campaign]", meta, "operator", ""),
                    _string(f"{path}: [campaign]", meta, "rig", ""), _string(f"{path}: [campaign]", meta, "description", ""),
                    period_s, seed, initial, gains, safety, steps, policy)


def _choice(where: str, table: dict, key: str, default: str, choices: tuple[str, ...]) -> str:
    value = _string(where, table, key, default)
    if value not in choices:
        raise CampaignError(f"{where} {key}: must be one of {', '.join(choices)}, got {value!r}")
    return value


def _safe_state(path: Path, data: dict) -> SafeStatePolicy:
    where = f"{path}: [safe_state]"
    table = _table(where, data, "safe_state", tuple(f.name for f in fields(SafeStatePolicy)))
    d = SafeStatePolicy()
    policy = SafeStatePolicy(
        _choice(where, table, "policy", d.policy, SAFE_STATE_POLICIES),
        _number(where, table, "retries", d.retries, check=lambda v: 1 <= v <= 10, problem="must lie in [1, 10]",
                integer=True),
        _number(where, table, "clear_for_s", d.clear_for_s, check=lambda v: 0 <= v <= 60, problem="must lie in [0, 60]"),
        _number(where, table, "recovery_timeout_s", d.recovery_timeout_s, check=lambda v: 0 < v <= 120,
                problem="must lie in (0, 120]"),
        _number(where, table, "reapproach_settling_time_s", d.reapproach_settling_time_s,
                check=lambda v: 0.02 <= v <= 10, problem="must lie in [0.02, 10]"),
        _choice(where, table, "on_pause", d.on_pause, PAUSE_ACTIONS),
        _choice(where, table, "on_control_lost", d.on_control_lost, CONTROL_LOST_ACTIONS))
    if not policy.clear_for_s < policy.recovery_timeout_s:
        raise CampaignError(f"{where} clear_for_s: {policy.clear_for_s:g} s, not shorter than recovery_timeout_s "
                            f"({policy.recovery_timeout_s:g} s): the alarms could never have been clear that long in time")
    return policy


def _safety_ranges(period_s: float, campaign_s: float) -> dict:
    """Per [safety] key: (check, problem) of a value that can mean something in this campaign."""
    never = campaign_s / period_s  # periods in the campaign: a count beyond them never trips
    return {
        "safe_valve_command": (lambda v: -1 <= v <= 1, "must lie in [-1, 1]"),
        "stale_periods": (lambda v: 1 <= v <= never, f"must lie in [1, {never:g}] (the campaign's periods)"),
        "max_actuator_pressure_pa": (lambda v: 0 < v <= 1e8, "must lie in (0, 1e8] Pa"),
        "position_margin_m": (lambda v: 0 <= v <= 0.1, "must lie in [0, 0.1] m"),
        "overrun_budget": (lambda v: v >= 0, "must be >= 0"),
        "overrun_window_s": (lambda v: period_s <= v <= MAX_CAMPAIGN_S, f"must lie in [period_s, {MAX_CAMPAIGN_S:g}] s"),
        "frozen_periods": (lambda v: 2 <= v <= never, f"must lie in [2, {never:g}] (the campaign's periods)"),
        "foreign_frames_per_period": (lambda v: 0 <= v < CAN_FRAMES_PER_S * period_s,
                                      f"must lie in [0, {CAN_FRAMES_PER_S * period_s:.3g}) (more than a 1 Mbit/s CAN bus "
                                      "carries in a period never trips)"),
    }


def _safety(path: Path, data: dict, period_s: float, campaign_s: float) -> SafetyConfig:
    where = f"{path}: [safety]"
    table = _table(where, data, "safety", _SAFETY_KEYS)
    ranges = _safety_ranges(period_s, campaign_s)
    values = {}
    for f in _SAFETY_FIELDS:
        check, problem = ranges[f.name]
        value = _number(where, table, f.name, None, check=check, problem=problem, integer=f.type == "int")
        if value is not None:
            values[f.name] = value
    if "residual_action" in table:
        action = table["residual_action"]
        if action not in ACTIONS:
            raise CampaignError(f"{where} residual_action: must be one of {', '.join(ACTIONS)}, got {action!r}")
        values["residual_action"] = action
    window_s = values.get("overrun_window_s", SafetyConfig.overrun_window_s)
    most = math.floor(window_s / period_s / 2)  # a loop behind on every period overruns every other one
    if values.get("overrun_budget", SafetyConfig.overrun_budget) >= most:
        raise CampaignError(f"{where} overrun_budget: {values.get('overrun_budget', SafetyConfig.overrun_budget)} "
                            f"overruns within {window_s:g} s can never be exceeded (a loop that cannot keep up overruns "
                            f"at most every other period: {most})")
    alarms = table.get("alarm", [])
    if not isinstance(alarms, list):
        raise CampaignError(f"{where} alarm: must be an array of tables ([[safety.alarm]])")
    extra = []
    for k, entry in enumerate(alarms, start=1):
        at = f"{path}: [[safety.alarm]] {k}"
        if not isinstance(entry, dict):
            raise CampaignError(f"{at}: must be a table")
        _known_keys(at, entry, _ALARM_KEYS)
        spec = {"name": _string(at, entry, "name", _REQUIRED), "signal": _string(at, entry, "signal", _REQUIRED),
                "action": _string(at, entry, "action", "indicate")}
        for key in ("low", "high", "hysteresis"):
            value = _number(at, entry, key, None)
            if value is not None:
                spec[key] = value
        persistence = _number(at, entry, "persistence_s", None, check=lambda v: 0 <= v < campaign_s,
                              problem=f"must lie in [0, {campaign_s:g}) s (the campaign's length: longer never trips)")
        if persistence is not None:
            spec["persistence_s"] = persistence
        try:
            alarm = AlarmSpec(**spec)
        except ValueError as exc:
            raise CampaignError(f"{at}: {exc}") from None
        if not 2 * alarm.hysteresis < alarm.high - alarm.low:
            raise CampaignError(f"{at} hysteresis: {alarm.hysteresis:g}, not less than half of high - low "
                                f"({alarm.high - alarm.low:g}): the alarm could never clear")
        extra.append(alarm)
    try:
        return SafetyConfig(**values, extra=tuple(extra))
    except ValueError as exc:
        raise CampaignError(f"{where}: {exc}") from None


def _faults(at: str, entry: dict, duration_s: float) -> tuple[Fault, ...]:
    raw = entry.get("fault", [])
    tables = [raw] if isinstance(raw, dict) else raw
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise CampaignError(f"{at} fault: must be a table ([step.fault]) or an array of tables ([[step.fault]])")
    out = []
    for j, table in enumerate(tables, start=1):
        where = f"{at} fault" + (f" {j}" if len(tables) > 1 else "") + ":"
        try:
            fault = fault_from_table(where, table)
        except FaultError as exc:
            raise CampaignError(str(exc)) from None
        if fault.start_s >= duration_s:
            raise CampaignError(f"{where} start_s: {fault.start_s:g} s is not before the step ends ({duration_s:g} s)")
        out.append(fault)
    return tuple(out)


def _steps(path: Path, data: dict, initial: float, period_s: float) -> tuple[Step, ...]:
    raw = data.get("step")
    if not isinstance(raw, list) or not raw:
        raise CampaignError(f"{path}: [[step]]: needs at least one step")
    steps = []
    previous = initial
    for k, entry in enumerate(raw):
        at = f"{path}: [[step]] {k + 1}"
        if not isinstance(entry, dict):
            raise CampaignError(f"{at}: must be a table")
        name = entry.get("name", f"step {k + 1}")
        if isinstance(name, str) and name:
            at += f" ({name!r})"
        _known_keys(at, entry, _STEP_KEYS)
        name = _string(at, entry, "name", f"step {k + 1}")
        speed = _number(at, entry, "speed_rpm", _REQUIRED, check=lambda v: 0 < v <= 300, problem="must lie in (0, 300]")
        dp = _number(at, entry, "delta_p_pa", _REQUIRED, check=lambda v: 0 <= v <= 4e7, problem="must lie in [0, 4e7]")
        disp = _displacement(at, entry, "displacement")
        duration = _number(at, entry, "duration_s", _REQUIRED, check=lambda v: period_s <= v <= MAX_CAMPAIGN_S,
                           problem=f"must lie in [period_s, {MAX_CAMPAIGN_S:g}]")
        settling = _number(at, entry, "settling_time_s", None, check=lambda v: 0 < v < duration,
                           problem=f"must lie in (0, duration_s = {duration:g} s) (the move settles within its step)")
        crit = entry.get("criteria", {})
        if not isinstance(crit, dict):
            raise CampaignError(f"{at} criteria: must be a table ([step.criteria])")
        _known_keys(at, crit, _CRITERIA_KEYS, prefix="criteria.")
        in_criteria = f"{at} criteria:"
        criteria = Criteria(
            _number(in_criteria, crit, "hold_within", None, check=lambda v: 0 < v < HOLD_RANGE,
                    problem=f"must lie in (0, {HOLD_RANGE:g}) (a band as wide as the 50 ... 100 % range never fails)"),
            _number(in_criteria, crit, "hold_after_s", None, check=lambda v: 0 <= v < duration,
                    problem="must lie in [0, duration_s)"),
            _number(in_criteria, crit, "settle_within_s", None, check=lambda v: 0 < v < duration,
                    problem=f"must lie in (0, duration_s = {duration:g} s) (settling is measured within the step)"),
            _number(in_criteria, crit, "mean_force_within", None, check=lambda v: 0 < v < 1,
                    problem="must lie in (0, 1) (a band of 100 % or more passes a rig that pushes no force)"))
        amplitude = _number(at, entry, "dither_amplitude_m", None, check=lambda v: 0 < v <= MAX_DITHER_M,
                            problem=f"must lie in (0, {MAX_DITHER_M:g}] m")
        dither_period = _number(at, entry, "dither_period_s", None, check=lambda v: v >= MIN_DITHER_PERIODS * period_s,
                                problem=f"must be >= {MIN_DITHER_PERIODS} loop periods ({MIN_DITHER_PERIODS * period_s:g} s)")
        if (amplitude is None) != (dither_period is None):
            given, missing = ("dither_amplitude_m", "dither_period_s")[::1 if amplitude is not None else -1]
            raise CampaignError(f"{at} {missing}: missing (a dither needs {given} and {missing} together)")
        step = Step(k, name, speed, dp, disp, duration, settling, criteria, previous, _faults(at, entry, duration),
                    amplitude, dither_period)
        if amplitude is not None and step.moves:
            raise CampaignError(f"{at} dither_amplitude_m: the setpoint changes in this step (a dither needs a hold)")
        if criteria.settle_within_s is not None and not step.moves:
            raise CampaignError(f"{at} criteria.settle_within_s: the setpoint does not change in this step")
        if settling is not None and not step.moves:
            raise CampaignError(f"{at} settling_time_s: the setpoint does not change in this step")
        if (criteria.hold_within is not None or criteria.mean_force_within is not None) and step.hold_start_s >= duration:
            raise CampaignError(f"{at} criteria: the hold window starts at {step.hold_start_s:g} s, "
                                f"not before the step ends ({duration:g} s)")
        steps.append(step)
        previous = disp
    total = sum(s.duration_s for s in steps)
    if total > MAX_CAMPAIGN_S:
        raise CampaignError(f"{path}: [[step]]: the steps last {total:g} s, more than {MAX_CAMPAIGN_S:g} s "
                            "(split the campaign)")
    return tuple(steps)


def check_rig_limits(campaign: Campaign, limits) -> None:
    """The campaign against the rig's hard limits (`drivers.calibration.RigLimits`): it may tighten
    them, never loosen them. The first value beyond one raises `CampaignError`: one line naming the
    campaign's key, its value, the rig's limit and where that limit comes from."""
    given = tomllib.loads(campaign.text).get("safety", {}) if campaign.text else {}
    s, period = campaign.safety, campaign.period_s
    rig = f"the rig's limit ({limits.source})"

    def refuse(key: str, value: str, limit: str) -> None:
        default = "" if key in given else " (the default: set it in the campaign)"
        raise CampaignError(f"{campaign.path}: [safety] {key} = {value}{default}: beyond {limit}, {rig}")

    pressure, pressure_key = limits.max_actuator_pressure_pa
    if s.max_actuator_pressure_pa > pressure:
        refuse("max_actuator_pressure_pa", f"{s.max_actuator_pressure_pa:g} Pa", f"{pressure_key} = {pressure:g} Pa")
    if s.stale_periods * period > limits.max_sensor_silence_s + 1e-12:
        refuse("stale_periods", f"{s.stale_periods} ({s.stale_periods * period:g} s at period_s = {period:g} s)",
               f"max_sensor_silence_s = {limits.max_sensor_silence_s:g} s")
    if s.frozen_periods * period > limits.max_frozen_s + 1e-12:
        refuse("frozen_periods", f"{s.frozen_periods} ({s.frozen_periods * period:g} s at period_s = {period:g} s)",
               f"max_frozen_s = {limits.max_frozen_s:g} s")
    if s.position_margin_m > limits.max_position_margin_m:
        refuse("position_margin_m", f"{s.position_margin_m:g} m", f"max_position_margin_m = {limits.max_position_margin_m:g} m")
    if s.overrun_window_s > limits.max_overrun_window_s:
        refuse("overrun_window_s", f"{s.overrun_window_s:g} s", f"max_overrun_window_s = {limits.max_overrun_window_s:g} s")
    periods = s.overrun_window_s / period
    if s.overrun_budget > limits.max_overrun_fraction * periods + 1e-9:
        refuse("overrun_budget", f"{s.overrun_budget} (of {periods:g} periods within overrun_window_s = "
               f"{s.overrun_window_s:g} s)", f"max_overrun_fraction = {limits.max_overrun_fraction:g} "
               f"({math.floor(limits.max_overrun_fraction * periods + 1e-9)} periods)")
    if abs(s.safe_valve_command) > limits.max_safe_valve_command:
        refuse("safe_valve_command", f"{s.safe_valve_command:g}", f"±max_safe_valve_command = {limits.max_safe_valve_command:g}")
    for step in campaign.steps:
        at = f"{campaign.path}: [[step]] {step.index + 1} ({step.name!r})"
        if step.delta_p_pa > limits.max_delta_p_pa:
            raise CampaignError(f"{at} delta_p_pa = {step.delta_p_pa:g} Pa: beyond max_delta_p_pa = "
                                f"{limits.max_delta_p_pa:g} Pa, {rig}")
        if step.speed_rpm > limits.max_speed_rpm:
            raise CampaignError(f"{at} speed_rpm = {step.speed_rpm:g}: beyond max_speed_rpm = {limits.max_speed_rpm:g}, {rig}")
