"""I/O only: the DAQ interface, CAN, simulated DAQ and the rig emulator node.

The backends are found by name, as python-can finds its interfaces (`can.Bus(interface=...)`):
`BACKENDS` maps each name to its class, imported when asked for (`backend_class`), so that a command
that needs none does not load python-can or the rig.

`open_daq(backend, **options)` builds one from options (configure it, or use it in `with`):

- `open_daq("sim", rig=None, config=..., params=..., period_s=1e-3)` — the simulated rig in-process
  (`SimDaq`); without `rig`, one is built at `configure` from the parameter file and the rig config's
  [node] (speed, Δp, seed);
- `open_daq("can", interface=None, channel=None, config=..., trace_path=None, period_s=1e-3, **bus_options)`
  — the rig's DAQ on a python-can bus (`CanDaq`); without `interface`, interface, channel and bus
  options are the rig config's [bus] (drivers/rigs/sim.toml: the rig node's socketcand server on
  127.0.0.1:29536); with it, only the options given here go to python-can;
- `open_daq("virtual", rig=None, config=..., params=..., period_s=1e-3)` — the rig node and the `can`
  backend on an in-process python-can `virtual` bus in simulated time (`VirtualRigDaq`);
- `open_daq("replay", path=..., config=..., period_s=1e-3)` — a recorded trace (`ReplayDaq`).

A run builds its backend with `backend_class(name).for_run(RunSetup(...))` instead: each backend takes
from the run's setup what it needs. `config` is a rig config file (default drivers/rigs/sim.toml) or a loaded
`RigConfig`; its calibration is applied in every backend. A bus or file that cannot be opened is a
FAILURE of `configure` with a one-line reason (`DaqError` from `with`); a bad config raises
`plant.parameters.ParameterError` (one line); an unknown backend or option `plant.errors.OptionError` (one line).
"""

from __future__ import annotations

import importlib

from plant.errors import OptionError

BACKENDS = {
    "sim": "drivers.sim:SimDaq",
    "can": "drivers.can_daq:CanDaq",
    "virtual": "drivers.virtual_rig:VirtualRigDaq",
    "replay": "drivers.replay:ReplayDaq",
}
"""Backend name → `module:class` of its `drivers.daq.DaqBackend`."""
RUN_BACKENDS = ("sim", "virtual", "can")
"""The backends a campaign runs on (`DaqBackend.for_run`); replay plays a recording back."""


def backend_class(name: str):
    """The `drivers.daq.DaqBackend` subclass registered as `name`; OptionError naming the known ones."""
    if name not in BACKENDS:
        raise OptionError(f"unknown DAQ backend {name!r} (expected one of {', '.join(BACKENDS)})")
    module, _, cls = BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), cls)


def open_daq(backend: str, **options):
    """A `drivers.daq.DaqBackend` by name, not yet configured (`DaqBackend.from_options`); see the
    module docstring for each backend's options."""
    from drivers.calibration import SIM_RIG, RigConfig, load_rig_config

    cls = backend_class(backend)
    config = options.pop("config", SIM_RIG)
    config = config if isinstance(config, RigConfig) else load_rig_config(config)
    return cls.from_options(config, options.pop("period_s", config.node.period_s), **options)
