"""The parameters `vdlm-hil identify` may fit, their allowed ranges, and the rig's sensor offsets it
fits beside them.

A parameter of the file is named by its key (`theta8_rad`, `mu_plain`, …); its range is its BASE
value ± `span` (`relative`: ± that share of it), clipped to `lower`/`upper` where the physics
ends, and `scale` is the size of change the solver and the singular values measure it in. The
default set is what the paper leaves open and a rig decides: the geometry angles and TDC, the DAM's
pin and seal friction, the valve timing (the closing angles, which set the closed windows), the dead
volume, the oil's bulk modulus and air fraction.

The sensor terms are the rig's, not the model's (they are reported, never written to the file):
the Hall sensor's reading error at 100 % and its change per metre of stroke (the datasheet's ±1 mm
is ~0.5 kN of holding force at 22 MPa), the LVDT's offset and gain (a systematic 5 µm over 1728 bins
of travel would otherwise bend the geometry), the cylinder transducer's offset.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from plant.parameters import Prototype
from vdlm_hil.identify.targets import IdentifyError

DEGREE = math.pi / 180


@dataclass(frozen=True)
class FreeSpec:
    """One parameter the fit may move: where it lives and how far."""

    name: str
    section: str  # the parameter file's section, or "sensors offset" for the rig's sensor terms
    span: float  # half-width of the range about BASE (a share of BASE when `relative`)
    scale: float  # the solver's unit of change (same units as the parameter, or a share of BASE when `relative`)
    unit: str
    what: str
    relative: bool = False
    lower: float = -math.inf
    upper: float = math.inf

    @property
    def in_file(self) -> bool:
        return self.section != SENSOR_SECTION

    def bounds(self, base: float) -> tuple[float, float]:
        half = self.span * (abs(base) if self.relative else 1.0)
        return max(base - half, self.lower), min(base + half, self.upper)

    def step(self, base: float) -> float:
        return self.scale * (abs(base) if self.relative else 1.0)


SENSOR_SECTION = "sensors offset"
SPECS = {s.name: s for s in (
    FreeSpec("theta8_rad", "geometry", 0.05, 2e-3, "rad", "angle of L8 (DAM link I's ground pivot)"),
    FreeSpec("theta12_full_rad", "geometry", 0.05, 2e-3, "rad", "angle of L12 at 100 %"),
    FreeSpec("tdc_x_m", "geometry", 2e-3, 1e-4, "m", "top dead centre of the wrist pin, x"),
    FreeSpec("tdc_y_m", "geometry", 2e-3, 1e-4, "m", "top dead centre of the wrist pin, y"),
    FreeSpec("ring_offset_rad", "geometry", 0.1, 2e-3, "rad", "L13's angle from L12 (the actuator's joint on the ring)"),
    FreeSpec("mu_plain", "dynamics", 10.0, 0.1, "1", "friction coefficient of the DAM's plain pins (lubricated steel "
             "0.005 … dry 0.15)", True, 0.005, 0.15),
    FreeSpec("mu_seal", "dynamics", 10.0, 0.1, "1", "O-ring friction coefficient, actuators and pistons (0.05 … 1)", True,
             0.05, 1.0),
    FreeSpec("mu_needle", "dynamics", 10.0, 0.1, "1", "friction coefficient of the main linkage's needle bearings "
             "(0.001 … 0.01)", True, 0.001, 0.01),
    FreeSpec("inlet_close_rad", "cylinder", 10 * DEGREE, 0.5 * DEGREE, "rad", "inlet closed (stroke phase)"),
    FreeSpec("outlet_close_rad", "cylinder", 10 * DEGREE, 0.5 * DEGREE, "rad", "outlet closed (stroke phase)"),
    FreeSpec("inlet_open_rad", "cylinder", 5 * DEGREE, 0.5 * DEGREE, "rad", "inlet starts opening (stroke phase)"),
    FreeSpec("outlet_open_rad", "cylinder", 5 * DEGREE, 0.5 * DEGREE, "rad", "outlet starts opening (stroke phase)"),
    FreeSpec("valve_ramp_rad", "cylinder", 0.5, 0.05, "rad", "each port's opening or closing ramp", True, 2 * DEGREE),
    FreeSpec("dead_volume_m3", "cylinder", 0.6, 0.05, "m³", "cylinder volume at the 100 % TDC", True),
    FreeSpec("oil_bulk_modulus_pa", "cylinder", 0.4, 0.03, "Pa", "bulk modulus of air-free oil", True),
    FreeSpec("air_fraction", "cylinder", 0.9, 0.1, "1", "entrained air at atmospheric pressure", True, 1e-5, 0.1),
    FreeSpec("hall_offset_m", SENSOR_SECTION, 1e-3, 5e-5, "m", "the Hall sensor's reading minus the true stroke, at 100 %"),
    FreeSpec("hall_slope", SENSOR_SECTION, 0.02, 1e-3, "1", "the Hall sensor's error per metre of stroke beyond 100 %"),
    FreeSpec("lvdt_offset_m", SENSOR_SECTION, 1e-4, 5e-6, "m", "the LVDT's reading minus the true piston travel, at TDC"),
    FreeSpec("lvdt_gain", SENSOR_SECTION, 0.01, 5e-4, "1", "the LVDT's error per metre of piston travel"),
    FreeSpec("cylinder_offset_pa", SENSOR_SECTION, 5e5, 2e4, "Pa", "the cylinder transducer's reading minus the true pressure"),
)}
DEFAULT_FREE = ("theta8_rad", "theta12_full_rad", "tdc_x_m", "tdc_y_m", "mu_plain", "mu_seal", "inlet_close_rad",
                "outlet_close_rad", "dead_volume_m3", "oil_bulk_modulus_pa", "air_fraction")
"""What the fit moves unless `--free` says otherwise (the sensor terms are always fitted)."""
SENSOR_TERMS = tuple(name for name, s in SPECS.items() if not s.in_file)


def parse_free(text: str | None) -> tuple[str, ...]:
    """`--free NAME,…` as names; `IdentifyError` naming the first unknown one (and what is known)."""
    if text is None:
        return DEFAULT_FREE
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise IdentifyError("--free: give at least one parameter name")
    known = [n for n, s in SPECS.items() if s.in_file]
    for name in names:
        if name not in known:
            raise IdentifyError(f"--free {name}: not a parameter identify can fit (known: {', '.join(known)})")
    if len(set(names)) != len(names):
        raise IdentifyError(f"--free: a name given twice in {text!r}")
    return names


def base_value(proto: Prototype, name: str) -> float:
    spec = SPECS[name]
    return float(getattr(getattr(proto, spec.section), name)) if spec.in_file else 0.0


def with_values(proto: Prototype, values: dict[str, float]) -> Prototype:
    """The prototype with the file's parameters among `values` replaced (sensor terms ignored)."""
    sections: dict[str, dict[str, float]] = {}
    for name, value in values.items():
        spec = SPECS[name]
        if spec.in_file:
            sections.setdefault(spec.section, {})[name] = float(value)
    return dataclasses.replace(proto, **{sec: dataclasses.replace(getattr(proto, sec), **changes)
                                         for sec, changes in sections.items()})
