"""The rig's sensors: datasheet accuracy after the nominal calibration, determinism, resolution,
noise, saturation and clear errors."""

import dataclasses
import math
import re

import numpy as np
import pytest

from plant.parameters import DEFAULT_PARAMETER_FILE, ParameterError, load_prototype
from plant.sensors import ANALOG_CHANNELS, Readings, SensorSuite, Truth

TEXT = DEFAULT_PARAMETER_FILE.read_text(encoding="utf-8")
FIELDS = [f.name for f in dataclasses.fields(Truth)]
PERIOD_S = 1e-3  # the rig's control period


def _truth_across_range(suite, u):
    """The true state at fractions u of every sensor's range (pressures absolute), the shaft over six turns."""
    specs = suite.specs.analog
    values = [specs[name].zero_si + u * specs[name].span_si for name, _, _ in ANALOG_CHANNELS]
    return Truth(*values, shaft_angle_rad=40.0 * u - 1.0)


def _constant(value, n):
    """n samples of one true state."""
    return Truth(*(np.full(n, getattr(value, f), dtype=float) for f in FIELDS))


def _times(n):
    """n sample times one control period apart, from the first period on."""
    return np.arange(1, n + 1) * PERIOD_S


@pytest.fixture(scope="module")
def sensors(proto):
    return proto.sensors


def test_nominal_calibration_within_datasheet_accuracy(sensors):
    # 200 units, 41 points from 0 to 100 % of each range. Tolerance: the datasheet accuracy itself;
    # a unit's calibration error, 5 sigma of noise and half a count fit inside it by construction,
    # so only noise beyond 5 sigma (p = 6e-7 per sample) could breach it.
    u = np.linspace(0.0, 1.0, 41)
    worst = dict.fromkeys([name for name, _, _ in ANALOG_CHANNELS] + ["shaft"], 0.0)
    for seed in range(200):
        suite = SensorSuite(sensors, seed)
        truth = _truth_across_range(suite, u)
        measured = suite.to_si(suite.read(_times(u.size), truth))
        for name, field, _ in ANALOG_CHANNELS:
            spec = suite.specs.analog[name]
            error = np.max(np.abs(getattr(measured, field) - getattr(truth, field))) / (spec.accuracy_fs * spec.span_si)
            worst[name] = max(worst[name], error)
        encoder = suite.specs.encoder
        shaft_error = np.max(np.abs(measured.shaft_angle_rad - truth.shaft_angle_rad))
        worst["shaft"] = max(worst["shaft"], shaft_error / (encoder.accuracy_rad + 0.5 * encoder.rad_per_count))
    assert max(worst.values()) <= 1.0, worst
    # The drawn errors use the accuracy: the worst unit comes within a factor 2 of it.
    assert min(worst.values()) > 0.5, worst


def test_units_calibration_errors_within_their_bound(sensors):
    # A unit's static error (offset + gain + bow) over the range must stay within the bound the
    # accuracy leaves for it; exact up to rounding (1e-12 of full scale).
    u = np.linspace(0.0, 1.0, 201)
    for seed in range(200):
        suite = SensorSuite(sensors, seed)
        for unit in suite.units.values():
            assert np.max(np.abs(unit.error_fs(u))) <= unit.spec.calibration_bound_fs + 1e-12
            assert unit.spec.calibration_bound_fs > 0.5 * unit.spec.accuracy_fs
        assert abs(suite.encoder.offset_rad) + suite.encoder.eccentricity_rad <= suite.specs.encoder.accuracy_rad + 1e-15


def _scalar_reads(suite, times, truth):
    return [suite.read(float(t), Truth(*(float(getattr(truth, f)[k]) for f in FIELDS))) for k, t in enumerate(times)]


def _as_arrays(readings):
    return {f.name: np.array([getattr(r, f.name) for r in readings]) for f in dataclasses.fields(Readings)}


def _rotating_truth(suite, n):
    """A slow sweep through every range while the shaft turns at -96 rpm."""
    truth = _truth_across_range(suite, np.linspace(0.05, 0.95, n))
    return dataclasses.replace(truth, shaft_angle_rad=-96.0 * math.pi / 30.0 * _times(n))


def test_same_seed_same_readings_other_seed_other_readings(sensors):
    n = 300
    first, again, other = SensorSuite(sensors, 42), SensorSuite(sensors, 42), SensorSuite(sensors, 43)
    truth = _rotating_truth(first, n)
    a = _as_arrays(_scalar_reads(first, _times(n), truth))
    b = _as_arrays(_scalar_reads(again, _times(n), truth))
    c = _as_arrays(_scalar_reads(other, _times(n), truth))
    for field in a:
        assert np.array_equal(a[field], b[field]), field
    for _, _, field in ANALOG_CHANNELS:
        assert not np.array_equal(a[field], c[field]), field
    # The four pressure transducers are four units: the same pressure reads differently on each.
    units = [first.units[name] for name, _, _ in ANALOG_CHANNELS[:4]]
    assert len({unit.offset_fs for unit in units}) == 4


