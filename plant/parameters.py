"""The prototype's parameters: loaded from a TOML file into frozen dataclasses in SI units.

Every value of the file carries its source as a comment (`# paper: ...` or `# assumed: ...`).
A wrong, missing or unknown key raises `ParameterError` with one line naming file, key and problem.

Each number must also lie in its physical range: what a hydraulic motor of this kind, its
servo circuit, its oil and its sensors can be, not the prototype's values give or take a little
(the ranges are wide on purpose: another prototype, or a geometry identified anew, must load).
A piston of 3 km, a density of 1 kg/m³ or a friction coefficient of 3 is a typing error, refused
before the model is built from it. The ranges, and why each bound:

    lengths of the motor's parts          (0, 1] m       a bench-sized LSHT motor is well under a metre
    piston bore, pins, seals, journals    (0, 0.5] m     the largest radial-piston motors' bores are ~0.25 m
    the DAM actuator's lengths            (0, 2] m
    angles                                [-2π, 2π] rad  one turn either way (valve phases: [-2π, 4π])
    masses                                (0, 1000] kg;  inertias (0, 100] kg·m²
    pistons, lobes                        1 ... 24;     actuators 1 ... 8
    friction coefficients                 (0, 1]         lubricated steel pins and O-rings: 0.001 ... 0.5
    pressures (supply, ratings, ranges)   (0, 1e8] Pa    100 MPa: beyond the strongest hydraulics (70 MPa)
    low pressures (tank, case, cracking)  [0, 1e7] Pa;  atmosphere [5e4, 1.1e5] Pa (sea level to 5500 m)
    oil density                           [600, 1300] kg/m³ (mineral oils ~870, water glycol 1080, phosphate ester 1150)
    oil bulk modulus                      [1e8, 5e9] Pa  (mineral oils 1.4 ... 1.8 GPa, water 2.2 GPa)
    polytropic index of the air           [1, 1.67]      isothermal ... monatomic adiabatic
    volumes                               (0, 0.01] m³;  port and valve areas (0, 0.01] m²
    flows                                 (0, 0.1] m³/s  6000 l/min
    a seal's Young's modulus              [1e5, 1e10] Pa (elastomers 1 ... 100 MPa, PTFE 0.5 GPa)
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from plant.errors import UserError

DEFAULT_PARAMETER_FILE = Path(__file__).with_name("prototype.toml")


class ParameterError(UserError, ValueError):
    """A parameter file that cannot be used; the message is one line: file, key, problem."""


def _sign(value: float) -> str | None:
    return None if value in (-1, 1) else "must be +1 or -1"


def _fraction(value: float) -> str | None:
    return None if 0 < value < 1 else "must lie strictly between 0 and 1"


def _bit_count(value: float) -> str | None:
    return None if 1 <= value <= 32 else "must lie between 1 and 32"


def _upto(high: float, unit: str, low: float = 0.0, closed: bool = False):
    """A check for a value in (low, high] (or [low, high] when `closed`), the module docstring's
    physical ranges; the message of a value at or below `low` keeps the plain "must be > 0"."""
    def check(value: float) -> str | None:
        if value < low or (value == low and not closed):
            return f"must be {'>=' if closed else '>'} {low:g}"
        return None if value <= high else f"must be at most {high:g} {unit} (a physical range: plant/parameters.py)"
    return check


def _between(low: float, high: float, unit: str):
    """A check for a value in [low, high] (see `_upto`)."""
    def check(value: float) -> str | None:
        return None if low <= value <= high else f"must lie in [{low:g}, {high:g}] {unit} (a physical range: plant/parameters.py)"
    return check


TURN = 2.0 * math.pi
_LENGTH = _upto(1.0, "m")  # a part of the motor
_SMALL_LENGTH = _upto(0.5, "m")  # a bore, a pin, a seal, a journal
_ACTUATOR_LENGTH = _upto(2.0, "m")
_ANGLE = _between(-TURN, TURN, "rad")
_PHASE = _between(-TURN, 2.0 * TURN, "rad")  # a valve port's stroke phase
_OFFSET = _between(-1.0, 1.0, "m")  # a point of the module frame
_MASS = _upto(1000.0, "kg")
_INERTIA = _upto(100.0, "kg·m²")
_COUNT = _between(1, 24, "")
_FRICTION = _upto(1.0, "")
_PRESSURE = _upto(1e8, "Pa")
_LOW_PRESSURE = _upto(1e7, "Pa", closed=True)
_VOLUME = _upto(0.01, "m³")
_AREA = _upto(0.01, "m²")
_FLOW = _upto(0.1, "m³/s")


def _check(check=None, integer: bool = False):
    """Field metadata: a validity check returning an error text or None, and whether an int is required."""
    return field(metadata={"check": check, "integer": integer})


@dataclass(frozen=True)
class Motor:
    """Motor-level data (paper Table 1, §2.6)."""

    n_pistons: int = _check(_COUNT, integer=True)
    n_lobes: int = _check(_COUNT, integer=True)
    piston_diameter_m: float = _check(_SMALL_LENGTH)
    stroke_max_m: float = _check(_SMALL_LENGTH)
    l14_full_m: float = _check(_ACTUATOR_LENGTH)
    l14_half_m: float = _check(_ACTUATOR_LENGTH)
    l14_min_m: float = _check(_ACTUATOR_LENGTH)
    l14_max_m: float = _check(_ACTUATOR_LENGTH)

    @property
    def piston_area_m2(self) -> float:
        return math.pi / 4.0 * self.piston_diameter_m**2

    @property
    def displacement_full_m3(self) -> float:
        """Volumetric displacement per revolution at 100 %: pistons × lobes × area × stroke."""
        return self.n_pistons * self.n_lobes * self.piston_area_m2 * self.stroke_max_m


@dataclass(frozen=True)
class Links:
    """Link lengths of the main linkage and the displacement adjustment mechanism (Table 1)."""

    l3_m: float = _check(_LENGTH)
    l4_m: float = _check(_LENGTH)
    l5_m: float = _check(_LENGTH)
    l6_m: float = _check(_LENGTH)
    l7_m: float = _check(_LENGTH)
    l8_m: float = _check(_LENGTH)
    l9_m: float = _check(_LENGTH)
    l10_m: float = _check(_upto(1.0, "m", closed=True))
    l11_m: float = _check(_LENGTH)
    l12_m: float = _check(_LENGTH)
    l13_m: float = _check(_LENGTH)
    l15_m: float = _check(_LENGTH)


@dataclass(frozen=True)
class Inertia:
    """Masses and centroidal inertias of the links (Table 1)."""

    m2_kg: float = _check(_MASS)
    m3_kg: float = _check(_MASS)
    i3_kgm2: float = _check(_INERTIA)
    m4_kg: float = _check(_MASS)
    i4_kgm2: float = _check(_INERTIA)
    m9_kg: float = _check(_MASS)
    i9_kgm2: float = _check(_INERTIA)
    m11_kg: float = _check(_MASS)
    i11_kgm2: float = _check(_INERTIA)
    m13_kg: float = _check(_MASS)
    i13_kgm2: float = _check(_INERTIA)
    m14_kg: float = _check(_MASS)
    i14_kgm2: float = _check(_INERTIA)


@dataclass(frozen=True)
class Geometry:
    """What the paper leaves open: angles, the TDC location and the assembly branches (module frame).

    The module frame has its origin at the motor centre and the piston axis along +x; module j is
    this frame turned by 2·pi·j/n_pistons.
    """

    theta8_rad: float = _check(_ANGLE)
    theta12_full_rad: float = _check(_ANGLE)
    ring_offset_rad: float = _check(_ANGLE)
    tdc_x_m: float = _check(_OFFSET)
    tdc_y_m: float = _check(_OFFSET)
    fourbar_branch: int = _check(_sign, integer=True)
    rocker_branch: int = _check(_sign, integer=True)
    coupler_side: int = _check(_sign, integer=True)


@dataclass(frozen=True)
class Cam:
    """The piston motion law at 100 % from which the cam's pitch curve is synthesised."""

    motion_law: str = _check()
    harmonics: int = _check(_between(1, 1000, ""), integer=True)
    synthesis_points: int = _check(_between(8, 100000, ""), integer=True)
    tolerance_fraction: float = _check(_fraction)


