"""The `sim` backend: the simulated rig (`plant.rig.Rig`) in-process, no bus.

Each `write(t_s, period_s, command)` applies the valve command and advances the rig by period_s, so
a loop that reads, computes and writes once per period runs the rig in step with itself, in
simulated time as fast as the computer allows or paced to the wall clock by the caller. Readings go
through the rig's sensor models and the nominal calibration, as frames from the real DAQ would.

Lifecycle: `configure` builds the rig (when given a factory) and loads its compiled kernels by
stepping a copy once (~10 ms, off the loop's schedule); `activate` checks the first reading;
`deactivate` applies the safe command for one period (as a bus backend sends it once). Faults: the plant faults
(`drivers.faults.PLANT_KINDS`) on the rig, no frame faults (no frames); the value faults of
`drivers.faults.FaultyDaq` apply.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np

from drivers.faults import PLANT_KINDS, PlantFaults
from drivers.daq import CHANNELS, DaqBackend, DaqError, Measurement, RunSetup, no_more_options
from plant.rig import Rig


def simulated_rig_factory(config, params=None) -> Callable[[], Rig]:
    """A function building the simulated rig of a rig config (its [node] speed, Δp and seed, its
    [as_built]) from a parameter file (default: the package's)."""
    def make_rig():
        from plant.parameters import DEFAULT_PARAMETER_FILE, load_prototype

        n = config.node
        return Rig(load_prototype(params or DEFAULT_PARAMETER_FILE), n.speed_rpm, n.delta_p_pa, seed=n.seed,
                   as_built=config.as_built)
    return make_rig


class SimDaq(DaqBackend):
    """The in-process simulated rig behind the DAQ interface; `rig` stays reachable for tests."""

    name = "sim"
    fault_kinds = PLANT_KINDS
    no_frames_hint = "the sim backend has no frames (use --backend virtual)"

    def __init__(self, rig: Rig | Callable[[], Rig], period_s: float = 1e-3, calibration=None):
        """`rig`: the rig, or a function that builds it at `configure`; `calibration`: a rig config's
        (`drivers.calibration.Calibration`), applied after the nominal calibration as the `can`
        backend applies it after the DBC's conversion."""
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self._make_rig = None if isinstance(rig, Rig) else rig
        self.rig: Rig | None = rig if isinstance(rig, Rig) else None
        self.calibration = None if calibration is None or calibration.is_identity else calibration
        self.period_s = period_s
        self.measurement = Measurement(rig_alive=True)
        self._plant = PlantFaults(())

    def apply_faults(self, faults, on_event) -> None:
        self._plant = PlantFaults(faults, on_event)

    @classmethod
    def from_options(cls, config, period_s: float, *, rig=None, params=None, **options) -> SimDaq:
        no_more_options(cls.name, options)
        return cls(rig or simulated_rig_factory(config, params), period_s, config.calibration)

    @classmethod
    def for_run(cls, setup: RunSetup) -> SimDaq:
        if setup.bus_options:
            raise DaqError(f"--{sorted(setup.bus_options)[0]}: the {cls.name} backend has no bus (use --backend can)")
        return cls(setup.make_rig, setup.period_s, setup.config.calibration)

    def _on_configure(self) -> None:
        if self.rig is None:
            self.rig = self._make_rig()
        copy.deepcopy(self.rig).step(0.0, self.period_s)  # loads the compiled kernels off the schedule

    def _on_deactivate(self) -> None:
        self._write(self.rig.t, self.period_s, self.readiness.safe_command)

    def _read(self, t_s: float, period_s: float) -> Measurement:
        m = self.measurement
        if self.rig.t == m.t_s:  # no new sample since the last read (the activation's, say): the same one
            return m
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

    def _write(self, t_s: float, period_s: float, valve_command: float) -> None:
        if self._plant:
            self._plant.apply(self.rig, t_s)
        self.rig.step(float(np.clip(valve_command, -1.0, 1.0)), period_s)

    def set_operating_point(self, speed_rpm: float, delta_p_pa: float) -> None:
        self.rig.set_operating_point(speed_rpm, delta_p_pa)