def test_arrays_read_as_the_same_samples_one_by_one(sensors):
    # Exact equality: the same noise stream and the same arithmetic, split over calls at any point.
    n = 500
    one_by_one, batched = SensorSuite(sensors, 5), SensorSuite(sensors, 5)
    truth = _rotating_truth(one_by_one, n)
    expected = _as_arrays(_scalar_reads(one_by_one, _times(n), truth))
    parts = [batched.read(_times(n)[s], Truth(*(getattr(truth, f)[s] for f in FIELDS))) for s in (slice(0, 137), slice(137, n))]
    for field in expected:
        got = np.concatenate([getattr(p, field) for p in parts])
        assert np.array_equal(got, expected[field]), field


def test_hall_steps_are_its_resolution(sensors):
    # MHL1122: 0.025 mm. Without noise a slow sweep visits every step: the converted values differ
    # by exactly one resolution (to rounding, 1e-9 of a step); with noise they stay on that grid.
    step = sensors.hall_resolution_m
    quiet = SensorSuite(dataclasses.replace(sensors, hall_noise_fs=0.0), 3)
    stroke = np.linspace(0.020, 0.021, 2001)
    truth = dataclasses.replace(_constant(_truth_across_range(quiet, 0.5), stroke.size), actuator_stroke_m=stroke)
    measured = quiet.to_si(quiet.read(_times(stroke.size), truth)).actuator_stroke_m
    assert np.diff(np.unique(measured)) == pytest.approx(np.full(40, step), rel=1e-9)
    noisy = SensorSuite(sensors, 3)
    measured = noisy.to_si(noisy.read(_times(stroke.size), truth)).actuator_stroke_m
    assert measured / step == pytest.approx(np.round(measured / step), abs=1e-9)


def test_adc_step_is_one_count_of_16_bits_over_the_output_limits(sensors):
    # Pressure channels: (110 % + 5 %) of 3000 psi over 2**16 - 1 counts = 363 Pa per count.
    quiet = SensorSuite(dataclasses.replace(sensors, actuator_pressure_noise_fs=0.0), 3)
    spec = quiet.specs.analog["actuator1_cap"]
    assert spec.scale_si_per_count == pytest.approx(1.15 * 20684271.88 / 65535, rel=1e-12)
    pressure = 10e6 + np.linspace(0.0, 20.0 * spec.scale_si_per_count, 4001)
    truth = dataclasses.replace(_constant(_truth_across_range(quiet, 0.5), pressure.size), actuator1_cap_pa=pressure)
    measured = quiet.to_si(quiet.read(_times(pressure.size), truth)).actuator1_cap_pa
    assert np.diff(np.unique(measured)) == pytest.approx(spec.scale_si_per_count, rel=1e-6)


@pytest.mark.parametrize("name", ["actuator1_cap", "cylinder_pressure", "actuator_stroke", "piston_travel"])
def test_noise_matches_its_stated_standard_deviation(sensors, name):
    # 20 000 samples of one true value: the std of the readings is the stated noise with a count's
    # rounding added (Sheppard: sigma² + q²/12; the Hall's step is 1.25 sigma, the ADC's 0.2 sigma).
    # Tolerance 2.5 %: four standard errors of a std estimate from 20 000 samples (0.5 %).
    n = 20_000
    suite = SensorSuite(sensors, 11)
    spec = suite.specs.analog[name]
    field = dict((c, f) for c, f, _ in ANALOG_CHANNELS)[name]
    measured = getattr(suite.to_si(suite.read(_times(n), _constant(_truth_across_range(suite, 0.3), n))), field)
    expected = math.hypot(spec.noise_fs, spec.count_fs / math.sqrt(12.0)) * spec.span_si
    assert np.std(measured) == pytest.approx(expected, rel=0.025)


def test_out_of_range_inputs_saturate_at_the_output_limits(sensors):
    # Far beyond the range either way (and infinite) every channel reads its limit count, -5 % or
    # 110 % of full scale after conversion (to rounding, 1e-9 of full scale), never beyond.
    suite = SensorSuite(sensors, 9)
    specs = [suite.specs.analog[name] for name, _, _ in ANALOG_CHANNELS]
    t = 0.0
    for sign, limit in ((1.0, "output_max_fs"), (-1.0, "output_min_fs")):
        for magnitude in (1e3, math.inf):
            truth = Truth(*(s.zero_si + sign * magnitude * s.span_si for s in specs), shaft_angle_rad=0.0)
            t += PERIOD_S
            readings = suite.read(t, truth)
            measured = suite.to_si(readings)
            for name, field, counts in ANALOG_CHANNELS:
                spec = suite.specs.analog[name]
                assert getattr(readings, counts) == (spec.count_max if sign > 0 else spec.count_min)
                expected = spec.zero_si + getattr(spec, limit) * spec.span_si
                assert getattr(measured, field) == pytest.approx(expected, abs=1e-9 * spec.span_si)
    # The same for arrays that sweep far past both ends.
    u = np.linspace(-30.0, 30.0, 601)
    readings = suite.read(10.0 + _times(u.size), _truth_across_range(suite, u))
    for name, _, counts in ANALOG_CHANNELS:
        spec = suite.specs.analog[name]
        values = getattr(readings, counts)
        assert values.min() == spec.count_min and values.max() == spec.count_max