@dataclass(frozen=True)
class Dynamics:
    """What the force balances need beyond Table 1: friction, pin sizes, seals, centres of mass."""

    mu_needle: float = _check(_FRICTION)
    mu_plain: float = _check(_FRICTION)
    mu_seal: float = _check(_FRICTION)
    wrist_pin_d_m: float = _check(_SMALL_LENGTH)
    rocker_joint_d_m: float = _check(_SMALL_LENGTH)
    roller_pin_d_m: float = _check(_SMALL_LENGTH)
    rocker_pivot_d_m: float = _check(_SMALL_LENGTH)
    main_bearing_d_m: float = _check(_SMALL_LENGTH)
    dam_pin_d_m: float = _check(_SMALL_LENGTH)
    ring_journal_d_m: float = _check(_SMALL_LENGTH)
    roller_radius_m: float = _check(_SMALL_LENGTH)
    coupler_cg_wrist_weight: float = _check(_fraction)
    coupler_cg_roller_weight: float = _check(_fraction)
    rocker_cg_fraction: float = _check(_fraction)
    link1_cg_fraction: float = _check(_fraction)
    link2_cg_fraction: float = _check(_fraction)
    n_actuators: int = _check(_between(1, 8, ""), integer=True)
    barrel_mass_fraction: float = _check(_fraction)
    barrel_cg_from_pivot_m: float = _check(_ACTUATOR_LENGTH)
    rod_cg_from_joint_m: float = _check(_ACTUATOR_LENGTH)
    seal_youngs_modulus_pa: float = _check(_between(1e5, 1e10, "Pa"))
    piston_seal_d1_m: float = _check(_SMALL_LENGTH)
    piston_seal_d2_m: float = _check(_SMALL_LENGTH)
    piston_seal_cs_m: float = _check(_SMALL_LENGTH)
    actuator_bore_d_m: float = _check(_SMALL_LENGTH)
    actuator_rod_d_m: float = _check(_SMALL_LENGTH)
    actuator_piston_seal_d2_m: float = _check(_SMALL_LENGTH)
    actuator_rod_seal_d2_m: float = _check(_SMALL_LENGTH)
    actuator_seal_cs_m: float = _check(_SMALL_LENGTH)
    case_pressure_pa: float = _check(_LOW_PRESSURE)

    @property
    def actuator_cap_area_m2(self) -> float:
        """Piston (cap side) area of one DAM actuator."""
        return math.pi / 4 * self.actuator_bore_d_m**2

    @property
    def actuator_rod_area_m2(self) -> float:
        """Annulus (rod side) area of one DAM actuator."""
        return self.actuator_cap_area_m2 - math.pi / 4 * self.actuator_rod_d_m**2


