"""The DAQ interface the application talks to, whatever is on the other side (CAN rig, simulated
rig in-process, a recorded trace).

A backend has a lifecycle after ros2_control's hardware interface, each transition a template
method (as python-can's `BusABC.recv` around `_recv_internal`) that returns a `Status`:

    UNCONFIGURED --configure()--> INACTIVE --activate(readiness)--> ACTIVE
    ACTIVE --deactivate()--> INACTIVE;  any --close()--> FINALIZED

- `configure()`: load, open, compile and warm up (a bus opened, the rig's kernels loaded);
- `activate(readiness)`: the readiness handshake: every channel in `readiness.channels` fresh and
  the rig's heartbeat seen (a bus backend sends the safe command once a period meanwhile);
- `read(t_s, period_s)` / `write(t_s, period_s, valve_command)`: once per period, with the caller's
  clock (the loop's time of the period and its length) passed in; a backend keeps no closure over
  its caller;
- `deactivate()`: the safe command out (the one `activate` was given), streams stopped;
- `close()`: everything released.

A transition that cannot be made returns `Status.FAILURE` and leaves its one-line reason in
`reason` (a bus that cannot be opened, a rig that does not answer): the runner stops with that line
before anything runs. Anything else a backend raises is a bug and is not caught here. `with backend:`
configures it (`DaqError` with the reason on failure), and deactivates and closes it on the way out.

`read()` never raises for bad traffic: bad frames are counted by kind in `Measurement.errors`.
To keep the loop free of per-sample allocation, a backend fills one `Measurement` in place and
returns it: it is valid until the next `read()`; copy what must outlive it (`Measurement.copy`).
A link that is gone for good (a reset connection) is not bad traffic: `failure` says so in one line.
`write()` takes the servo valve command (-1 retract … 1 extend, clipped; NaN is the valve's null);
`set_operating_point(...)` asks the stand's load drive for a shaft speed and a pressure difference.

A backend declares the fault kinds it applies in its own data path (`fault_kinds`, e.g. frame
faults on a bus); `drivers.faults.with_faults` wraps it for the rest and refuses what neither can do.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from plant.errors import OptionError, UserError

if TYPE_CHECKING:
    from collections.abc import Callable

    from drivers.calibration import RigConfig
    from plant.rig import Rig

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
               "error_frame", "decode_error", "bus_error", "bad_timestamp", "clock_jump")
"""Kinds of bad traffic a backend counts (never raised out of `read()`); `bus_error`: the bus itself
failed a receive or a send (a lost connection, a full transmit queue); `bad_timestamp`: a frame
stamped inf or NaN, or out of step with the frames' clock (dropped); `clock_jump`: the frames' clock
stepped and the backend re-synchronised to it (`drivers.can_daq`)."""


class DaqError(UserError):
    """A backend cannot be opened or used: one line naming the interface, channel and cause."""


def no_more_options(backend: str, options: dict) -> None:
    """ValueError naming the first option `drivers.open_daq(backend, ...)` did not take."""
    if options:
        raise OptionError(f"open_daq({backend!r}): unknown option {sorted(options)[0]!r}")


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


class Status(StrEnum):
    """What a lifecycle transition returned (ros2_control's CallbackReturn)."""

    SUCCESS = "success"
    FAILURE = "failure"  # the transition did not happen; `reason` says why in one line


class BackendState(StrEnum):
    """Where a backend is in its lifecycle (ros2_control's primary states)."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


class Pacing(StrEnum):
    """How a run's loop keeps time: as fast as the computer (simulated) or on the wall clock."""

    SIMULATED = "simulated"
    REALTIME = "realtime"


BEFORE_RUN_S = -math.inf
"""The time a backend's reads and writes during `activate` are at: before the run's clock starts, so
that no fault window is open in the handshake."""
READY_STEADY_S = 0.5
"""How long a bus backend's data must have been steady before activation succeeds."""
READY_TIMEOUT_S = 5.0
"""How long a bus backend may take to deliver every channel asked for and the rig's heartbeat."""


@dataclass(frozen=True)
class Readiness:
    """What `activate` waits for: these channels fresh and the rig alive, for `steady_s` in a row
    (on a backend whose data come on the wall clock), within `timeout_s`; `safe_command` is sent
    meanwhile and again by `deactivate`."""

    channels: tuple[str, ...] = ("actuator_stroke_m",)
    safe_command: float = 0.0
    steady_s: float = READY_STEADY_S
    timeout_s: float = READY_TIMEOUT_S

    def unready(self, m: Measurement, period_s: float) -> str:
        """Why `m` is not ready (a channel asked for not fresh within 5 periods, or the rig's heartbeat
        missing), one line; "" when it is."""
        missing = [c for c in self.channels if not m.age_s[CHANNEL_INDEX[c]] < 5 * period_s]
        if m.rig_alive and not missing:
            return ""
        return (f"rig heartbeat {'seen' if m.rig_alive else 'missing'}; stale: {', '.join(missing) or 'none'}")


@dataclass(frozen=True)
class RunSetup:
    """What a run offers a backend to be built from (`DaqBackend.for_run`): each backend takes what it
    needs. `make_rig` builds the simulated rig at the campaign's first operating point; `bus_options`
    are the command line's interface/channel/host/port."""

    config: RigConfig
    period_s: float
    make_rig: Callable[[], Rig] | None = None
    bus_options: dict = field(default_factory=dict)


class DaqBackend(abc.ABC):
    """One DAQ: see the module docstring. Subclasses override the narrow `_on_*`, `_read` and
    `_write` methods; the public methods keep the state."""

    name: ClassVar[str]
    """The backend's name in `drivers.BACKENDS` (the run's metadata, messages)."""
    pacings: ClassVar[frozenset[Pacing]] = frozenset((Pacing.SIMULATED, Pacing.REALTIME))
    """The pacings a loop may use with this backend (a rig on a bus runs on its own clock: real time only)."""
    default_pacing: ClassVar[Pacing] = Pacing.SIMULATED
    fault_kinds: ClassVar[frozenset[str]] = frozenset()
    """Fault kinds (`drivers.faults.FaultKind`) this backend applies in its own data path."""
    no_frames_hint: ClassVar[str] = ""
    """Why frame faults cannot be applied here, for the refusal's line ("" where it has frames)."""

    period_s: float
    """The sensor frames' nominal period."""
    state: BackendState = BackendState.UNCONFIGURED
    reason: str = ""
    """The last failed transition's one-line reason."""
    failure: str = ""
    """Why the backend can no longer serve the run, one line ("" while it can): its link to the rig
    lost ("link lost: …": a reset connection, an interface gone) or its bus trace unwritable ("log
    write failed: …"). Set by `read`/`write`, which never raise; the run stops on it at once."""
    readiness: Readiness = Readiness()

    @classmethod
    def from_options(cls, config, period_s: float, **options) -> DaqBackend:
        """The backend from `drivers.open_daq`'s options (`config` a loaded rig config); ValueError
        naming an option it does not take."""
        raise OptionError(f"open_daq({cls.name!r}): not available")

    @classmethod
    def for_run(cls, setup: RunSetup) -> DaqBackend:
        """The backend for a run (`vdlm-hil run`); DaqError if the setup does not fit it."""
        raise DaqError(f"the {cls.name} backend cannot run a campaign")

    # ------------------------------------------------------------------ the lifecycle
    def configure(self) -> Status:
        """UNCONFIGURED → INACTIVE: load, open, compile, warm up."""
        self._expect(BackendState.UNCONFIGURED, "configure")
        return self._transition(self._on_configure, BackendState.INACTIVE)

    def activate(self, readiness: Readiness = Readiness()) -> Status:
        """INACTIVE → ACTIVE once the readiness handshake succeeds."""
        self._expect(BackendState.INACTIVE, "activate")
        self.readiness = readiness
        return self._transition(lambda: self._on_activate(readiness), BackendState.ACTIVE)

    def deactivate(self) -> Status:
        """ACTIVE → INACTIVE: the safe command out, streams stopped."""
        self._expect(BackendState.ACTIVE, "deactivate")
        return self._transition(self._on_deactivate, BackendState.INACTIVE)

    def close(self) -> Status:
        """Any state → FINALIZED: everything released (again: nothing)."""
        if self.state is BackendState.FINALIZED:
            return Status.SUCCESS
        configured = self.state is not BackendState.UNCONFIGURED
        self.state = BackendState.FINALIZED
        if configured:
            self._on_close()
        return Status.SUCCESS

    def _expect(self, state: BackendState, what: str) -> None:
        if self.state is not state:
            raise RuntimeError(f"{type(self).__name__}.{what}() in state {self.state}, needs {state}")

    def _transition(self, callback, target: BackendState) -> Status:
        try:
            callback()
        except DaqError as exc:
            self.reason = str(exc)
            return Status.FAILURE
        self.state = target
        return Status.SUCCESS

    def _on_configure(self) -> None:
        """Load, open, compile; DaqError (one line) if that cannot be done."""

    def _on_activate(self, readiness: Readiness) -> None:
        """The handshake: by default one read, ready or DaqError (backends whose data are there at once)."""
        why = readiness.unready(self._read(BEFORE_RUN_S, self.period_s), self.period_s)
        if why:
            raise DaqError(f"the rig is not ready: {why}")

    def _on_deactivate(self) -> None:
        """The safe command out."""

    def _on_close(self) -> None:
        """Release what `_on_configure` took."""

    # ------------------------------------------------------------------ the period
    def read(self, t_s: float, period_s: float) -> Measurement:
        """The latest measurement at the caller's time t_s [s] of a period period_s [s] long (the same
        object every call, updated in place)."""
        return self._read(t_s, period_s)

    def write(self, t_s: float, period_s: float, valve_command: float) -> None:
        """Send the servo valve command for the period starting at t_s [s]."""
        self._write(t_s, period_s, valve_command)

    @abc.abstractmethod
    def _read(self, t_s: float, period_s: float) -> Measurement: ...

    @abc.abstractmethod
    def _write(self, t_s: float, period_s: float, valve_command: float) -> None: ...

    @abc.abstractmethod
    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        """Ask the stand's load drive for a shaft speed and a motor pressure difference."""

    # ------------------------------------------------------------------ what a run records
    @property
    def bus_info(self) -> dict | None:
        """The bus for the run's metadata (interface, channel, options); None without one."""
        return None

    def start_trace(self, folder: Path) -> Path | None:
        """Record the raw traffic into `folder` from now on where the backend has any; the file or None."""
        return None

    def apply_faults(self, faults, on_event) -> None:
        """Apply these faults (all of kinds in `fault_kinds`) in the backend's own data path, their
        windows on the time passed to `read`/`write`; before `configure`."""
        if faults:
            raise DaqError(f"the {self.name} backend applies no faults itself")

    def __enter__(self):
        if self.state is BackendState.UNCONFIGURED and self.configure() is not Status.SUCCESS:
            raise DaqError(self.reason)
        return self

    def __exit__(self, *exc) -> None:
        if self.state is BackendState.ACTIVE:
            self.deactivate()
        self.close()
