"""The `sim` backend: the simulated rig (`plant.rig.Rig`) in-process, no bus.

Each `write()` applies the valve command and advances the rig by one period, so a loop that reads,
computes and writes once per period runs the rig in step with itself, in simulated time as fast as
the computer allows or paced to the wall clock by the caller. Readings go through the rig's sensor
models and the nominal calibration, as frames from the real DAQ would.
"""

from __future__ import annotations

import numpy as np

from drivers.daq import CHANNELS, DaqBackend, Measurement
from plant.rig import Rig


class SimDaq(DaqBackend):
    """The in-process simulated rig behind the DAQ interface; `rig` stays reachable for tests."""

    def __init__(self, rig: Rig, period_s: float = 1e-3, calibration=None):
        """`calibration`: a rig config's (`drivers.calibration.Calibration`), applied after the nominal
        calibration as the `can` backend applies it after the DBC's conversion."""
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.rig = rig
        self.calibration = None if calibration is None or calibration.is_identity else calibration
        self.period_s = period_s
        self.measurement = Measurement(rig_alive=True)

    def read(self) -> Measurement:
        m = self.measurement
        si = self.rig.suite.to_si(self.rig.sensors())
        m.t_s = si.t_s
        for k, name in enumerate(CHANNELS):
            m.values[k] = getattr(si, name)
        m.age_s[:] = 0.0
        m.fresh[:] = True
        m.fresh[-1] = not np.isnan(m.values[-1])  # the encoder's speed needs a second sample
        if self.calibration is not None:
            self.calibration.apply_all(m.values)
        return m

    def write(self, valve_command: float) -> None:
        self.rig.step(float(np.clip(valve_command, -1.0, 1.0)), self.period_s)

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        self.rig.set_operating_point(speed_rpm, delta_p_pa)