@dataclass(frozen=True)
class Servo:
    """The DAM's servo-hydraulic circuit (paper Fig 6): supply, 4-way servo valve, actuator chambers."""

    supply_pressure_pa: float = _check(_PRESSURE)
    tank_pressure_pa: float = _check(_LOW_PRESSURE)
    rated_flow_m3_s: float = _check(_FLOW)
    rated_pressure_drop_pa: float = _check(_PRESSURE)
    spool_natural_frequency_rad_s: float = _check(_upto(1e5, "rad/s"))
    spool_damping_ratio: float = _check(_upto(10.0, ""))
    leakage_m3_s_pa: float = _check(_upto(1e-9, "m³/(s·Pa)", closed=True))
    actuator_retracted_l14_m: float = _check(_ACTUATOR_LENGTH)
    actuator_stroke_m: float = _check(_ACTUATOR_LENGTH)
    cap_dead_volume_m3: float = _check(_VOLUME)
    rod_dead_volume_m3: float = _check(_VOLUME)
    hose_volume_m3: float = _check(_VOLUME)


@dataclass(frozen=True)
class Cylinder:
    """Cylinder pressure dynamics (paper §2.3, Eqs 12–14): fluid, orifices, spool-valve timing.

    Pressures are absolute. Valve angles are stroke phases [rad]: lobe phase counted in the direction
    of rotation from top dead centre (0) through bottom dead centre (pi). A port is open from its
    `*_open_rad` (start of the opening ramp) to its `*_close_rad` (end of the closing ramp).
    """

    discharge_coefficient: float = _check(_fraction)
    density_kg_m3: float = _check(_between(600.0, 1300.0, "kg/m³"))
    oil_bulk_modulus_pa: float = _check(_between(1e8, 5e9, "Pa"))
    air_fraction: float = _check(_fraction)
    reference_pressure_pa: float = _check(_PRESSURE)
    polytropic_index: float = _check(_between(1.0, 1.67, ""))
    laminar_transition_pa: float = _check(_PRESSURE)
    dead_volume_m3: float = _check(_VOLUME)
    low_pressure_pa: float = _check(_PRESSURE)
    inlet_area_max_m2: float = _check(_AREA)
    outlet_area_max_m2: float = _check(_AREA)
    valve_ramp_rad: float = _check(_upto(math.pi, "rad"))
    inlet_open_rad: float = _check(_PHASE)
    inlet_close_rad: float = _check(_PHASE)
    outlet_open_rad: float = _check(_PHASE)
    outlet_close_rad: float = _check(_PHASE)
    check_valve_area_m2: float = _check(_AREA)
    check_cracking_pa: float = _check(_LOW_PRESSURE)


