"""The `virtual` backend: the rig emulator node and the application's `can` backend on one in-process
python-can `virtual` bus, the node ticked on a simulated clock that the caller's `read` times drive.

Every frame goes the real way (cantools encoding, counters, checksums, python-can's bus, the
`can` backend's decoding, ages and heartbeat), but in simulated time: `write(t_s, …)` sends the
command stamped t_s, and the next `read(t_s', …)` ticks the node at t_s' (one rig period: the rig
stepped, its frames sent) before the `can` backend takes them, so a run is as fast as the computer
and the same every time. That makes frame faults (`drivers.faults.FaultyBus` on the node's side)
deterministic; the plant faults change the node's rig (`RigNode`); `stop_rig` stops ticking the node (no frames, no heartbeat, the rig held where it was).

Lifecycle: `configure` builds the rig (when given a factory), warms its kernels, opens the bus and
ticks the node once, one period before the run's clock starts (its first frames and heartbeat);
`activate` checks that reading; `deactivate` sends the safe command; `close` releases the bus.
"""

from __future__ import annotations

import copy
import itertools
from dataclasses import replace

import can

from drivers.can_daq import CanDaq
from drivers.daq import DaqBackend, DaqError, Measurement, RunSetup, Status, no_more_options
from drivers.faults import FRAME_KINDS, PLANT_KINDS, FaultKind, FaultWindows, FaultyBus, PlantFaults
from drivers.rig_node import RigNode
from drivers.sim import simulated_rig_factory
from plant.rig import Rig

_channels = itertools.count()


class VirtualRigDaq(DaqBackend):
    """See the module docstring; `node` (and `node.rig`) stay reachable for tests."""

    name = "virtual"
    fault_kinds = FRAME_KINDS | PLANT_KINDS | {FaultKind.STOP_RIG}

    def __init__(self, rig, settings, period_s: float = 1e-3, calibration=None):
        """`rig`: the rig, or a function that builds it at `configure`; `settings`: the node's
        (`drivers.calibration.NodeSettings`)."""
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = period_s
        self._rig = rig
        self._settings = replace(settings, period_s=period_s)
        self._calibration = calibration
        self._faults, self._on_fault = (), None
        self.clock_s = -period_s  # the simulated clock: the node's first tick, before the run's clock starts
        self._pending = False  # a command was written since the node's last tick
        self.interface, self.channel = "virtual", f"vdlm-virtual-{next(_channels)}"
        self.node: RigNode | None = None
        self.daq = CanDaq("virtual", self.channel, period_s=period_s, calibration=calibration,
                          clock=lambda: self.clock_s, preserve_timestamps=True)

    @classmethod
    def from_options(cls, config, period_s: float, *, rig=None, params=None, **options) -> VirtualRigDaq:
        no_more_options(cls.name, options)
        return cls(rig or simulated_rig_factory(config, params), config.node, period_s, config.calibration)

    @classmethod
    def for_run(cls, setup: RunSetup) -> VirtualRigDaq:
        if setup.bus_options:
            raise DaqError(f"--{sorted(setup.bus_options)[0]}: the {cls.name} backend's bus is in-process "
                           "(use --backend can)")
        return cls(setup.make_rig, setup.config.node, setup.period_s, setup.config.calibration)

    @property
    def measurement(self) -> Measurement:
        return self.daq.measurement

    @property
    def bus_info(self) -> dict:
        return {"interface": self.interface, "channel": self.channel}

    @property
    def failure(self) -> str:
        return self.daq.failure

    def apply_faults(self, faults, on_event) -> None:
        self._faults, self._on_fault = tuple(faults), on_event

    def _on_configure(self) -> None:
        rig = self._rig if isinstance(self._rig, Rig) else self._rig()
        copy.deepcopy(rig).step(0.0, self.period_s)  # loads the compiled kernels off the schedule
        self._stops = FaultWindows(self._faults, frozenset((FaultKind.STOP_RIG,)), self._on_fault)
        node_bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        self.bus = FaultyBus(node_bus, self._faults, lambda: self.clock_s, side="send", on_event=self._on_fault)
        self.node = RigNode(self.bus, rig, self._settings, plant_faults=PlantFaults(self._faults, self._on_fault))
        if self.daq.configure() is not Status.SUCCESS:
            self.bus.shutdown()
            raise DaqError(self.daq.reason)
        self.node.tick(self.clock_s)

    def _on_deactivate(self) -> None:
        self.daq.write(self.clock_s, self.period_s, self.readiness.safe_command)

    def _on_close(self) -> None:
        self.daq.close()
        self.bus.shutdown()

    def _read(self, t_s: float, period_s: float) -> Measurement:
        if self._pending:
            self._pending = False
            self.clock_s = t_s
            if not self._stops.update(t_s):
                self.node.tick(t_s)
            else:
                self.bus.pump()
        return self.daq.read(t_s, period_s)

    def _write(self, t_s: float, period_s: float, valve_command: float) -> None:
        self.clock_s = t_s
        self.daq.write(t_s, period_s, valve_command)
        self._pending = True

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        self.daq.set_operating_point(speed_rpm, delta_p_pa)