def test_encoder_angle_and_speed_at_constant_speed(sensors):
    # -96 rpm for 0.5 s at 1 ms. The speed is the count's change over the 20 ms window: its error is
    # at most one count plus the eccentricity's change (up to the accuracy) over the time spanned.
    speed = -96.0 * math.pi / 30.0
    suite = SensorSuite(sensors, 21)
    n = 500
    truth = dataclasses.replace(_constant(_truth_across_range(suite, 0.5), n), shaft_angle_rad=0.3 + speed * _times(n))
    readings = suite.read(_times(n), truth)
    measured = suite.to_si(readings)
    encoder = suite.specs.encoder
    assert np.all(np.abs(measured.shaft_angle_rad - truth.shaft_angle_rad) <= encoder.accuracy_rad + 0.5 * encoder.rad_per_count)
    assert math.isnan(measured.shaft_speed_rad_s[0])
    full = readings.shaft_window_s > 0.5 * encoder.speed_window_s
    assert np.all(readings.shaft_window_s <= encoder.speed_window_s + 1e-12)
    tolerance = (encoder.rad_per_count + encoder.accuracy_rad) / readings.shaft_window_s[full]
    assert np.all(np.abs(measured.shaft_speed_rad_s[full] - speed) <= tolerance)
    assert np.mean(measured.shaft_speed_rad_s[full]) == pytest.approx(speed, rel=0.01)


def test_time_must_increase_and_values_be_numbers(sensors):
    suite = SensorSuite(sensors, 1)
    truth = _truth_across_range(suite, 0.5)
    suite.read(1.0, truth)
    with pytest.raises(ValueError, match="t_s must increase"):
        suite.read(1.0, truth)
    with pytest.raises(ValueError, match="t_s must increase"):
        suite.read(np.array([2.0, 1.5]), _constant(truth, 2))
    with pytest.raises(ValueError, match="every value must be a number"):
        suite.read(3.0, dataclasses.replace(truth, cylinder_pa=math.nan))
    with pytest.raises(ValueError, match=r"truth.piston_travel_m: every value must be finite"):
        suite.read(np.array([4.0, 5.0]), dataclasses.replace(_constant(truth, 2), piston_travel_m=np.array([0.0, math.nan])))


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("hall_noise_fs = 2.0e-4", "hall_noise_fs = 2.0e-3",
         r"\[sensors\] hall_noise_fs: 5 sigma of noise plus half a count \(0\.0101\d of full scale\) must stay below the accuracy \(0.01\)"),
        ("hall_resolution_m = 2.5e-5", "hall_resolution_m = 0.003", r"\[sensors\] hall_noise_fs: .* must stay below the accuracy"),
        ("adc_bits = 16", "adc_bits = 40", r"\[sensors\] adc_bits: must lie between 1 and 32, got 40"),
        ("adc_bits = 16", "adc_bits = 16.0", r"\[sensors\] adc_bits: must be an integer"),
        ("output_min_fs = -0.05", "output_min_fs = 0.05", r"\[sensors\] output_min_fs: must lie in \[-1, 0\] of full scale \(a physical range: plant/parameters.py\), got 0.05"),
        ("output_max_fs = 1.10", "output_max_fs = 0.9", r"\[sensors\] output_max_fs: must lie in \[1, 2\] of full scale \(a physical range: plant/parameters.py\), got 0.9"),
        ("actuator_pressure_accuracy_fs = 0.0025", "actuator_pressure_accuracy_fs = 0",
         r"\[sensors\] actuator_pressure_accuracy_fs: must lie strictly between 0 and 1"),
        ("encoder_speed_window_s = 0.020", "", r"\[sensors\] encoder_speed_window_s: missing"),
        ("lvdt_noise_fs = 1.0e-4", "lvdt_noise_fs = -1.0e-4", r"\[sensors\] lvdt_noise_fs: must be >= 0"),
    ],
)
def test_bad_sensor_parameters_give_one_clear_line(tmp_path, old, new, expected):
    assert old in TEXT
    path = tmp_path / "bad.toml"
    path.write_text(TEXT.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(ParameterError) as err:
        load_prototype(path)
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(path))
    assert re.search(expected, message), message
