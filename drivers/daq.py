"""The DAQ interface the application talks to, whatever is on the other side (CAN rig, simulated
rig in-process, a recorded trace).

A backend is used like python-can's `BusABC`: `read()` gives the latest calibrated measurement,
`write(valve_command)` sends the servo valve command, `set_operating_point(...)` asks the stand's
load drive for a shaft speed and pressure difference, `close()` releases it; `with` closes it.

`read()` never raises for bad traffic: bad frames are counted by kind in `Measurement.errors`.
To keep the loop free of per-sample allocation, a backend fills one `Measurement` in place and
returns it: it is valid until the next `read()`; copy what must outlive it (`Measurement.copy`).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field

import numpy as np

from plant.errors import UserError

CHANNELS = (
    "actuator1_cap_pa",
    "actuator1_rod_pa",
    "actuator2_cap_pa",
    "actuator2_rod_pa",
    "cylinder_pa",
    "actuator_stroke_m",
    "piston_travel_m",
    "shaft_angle_rad",
    "shaft_speed_rad_s",
)
"""Measured channels in a fixed order, SI units, pressures absolute, the stroke from fully retracted."""
CHANNEL_INDEX = {name: k for k, name in enumerate(CHANNELS)}

ERROR_KINDS = ("unknown_id", "wrong_dlc", "bad_checksum", "counter_stale", "counter_jump", "out_of_range",
               "error_frame", "decode_error", "bus_error")
"""Kinds of bad traffic a backend counts (never raised out of `read()`); `bus_error`: the bus itself
failed a receive or a send (a lost connection, a full transmit queue)."""


class DaqError(UserError):
    """A backend cannot be opened or used: one line naming the interface, channel and cause."""


@dataclass
class Measurement:
    """The latest value of every channel, updated in place by a backend.

    `t_s` is the time of the newest sample on the source's clock (rig time for the simulated rig,
    the frames' timestamps on a bus); `age_s[k]` the time since channel k was last updated
    (inf before its first sample); `fresh[k]` whether it was updated since the previous `read()`.
    """

    t_s: float = math.nan
    values: np.ndarray = field(default_factory=lambda: np.full(len(CHANNELS), np.nan))
    age_s: np.ndarray = field(default_factory=lambda: np.full(len(CHANNELS), np.inf))
    fresh: np.ndarray = field(default_factory=lambda: np.zeros(len(CHANNELS), dtype=bool))
    errors: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ERROR_KINDS, 0))
    rig_alive: bool = False  # the rig's heartbeat seen within its timeout (always True in-process)

    def __getitem__(self, name: str) -> float:
        return float(self.values[CHANNEL_INDEX[name]])

    def copy(self) -> Measurement:
        return Measurement(self.t_s, self.values.copy(), self.age_s.copy(), self.fresh.copy(), dict(self.errors),
                           self.rig_alive)


class DaqBackend(abc.ABC):
    """One DAQ: see the module docstring."""

    period_s: float
    """The sensor frames' nominal period."""

    @abc.abstractmethod
    def read(self) -> Measurement:
        """The latest measurement (the same object every call, updated in place)."""

    @abc.abstractmethod
    def write(self, valve_command: float) -> None:
        """Send the servo valve command, -1 (retract) … 1 (extend), clipped."""

    @abc.abstractmethod
    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        """Ask the stand's load drive for a shaft speed and a motor pressure difference."""

    def close(self) -> None:
        """Release the backend; further calls are undefined."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