@dataclass(frozen=True)
class Sensors:
    """The rig's sensors and their DAQ channels (paper §2.7): ranges, accuracy, noise, resolution.

    `*_fs` values are fractions of the sensor's full-scale span. The DAQ's ADC spans each analogue
    sensor's output limits (`output_min_fs` to `output_max_fs`); the Hall sensor delivers its step
    number. See `plant.sensors`.
    """

    atmospheric_pressure_pa: float = _check(_between(5e4, 1.1e5, "Pa"))
    adc_bits: int = _check(_bit_count, integer=True)
    output_min_fs: float = _check(_between(-1.0, 0.0, "of full scale"))
    output_max_fs: float = _check(_between(1.0, 2.0, "of full scale"))
    noise_bound_sigmas: float = _check(_upto(10.0, ""))
    actuator_pressure_range_pa: float = _check(_PRESSURE)
    actuator_pressure_accuracy_fs: float = _check(_fraction)
    actuator_pressure_noise_fs: float = _check(_upto(0.1, "of full scale", closed=True))
    cylinder_pressure_range_pa: float = _check(_PRESSURE)
    cylinder_pressure_accuracy_fs: float = _check(_fraction)
    cylinder_pressure_noise_fs: float = _check(_upto(0.1, "of full scale", closed=True))
    hall_range_m: float = _check(_ACTUATOR_LENGTH)
    hall_resolution_m: float = _check(_upto(0.01, "m"))
    hall_accuracy_fs: float = _check(_fraction)
    hall_noise_fs: float = _check(_upto(0.1, "of full scale", closed=True))
    lvdt_range_m: float = _check(_ACTUATOR_LENGTH)
    lvdt_accuracy_fs: float = _check(_fraction)
    lvdt_noise_fs: float = _check(_upto(0.1, "of full scale", closed=True))
    lvdt_zero_travel_m: float = _check(_OFFSET)
    encoder_counts_per_rev: int = _check(_between(1, 10**8, ""), integer=True)
    encoder_accuracy_rad: float = _check(_upto(math.pi, "rad", closed=True))
    encoder_speed_window_s: float = _check(_upto(10.0, "s"))

    @property
    def adc_count_fs(self) -> float:
        """One ADC count as a fraction of full scale: counts 0 to 2**adc_bits - 1 span the output limits."""
        return (self.output_max_fs - self.output_min_fs) / (2**self.adc_bits - 1)

    @property
    def hall_count_fs(self) -> float:
        """One step of the Hall sensor as a fraction of its full scale."""
        return self.hall_resolution_m / self.hall_range_m

    def calibration_bound_fs(self, accuracy_fs: float, noise_fs: float, count_fs: float) -> float:
        """Largest offset + gain + nonlinearity error of a unit: what the accuracy leaves after the noise band and half a count."""
        return accuracy_fs - self.noise_bound_sigmas * noise_fs - 0.5 * count_fs


@dataclass(frozen=True)
class Prototype:
    """All parameters of the prototype, as loaded from one file."""

    motor: Motor
    links: Links
    inertia: Inertia
    geometry: Geometry
    cam: Cam
    dynamics: Dynamics
    servo: Servo
    cylinder: Cylinder
    sensors: Sensors
    source: str = ""


