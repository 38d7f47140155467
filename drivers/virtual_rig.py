"""The `virtual` backend: the rig emulator node and the application's `can` backend on one in-process
python-can `virtual` bus, the node ticked by the application's writes on a simulated clock.

Every frame goes the real way (cantools encoding, counters, checksums, python-can's bus, the
`can` backend's decoding, ages and heartbeat), but in simulated time: one `write()` sends the
command and then ticks the node one period later, so a run is as fast as the computer and the same
every time. That makes frame faults (`drivers.faults.FaultyBus` on the node's side) deterministic;
`stop_rig` stops ticking the node (no frames, no heartbeat, the rig held where it was).
"""

from __future__ import annotations

import itertools
from dataclasses import replace

import can

from drivers.can_daq import CanDaq
from drivers.daq import DaqBackend, Measurement
from drivers.faults import FaultWindows, FaultyBus
from drivers.rig_node import RigNode

_channels = itertools.count()


class VirtualRigDaq(DaqBackend):
    """See the module docstring; `node` (and `node.rig`) stay reachable for tests."""

    def __init__(self, rig, settings, period_s: float = 1e-3, calibration=None, faults=(), on_event=None):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = period_s
        self.clock_s = 0.0  # k·period after k writes (a product, not a running sum: no drift)
        self._k = 0
        self.interface, self.channel = "virtual", f"vdlm-virtual-{next(_channels)}"
        faults = tuple(faults)
        self._stops = FaultWindows(faults, frozenset(("stop_rig",)), on_event)
        node_bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        self.bus = FaultyBus(node_bus, faults, lambda: self.clock_s, side="send", on_event=on_event)
        self.node = RigNode(self.bus, rig, replace(settings, period_s=period_s))
        self.daq = CanDaq("virtual", self.channel, period_s=period_s, calibration=calibration,
                          clock=lambda: self.clock_s, preserve_timestamps=True)
        self.node.tick(self.clock_s)  # the first frames and heartbeat: data for the first read

    @property
    def measurement(self) -> Measurement:
        return self.daq.measurement

    def read(self) -> Measurement:
        return self.daq.read()

    def write(self, valve_command: float) -> None:
        self.daq.write(valve_command)
        self._k += 1
        self.clock_s = self._k * self.period_s
        if not self._stops.update(self.clock_s):
            self.node.tick(self.clock_s)
        else:
            self.bus.pump()

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        self.daq.set_operating_point(speed_rpm, delta_p_pa)

    def close(self) -> None:
        self.daq.close()
        self.bus.shutdown()
