"""The rig config (`drivers/rigs/*.toml`, shipped with the package): the bus to open, the rig
emulator node's settings, the rig's hard limits, and each channel's calibration from its sensor's
certificate.

`[limits]` (`RigLimits`): what the rig itself tolerates, each value with its source in the file
(datasheet, the rig node's command timeout, ...). A campaign may tighten each one, never loosen it:
`vdlm_hil.run.campaign.check_rig_limits` refuses a campaign beyond them before anything runs. A key
the file leaves out takes the default below, the prototype stand's (rigs/prototype.toml).

The calibration is applied on top of the DBC's conversion: the DBC turns counts into SI by the
sensor type's nominal scale and offset; the certificate corrects one unit,

    value = c0 + c1·x + c2·x² + …,    x the DBC's SI value,

given either as `coefficients = [c0, c1, …]` or as `offset` (c0) and `scale` (c1). A wrong,
missing or unknown key raises `plant.parameters.ParameterError`: one line naming file, key, problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path

import numpy as np

from drivers.daq import CHANNELS
from plant.parameters import AsBuilt, ParameterError, check_table, read_toml, shipped_names, shipped_or_path

RIGS_DIR = Path(files("drivers") / "rigs")
"""The rig configs shipped as package data; `load_rig_config("NAME")` finds them by name."""
SIM_RIG = RIGS_DIR / "sim.toml"


@dataclass(frozen=True)
class Calibration:
    """Polynomial coefficients per channel (in `CHANNELS` order), lowest power first."""

    coefficients: tuple[tuple[float, ...], ...] = tuple((0.0, 1.0) for _ in CHANNELS)
    certificates: tuple[str, ...] = tuple("" for _ in CHANNELS)

    def __post_init__(self):
        identity = tuple(c == (0.0, 1.0) for c in self.coefficients)
        object.__setattr__(self, "_identity", identity)

    @property
    def is_identity(self) -> bool:
        return all(self._identity)

    def apply(self, k: int, x: float) -> float:
        """Channel k's calibrated value of the DBC's SI value x (Horner's scheme)."""
        if self._identity[k]:
            return x
        y = 0.0
        for c in reversed(self.coefficients[k]):
            y = y * x + c
        return y

    def apply_all(self, values: np.ndarray) -> None:
        """Calibrate a value per channel in place (NaN stays NaN)."""
        for k in range(len(CHANNELS)):
            if not self._identity[k]:
                values[k] = self.apply(k, float(values[k]))


@dataclass(frozen=True)
class NodeSettings:
    """The rig emulator node (`vdlm-hil rig`)."""

    period_s: float = 1e-3
    command_timeout_s: float = 0.02
    safe_valve_command: float = 0.0
    heartbeat_period_s: float = 0.1
    seed: int = 0
    speed_rpm: float = 40.0
    delta_p_pa: float = 5e6


PSI_PA = 6894.757
ATMOSPHERE_PA = 101325.0


@dataclass(frozen=True)
class RigLimits:
    """[limits]: the rig's hard limits (see the module docstring; the sources are in rigs/*.toml).
    Pressures are absolute, as the alarms see them."""

    actuator_pressure_rating_pa: float = 3000 * PSI_PA + ATMOSPHERE_PA  # the DAM actuators' rating
    transducer_range_pa: float = 3000 * PSI_PA + ATMOSPHERE_PA  # PX4201-3KGV full scale: beyond, it reads saturated
    max_sensor_silence_s: float = 0.02  # the longest a control channel may be silent before the valve goes safe
    max_frozen_s: float = 0.1  # the longest a control channel may read one value before it counts as stuck
    max_position_margin_m: float = 3e-3  # the actuator's own travel beyond its end stops
    max_overrun_fraction: float = 0.25  # of the loop's periods within the overrun window
    max_overrun_window_s: float = 2.0
    max_safe_valve_command: float = 0.05  # |command| the "safe" valve command may be: the valve's null bias
    max_delta_p_pa: float = 33e6  # the motor's pressure difference
    max_speed_rpm: float = 148.0  # the motor's speed
    source: str = ""  # where they were read: "<file> [limits]", or the defaults

    @property
    def max_actuator_pressure_pa(self) -> tuple[float, str]:
        """The lower of the actuators' rating and the transducers' range, and its key."""
        if self.transducer_range_pa <= self.actuator_pressure_rating_pa:
            return self.transducer_range_pa, "transducer_range_pa"
        return self.actuator_pressure_rating_pa, "actuator_pressure_rating_pa"


_LIMIT_CHECKS = {  # key: (low, high, unit, low allowed): what a [limits] value may be at all
    "actuator_pressure_rating_pa": (0.0, 1e8, "Pa", False),
    "transducer_range_pa": (0.0, 1e8, "Pa", False),
    "max_sensor_silence_s": (0.0, 1.0, "s", False),
    "max_frozen_s": (0.0, 10.0, "s", False),
    "max_position_margin_m": (0.0, 0.1, "m", False),
    "max_overrun_fraction": (0.0, 0.5, "", False),  # a loop behind on every period overruns on every other one: 0.5
    "max_overrun_window_s": (0.0, 60.0, "s", False),
    "max_safe_valve_command": (0.0, 1.0, "", True),  # 0: the safe command is the valve's null exactly
    "max_delta_p_pa": (0.0, 4e7, "Pa", False),  # the DBC's range
    "max_speed_rpm": (0.0, 300.0, "rpm", False),  # the DBC's range
}


@dataclass(frozen=True)
class RealtimeSettings:
    """[realtime]: the SCHED_FIFO priority of the application's loop and of the rig emulator node
    (`vdlm_hil.run.realtime`; `--rt-priority` overrides it)."""

    priority: int = 80


@dataclass(frozen=True)
class RigConfig:
    """One rig config file: `bus` holds interface, channel and python-can options."""

    source: str
    bus: dict
    node: NodeSettings = field(default_factory=NodeSettings)
    calibration: Calibration = field(default_factory=Calibration)
    as_built: AsBuilt = field(default_factory=AsBuilt)  # the simulated rig's deviations from the model
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    limits: RigLimits = field(default_factory=lambda: RigLimits(source="the defaults (drivers/calibration.py RigLimits)"))

    @property
    def bus_options(self) -> dict:
        """The [bus] keys other than interface and channel (bitrate, host, port, …)."""
        return {k: v for k, v in self.bus.items() if k not in ("interface", "channel")}


_NODE_CHECKS = {
    "period_s": (float, lambda v: v > 0, "must be > 0"),
    "command_timeout_s": (float, lambda v: v > 0, "must be > 0"),
    "safe_valve_command": (float, lambda v: -1 <= v <= 1, "must lie in [-1, 1]"),
    "heartbeat_period_s": (float, lambda v: v > 0, "must be > 0"),
    "seed": (int, lambda v: v >= 0, "must be >= 0"),
    "speed_rpm": (float, lambda v: 0 <= v <= 300, "must lie in [0, 300] (the DBC's range)"),
    "delta_p_pa": (float, lambda v: 0 <= v <= 4e7, "must lie in [0, 4e7] (the DBC's range)"),
}


def load_rig_config(path: str | Path = SIM_RIG) -> RigConfig:
    """Read a rig config, or a shipped one by name (`plant.parameters.shipped_or_path`); raise
    `ParameterError` (one line) on anything wrong with it."""
    path = shipped_or_path(path, RIGS_DIR, "rigs")
    if not path.exists():
        raise ParameterError(f"{path}: no such file (shipped rig configs: {', '.join(shipped_names(RIGS_DIR))})")
    data = read_toml(path)
    unknown = sorted(set(data) - {"bus", "node", "limits", "calibration", "as_built", "realtime"})
    if unknown:
        raise ParameterError(f"{path}: [{unknown[0]}]: unknown section (expected bus, node, limits, calibration, as_built, "
                             "realtime)")
    return RigConfig(str(path), _bus(data.get("bus"), path), _node(data.get("node", {}), path),
                     _calibration(data.get("calibration"), path), AsBuilt.from_table(data.get("as_built", {}), str(path)),
                     _realtime(data.get("realtime", {}), path), _limits(data.get("limits"), path))


def _limits(table, path) -> RigLimits:
    if table is None:
        return RigLimits(source=f"the defaults (drivers/calibration.py RigLimits: {path} has no [limits])")
    check_table(table, _LIMIT_CHECKS, "limits", path)
    values = {}
    for key, value in table.items():
        low, high, unit, low_allowed = _LIMIT_CHECKS[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"{path}: [limits] {key}: must be a number, got {value!r}")
        if not (math.isfinite(value) and (low <= value if low_allowed else low < value) and value <= high):
            span = f"{'[' if low_allowed else '('}{low:g}, {high:g}] {unit}".rstrip()
            raise ParameterError(f"{path}: [limits] {key}: must lie in {span}, got {value!r}")
        values[key] = float(value)
    return RigLimits(**values, source=f"{path} [limits]")


def _realtime(table, path) -> RealtimeSettings:
    check_table(table, ("priority",), "realtime", path)
    priority = table.get("priority", RealtimeSettings.priority)
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ParameterError(f"{path}: [realtime] priority: must be an integer in 1 ... 99 (SCHED_FIFO), got {priority!r}")
    return RealtimeSettings(priority)


def _bus(table, path) -> dict:
    if not isinstance(table, dict):
        raise ParameterError(f"{path}: [bus]: missing section")
    for key in ("interface", "channel"):
        if not isinstance(table.get(key), str) or not table[key]:
            raise ParameterError(f"{path}: [bus] {key}: must be a non-empty string, got {table.get(key)!r}")
    port = table.get("port")
    if port is not None and (isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536):
        raise ParameterError(f"{path}: [bus] port: must be an integer in 1 ... 65535, got {port!r}")
    return dict(table)


def _node(table, path) -> NodeSettings:
    check_table(table, _NODE_CHECKS, "node", path)
    values = {}
    for key, value in table.items():
        kind, check, problem = _NODE_CHECKS[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and not isinstance(value, int)):
            raise ParameterError(f"{path}: [node] {key}: must be {'an integer' if kind is int else 'a number'}, got {value!r}")
        if not (math.isfinite(value) and check(value)):
            raise ParameterError(f"{path}: [node] {key}: {problem}, got {value!r}")
        values[key] = kind(value)
    return NodeSettings(**values)


def _calibration(table, path) -> Calibration:
    if not isinstance(table, dict):
        raise ParameterError(f"{path}: [calibration]: missing section (one [calibration.<channel>] per channel)")
    unknown = sorted(set(table) - set(CHANNELS))
    if unknown:
        raise ParameterError(f"{path}: [calibration.{unknown[0]}]: unknown channel (expected one of {', '.join(CHANNELS)})")
    coefficients, certificates = [], []
    for channel in CHANNELS:
        where = f"{path}: [calibration.{channel}]"
        entry = table.get(channel)
        if not isinstance(entry, dict):
            raise ParameterError(f"{where}: missing")
        extra = sorted(set(entry) - {"certificate", "offset", "scale", "coefficients"})
        if extra:
            raise ParameterError(f"{where} {extra[0]}: unknown key (expected certificate and offset, scale or coefficients)")
        certificate = entry.get("certificate")
        if not isinstance(certificate, str):
            raise ParameterError(f"{where} certificate: must be a string naming the certificate (or why there is none)")
        if "coefficients" in entry:
            if "offset" in entry or "scale" in entry:
                raise ParameterError(f"{where}: give either coefficients or offset and scale, not both")
            c = entry["coefficients"]
            if not isinstance(c, list) or len(c) < 1:
                raise ParameterError(f"{where} coefficients: must be a non-empty list of numbers, got {c!r}")
        else:
            if "offset" not in entry or "scale" not in entry:
                raise ParameterError(f"{where}: needs offset and scale (or coefficients)")
            c = [entry["offset"], entry["scale"]]
        for v in c:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterError(f"{where}: coefficients must be finite numbers, got {v!r}")
        coefficients.append(tuple(float(v) for v in c))
        certificates.append(certificate)
    return Calibration(tuple(coefficients), tuple(certificates))