@dataclass(frozen=True)
class AsBuilt:
    """How one built rig differs from the nominal model, for the simulated rig (the nominal rig: no
    lobe errors, no lengthening, friction scale 1). Read from a rig config's `[as_built]` table."""

    lobe_lift_errors: tuple[float, ...] = ()  # per cam lobe, fraction of that lobe's lift (e.g. 0.02: 2 % more)
    stroke_lengthening: float = 0.0  # every stroke this fraction longer: a linkage that yields under load
    friction_scale: float = 1.0  # the DAM's seal and pin friction times this

    source: str = ""  # where it was read, for errors found later (the lobe count is the motor's)

    @classmethod
    def from_table(cls, table: object, path: str, n_lobes: int | None = None, section: str = "as_built") -> "AsBuilt":
        """Validated deviations; `ParameterError` (one line naming file and key) on anything wrong.
        Without `n_lobes` any non-empty list of lobe errors passes here; the rig checks its length."""
        check_table(table, [f.name for f in dataclasses.fields(cls) if f.name != "source"], section, path)
        errors = table.get("lobe_lift_errors", [])
        where = f"{path}: [{section}] lobe_lift_errors"
        if not isinstance(errors, list) or (n_lobes is not None and len(errors) not in (0, n_lobes)):
            raise ParameterError(f"{where}: must be a list of {n_lobes or 'n_lobes'} numbers (one per lobe), got {errors!r}")
        for e in errors:
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not -0.5 < e < 0.5:
                raise ParameterError(f"{where}: each must be a number in (-0.5, 0.5), got {e!r}")
        values = {"lobe_lift_errors": tuple(float(e) for e in errors)}
        for name, low, high in (("stroke_lengthening", -0.5, 0.5), ("friction_scale", 0.0, 10.0)):
            value = table.get(name, getattr(cls, name))
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
                raise ParameterError(f"{path}: [{section}] {name}: must be a number in [{low}, {high}], got {value!r}")
            values[name] = float(value)
        return cls(**values, source=f"{path}: [{section}]")


_SECTIONS = {"motor": Motor, "links": Links, "inertia": Inertia, "geometry": Geometry, "cam": Cam, "dynamics": Dynamics, "servo": Servo, "cylinder": Cylinder, "sensors": Sensors}
_MOTION_LAWS = ("harmonic",)


def _build(cls, table: object, section: str, path: str):
    check_table(table, [f.name for f in dataclasses.fields(cls)], section, path)
    values = {}
    for f in dataclasses.fields(cls):
        where = f"{path}: [{section}] {f.name}"
        if f.name not in table:
            raise ParameterError(f"{where}: missing")
        value = table[f.name]
        if f.type == "str":
            if not isinstance(value, str):
                raise ParameterError(f"{where}: must be a string, got {value!r}")
        else:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f"{where}: must be a number, got {value!r}")
            if f.metadata["integer"] and not isinstance(value, int):
                raise ParameterError(f"{where}: must be an integer, got {value!r}")
            if not math.isfinite(value):
                raise ParameterError(f"{where}: must be finite, got {value!r}")
            check = f.metadata["check"]
            problem = check(value) if check else None
            if problem:
                raise ParameterError(f"{where}: {problem}, got {value!r}")
            value = int(value) if f.metadata["integer"] else float(value)
        values[f.name] = value
    return cls(**values)


