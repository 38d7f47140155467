"""Valid parameter files that are not the shipped one, for the tests that a run and its comparison
hold for any of them: each is the shipped plant/prototype.toml with a few values changed (the
geometry's angles and top dead centre, the DAM's friction, the valve timing, the dead volume and the
oil's bulk modulus), written to a folder. The changes are relative to the shipped values, so they
follow the shipped file when it is re-identified."""

import math
import re
from pathlib import Path

from plant.parameters import DEFAULT_PARAMETER_FILE

VARIANTS = {
    # issue 21's three files: each compared FAIL against itself, or failed its own criteria, before
    "theta8": {"theta8_rad": lambda v: v + 0.015},  # a geometry angle: 100 % force -2.7 kN, 50 % near the end stop
    "tdc_y": {"tdc_y_m": lambda v: v + 0.0006},  # the top dead centre: a small 100 % force (-0.8 kN)
    "inlet_early": {"inlet_close_rad": lambda v: v - math.radians(5)},  # valve timing: a longer closed window
    # the DAM's friction, the chambers: what identification fits
    "friction": {"mu_plain": lambda v: 2 * v, "mu_seal": lambda v: 1.5 * v},
    "volume": {"dead_volume_m3": lambda v: 1.45 * v, "oil_bulk_modulus_pa": lambda v: 0.81 * v},
    "theta12_air": {"theta12_full_rad": lambda v: v - 0.01, "air_fraction": lambda v: 2 * v},
}


def write_variant(name: str, folder: Path) -> Path:
    """The shipped parameter file with the variant's values changed, as folder/<name>.toml."""
    text = Path(DEFAULT_PARAMETER_FILE).read_text(encoding="utf-8")
    for key, change in VARIANTS[name].items():
        pattern = rf"^({key}\s*=\s*)([-+0-9.eE]+)"
        value = float(re.search(pattern, text, re.M).group(2))
        text = re.sub(pattern, lambda m: m.group(1) + repr(change(value)), text, count=1, flags=re.M)
    path = Path(folder) / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path
