"""The rig config (`drivers/rigs/*.toml`, shipped with the package): the bus to open, the rig
emulator node's settings, and each channel's calibration from its sensor's certificate.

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
    unknown = sorted(set(data) - {"bus", "node", "calibration", "as_built", "realtime"})
    if unknown:
        raise ParameterError(f"{path}: [{unknown[0]}]: unknown section (expected bus, node, calibration, as_built, realtime)")
    return RigConfig(str(path), _bus(data.get("bus"), path), _node(data.get("node", {}), path),
                     _calibration(data.get("calibration"), path), AsBuilt.from_table(data.get("as_built", {}), str(path)),
                     _realtime(data.get("realtime", {}), path))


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