def read_toml(path: Path) -> dict:
    """A TOML file's tables; `ParameterError` (one line naming the file) if it cannot be read or parsed."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ParameterError(f"{path}: not valid TOML: {exc}") from None


def shipped_or_path(arg: str | Path, shipped_dir: Path, legacy_dir: str) -> Path:
    """A file the user named: `arg` itself if it exists; else a file shipped in `shipped_dir` named by
    its stem (`default`, `default.toml`, or the source tree's old `<legacy_dir>/default.toml`, so
    commands written for a checkout keep working after a plain install); else `arg` unchanged, for
    the loader to report as missing."""
    path = Path(arg)
    if path.exists() or path.suffix not in ("", ".toml") or path.parent not in (Path("."), Path(legacy_dir)):
        return path
    shipped = shipped_dir / f"{path.stem}.toml"
    return shipped if shipped.is_file() else path


def shipped_names(shipped_dir: Path) -> list[str]:
    """The stems of the TOML files shipped in `shipped_dir`, sorted (for messages)."""
    return sorted(p.stem for p in shipped_dir.glob("*.toml"))


def check_table(table: object, names, section: str, path) -> None:
    """`table` is a TOML table whose keys are among `names`, else one-line `ParameterError`."""
    if not isinstance(table, dict):
        raise ParameterError(f"{path}: [{section}]: must be a table")
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ParameterError(f"{path}: [{section}] {unknown[0]}: unknown key (expected one of {', '.join(names)})")


def load_prototype(path: str | Path = DEFAULT_PARAMETER_FILE) -> Prototype:
    """Read a parameter file; raise `ParameterError` (one line) on anything wrong with it."""
    path = Path(path)
    data = read_toml(path)
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ParameterError(f"{path}: [{unknown[0]}]: unknown section (expected {', '.join(_SECTIONS)})")
    parts = {}
    for section, cls in _SECTIONS.items():
        if section not in data:
            raise ParameterError(f"{path}: [{section}]: missing section")
        parts[section] = _build(cls, data[section], section, str(path))
    proto = Prototype(**parts, source=str(path))
    _check_consistency(proto, str(path))
    return proto


def _check_consistency(proto: Prototype, path: str) -> None:
    """Relations between keys that single-key checks cannot see."""
    if proto.cam.motion_law not in _MOTION_LAWS:
        raise ParameterError(f"{path}: [cam] motion_law: unknown law {proto.cam.motion_law!r} (known: {', '.join(_MOTION_LAWS)})")
    m = proto.motor
    if not m.l14_half_m > m.l14_full_m:
        raise ParameterError(f"{path}: [motor] l14_half_m: must exceed l14_full_m (the actuator extends to reduce displacement)")
    if not m.l14_min_m <= m.l14_full_m:
        raise ParameterError(f"{path}: [motor] l14_min_m: the end stop must not exceed l14_full_m")
    if not m.l14_max_m >= m.l14_half_m:
        raise ParameterError(f"{path}: [motor] l14_max_m: the end stop must not be below l14_half_m")
    ln = proto.links
    if abs(ln.l7_m - ln.l9_m) > ln.l10_m + 1e-12:
        raise ParameterError(f"{path}: [links] l10_m: the triangle l7, l9, l10 cannot close (|l7 - l9| > l10)")
    if ln.l10_m != 0.0:
        raise ParameterError(f"{path}: [links] l10_m: only l10 = 0 (rocker pivot and DAM link II on one pin) is modelled")
    d = proto.dynamics
    if d.coupler_cg_wrist_weight + d.coupler_cg_roller_weight >= 1.0:
        raise ParameterError(f"{path}: [dynamics] coupler_cg_roller_weight: the two weights must sum to less than 1")
    if not d.actuator_rod_d_m < d.actuator_bore_d_m:
        raise ParameterError(f"{path}: [dynamics] actuator_rod_d_m: must be smaller than actuator_bore_d_m")
    if not (ln.l3_m + ln.l6_m > ln.l5_m and ln.l3_m + ln.l5_m > ln.l6_m and ln.l5_m + ln.l6_m > ln.l3_m):
        raise ParameterError(f"{path}: [links] l5_m: the coupler triangle l3, l5, l6 cannot close")
    _check_valve_timing(proto.cylinder, path)
    _check_sensor_budgets(proto.sensors, path)


def _check_valve_timing(c: Cylinder, path: str) -> None:
    """Each port's window holds both its ramps, and the two windows never overlap (no short circuit)."""
    turn = 2.0 * math.pi
    windows = {"inlet": (c.inlet_open_rad, c.inlet_close_rad), "outlet": (c.outlet_open_rad, c.outlet_close_rad)}
    for port, (start, end) in windows.items():
        if not 2.0 * c.valve_ramp_rad <= end - start < turn:
            raise ParameterError(
                f"{path}: [cylinder] {port}_close_rad: the {port} window ({end - start:.4g} rad) must hold both ramps "
                f"(>= {2.0 * c.valve_ramp_rad:.4g} rad) and be shorter than 2*pi"
            )
    outlet_start = c.inlet_open_rad + (c.outlet_open_rad - c.inlet_open_rad) % turn
    outlet_end = outlet_start + (c.outlet_close_rad - c.outlet_open_rad)
    if outlet_start < c.inlet_close_rad or outlet_end > c.inlet_open_rad + turn:
        raise ParameterError(f"{path}: [cylinder] outlet_open_rad: the outlet window overlaps the inlet window")


def _check_sensor_budgets(s: Sensors, path: str) -> None:
    """Each analogue sensor's accuracy must hold its noise band and half a count and leave room for a calibration error."""
    counts = {"actuator_pressure": s.adc_count_fs, "cylinder_pressure": s.adc_count_fs, "hall": s.hall_count_fs, "lvdt": s.adc_count_fs}
    for sensor, count_fs in counts.items():
        accuracy, noise = getattr(s, f"{sensor}_accuracy_fs"), getattr(s, f"{sensor}_noise_fs")
        if not s.calibration_bound_fs(accuracy, noise, count_fs) > 0:
            band = accuracy - s.calibration_bound_fs(accuracy, noise, count_fs)
            raise ParameterError(
                f"{path}: [sensors] {sensor}_noise_fs: {s.noise_bound_sigmas:g} sigma of noise plus half a count "
                f"({band:.4g} of full scale) must stay below the accuracy ({accuracy:g})"
            )
