"""I/O only: the DAQ interface, CAN, simulated DAQ and the rig emulator node.

`open_daq(backend, **options)` is the one way in for the application:

- `open_daq("sim", rig=None, config=..., params=..., period_s=1e-3)` — the simulated rig in-process
  (`SimDaq`); without `rig`, one is built from the parameter file and the rig config's [node]
  (speed, Δp, seed);
- `open_daq("can", interface=None, channel=None, config=..., trace_path=None, period_s=1e-3, **bus_options)`
  — the rig's DAQ on a python-can bus (`CanDaq`); without `interface`, interface, channel and bus
  options are the rig config's [bus] (drivers/rigs/sim.toml: the rig node's socketcand server on
  127.0.0.1:29536); with it, only the options given here go to python-can;
- `open_daq("virtual", rig=None, config=..., params=..., period_s=1e-3, faults=(), on_event=None)` — the
  rig node and the `can` backend on an in-process python-can `virtual` bus in simulated time
  (`VirtualRigDaq`), with the node's frame faults (`drivers.faults`);
- `open_daq("replay", path=..., config=..., period_s=1e-3)` — a recorded trace (`ReplayDaq`).

`config` is a rig config file (default drivers/rigs/sim.toml) or a loaded `RigConfig`; its calibration is
applied in every backend. A bus or file that cannot be opened raises `DaqError` (one line); a bad
config raises `plant.parameters.ParameterError` (one line).
"""

from __future__ import annotations

from plant.errors import OptionError

BACKENDS = ("sim", "can", "virtual", "replay")


def open_daq(backend: str, **options):
    """A `drivers.daq.DaqBackend` by name; see the module docstring for each backend's options."""
    from drivers.calibration import SIM_RIG, RigConfig, load_rig_config

    config = options.pop("config", SIM_RIG)
    config = config if isinstance(config, RigConfig) else load_rig_config(config)
    period_s = options.pop("period_s", config.node.period_s)
    if backend in ("sim", "virtual"):
        rig = options.pop("rig", None)
        params = options.pop("params", None)
        faults, on_event = (options.pop("faults", ()), options.pop("on_event", None)) if backend == "virtual" else ((), None)
        _no_more(backend, options)
        if rig is None:
            from plant.parameters import DEFAULT_PARAMETER_FILE, load_prototype
            from plant.rig import Rig

            n = config.node
            rig = Rig(load_prototype(params or DEFAULT_PARAMETER_FILE), n.speed_rpm, n.delta_p_pa, seed=n.seed,
                      as_built=config.as_built)
        if backend == "virtual":
            from drivers.virtual_rig import VirtualRigDaq

            return VirtualRigDaq(rig, config.node, period_s, config.calibration, faults, on_event)
        from drivers.sim import SimDaq

        return SimDaq(rig, period_s, config.calibration)
    if backend == "can":
        from drivers.can_daq import CanDaq

        bus = dict(config.bus_options) if options.get("interface") is None else {}
        interface = options.pop("interface", None) or config.bus["interface"]
        channel = options.pop("channel", None) or config.bus["channel"]
        bus.update(options)
        return CanDaq(interface, channel, period_s=period_s, calibration=config.calibration, **bus)
    if backend == "replay":
        from drivers.replay import ReplayDaq

        if "path" not in options:
            raise OptionError("open_daq('replay'): needs path= (a recorded CAN trace)")
        path = options.pop("path")
        _no_more(backend, options)
        return ReplayDaq(path, period_s=period_s, calibration=config.calibration)
    raise OptionError(f"unknown DAQ backend {backend!r} (expected one of {', '.join(BACKENDS)})")


def _no_more(backend: str, options: dict) -> None:
    if options:
        raise OptionError(f"open_daq({backend!r}): unknown option {sorted(options)[0]!r}")
