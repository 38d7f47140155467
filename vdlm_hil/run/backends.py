"""A run's backend: found by name in the registry (`drivers.BACKENDS`, as python-can's
`can.Bus(interface=...)`), built from the run's setup, its faults sorted into the layers that apply
them (`drivers.faults.with_faults`), and what its activation waits for.

Each backend class says what it needs and allows: `for_run(RunSetup)` takes the rig factory or the
bus options, `pacings` the pacings it runs under (a rig on a bus runs on its own clock: real time
only), `default_pacing`, `fault_kinds`. Nothing here names a backend.
"""

from __future__ import annotations

from drivers.daq import DaqBackend, Pacing, Readiness, RunSetup
from plant.errors import OptionError


def run_pacing(backend: str, pacing: str | None) -> Pacing:
    """The run's pacing: the one asked for if the backend allows it, else its default; ValueError (one line)."""
    from drivers import backend_class

    cls = backend_class(backend)
    chosen = Pacing(pacing) if pacing else cls.default_pacing
    if chosen not in cls.pacings:
        allowed = ", ".join(sorted(cls.pacings))
        raise OptionError(f"--pacing {chosen}: the {backend} backend runs {allowed} only "
                         "(a rig on a bus runs on its own clock; simulated time needs the sim or virtual backend)")
    return chosen


def open_run_backend(backend: str, setup: RunSetup, faults, on_fault) -> DaqBackend:
    """The run's backend (not yet configured) with its faults; DaqError or FaultError (one line) if
    the setup or a fault does not fit it."""
    from drivers import backend_class
    from drivers.faults import with_faults

    return with_faults(backend_class(backend).for_run(setup), faults, on_fault)


def run_readiness(campaign) -> Readiness:
    """What activation waits for: the channels the controller and the safety need fresh, the rig
    alive (steady for `drivers.daq.READY_STEADY_S`, within `READY_TIMEOUT_S` on a bus); the
    campaign's safe valve command meanwhile."""
    from vdlm_hil.run.safety import CONTROL_CHANNELS

    return Readiness(CONTROL_CHANNELS, campaign.safety.safe_valve_command)
