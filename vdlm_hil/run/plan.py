"""A run's plan: what is computed from the campaign before any hardware is touched.

Per step the reference (Eq 7, a held setpoint or a dither about it, as actuator length l14 [m]), the model's mean
actuator force for steps judged on it, and the linear model's settling time for steps that move the
setpoint; and the steps' faults on the run's clock. A Bluesky-like split: the plan says what to do,
the runner how.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vdlm_hil.run.campaign import CampaignError


@dataclass
class Plan:
    """Everything computed before a run starts (one entry per campaign step)."""

    references_m: list[np.ndarray]
    start_l14_m: list[float]
    target_l14_m: list[float]
    model_force_n: list[float | None]
    model_friction_band_n: list[float | None]  # the model's friction band half-width there (the force criterion's absolute part)
    predicted_settling_s: list[float | None]

    @property
    def periods(self) -> int:
        """The campaign's periods on the schedule."""
        return sum(len(r) for r in self.references_m)


def check_cylinder_volume(proto, kin, points: int = 17) -> None:
    """The parameter file against its own kinematics: the cylinder keeps some volume at top dead
    centre at every actuator length between the end stops (the TDC moves towards the head as the
    displacement falls); else `ParameterError` naming [cylinder] dead_volume_m3, before the model
    integrates a negative volume."""
    from plant.parameters import ParameterError

    m = proto.motor
    top, _ = kin.dead_centres(np.linspace(m.l14_min_m, m.l14_max_m, points))
    least = float(np.min(top))
    need = -m.piston_area_m2 * least
    if not proto.cylinder.dead_volume_m3 > need:
        raise ParameterError(f"{proto.source}: [cylinder] dead_volume_m3: {proto.cylinder.dead_volume_m3:g} m³ leaves no "
                             f"volume at top dead centre: the piston comes {-1e3 * least:.3g} mm past the 100 % TDC "
                             f"between the end stops, {need:.3g} m³ with its {m.piston_diameter_m:g} m bore")


def plan_campaign(campaign, proto, kin, displacement_map) -> Plan:
    """References per step (Eq 7 or a held setpoint, as l14 [m]), the model's mean actuator force and
    friction band for steps judged on it, and the linear model's settling time for steps that move the setpoint (the
    rig linearised half-way through the move, in its direction; at the target instead the 50 -> 100 %
    prediction was 40 % off, against 2 % here)."""
    from vdlm_hil.run.controller import dither_reference, eq7_reference, hold_reference, settling_time

    check_cylinder_volume(proto, kin)
    period = campaign.period_s
    refs, starts, targets, forces, bands, predicted = [], [], [], [], [], []
    force_cache, gain_cache = {}, {}
    for step in campaign.steps:
        n = int(round(step.duration_s / period))
        try:
            start = displacement_map.l14_at(step.previous_displacement)
            target = displacement_map.l14_at(step.displacement)
        except ValueError as exc:
            raise CampaignError(f"{campaign.path}: [[step]] {step.index + 1} ({step.name!r}) displacement: {exc}") from None
        if step.settling_time_s is not None:
            ref = eq7_reference(start, target, step.settling_time_s, n, period, proto.cam.tolerance_fraction)
        elif step.dither_amplitude_m is not None:
            lo, hi = kin.l14_range_m
            if not (lo < target - step.dither_amplitude_m and target + step.dither_amplitude_m < hi):
                raise CampaignError(f"{campaign.path}: [[step]] {step.index + 1} ({step.name!r}) dither_amplitude_m: "
                                    f"l14 {target * 1e3:.2f} ± {step.dither_amplitude_m * 1e3:g} mm reaches the end stops "
                                    f"[{lo * 1e3:g}, {hi * 1e3:g}] mm")
            ref = dither_reference(target, step.dither_amplitude_m, step.dither_period_s, n, period)
        else:
            ref = hold_reference(target, n)
        refs.append(ref)
        starts.append(start)
        targets.append(target)
        force = band = None
        if step.criteria.mean_force_within is not None:
            key = (step.speed_rpm, step.delta_p_pa, step.displacement)
            if key not in force_cache:
                force_cache[key] = model_mean_force(proto, kin, step.speed_rpm, step.delta_p_pa, target)
            force, band = force_cache[key]
        forces.append(force)
        bands.append(band)
        settle = None
        if step.moves:
            from vdlm_hil.analysis.tune import evaluate, linearise, plant_model, predict

            mid = 0.5 * (start + target)
            key = (step.speed_rpm, step.delta_p_pa, round(mid, 6))
            if key not in gain_cache:
                gain_cache[key] = linearise(proto, kin, step.speed_rpm, step.delta_p_pa, mid, period, campaign.seed,
                                           displacement_map)
            kv = gain_cache[key].towards(target - start)
            model = evaluate(plant_model(kv, proto, period), kv, campaign.gains, period, margins=False)
            t = np.arange(n) * period
            settle = settling_time(t, predict(model, ref, start), start, target, proto.cam.tolerance_fraction)
        predicted.append(settle)
    return Plan(refs, starts, targets, forces, bands, predicted)


def model_mean_force(proto, kin, speed_rpm: float, delta_p_pa: float, l14_m: float) -> tuple[float, float]:
    """The model's mean actuator force [N] at constant displacement (inverse dynamics with friction,
    the paper's §3.1 mid-band force) and the mean half-width of its friction band [N], over one lobe
    period (five force periods) after the pressures' start-up, sampled at 4 kHz (within 0.05 % of the
    20 kHz default, a tenth of the time)."""
    from plant.analysis import MotorModel, analyse
    from plant.dynamics import InverseDynamics

    model = MotorModel(proto, kin, InverseDynamics(kin))
    lobe_s = 2 * math.pi / proto.motor.n_lobes / (speed_rpm * 2 * math.pi / 60)
    a = analyse(model, speed_rpm, delta_p_pa, l14_m, duration_s=3 * lobe_s, dt_s=2.5e-4)
    window = a.window(a.t_step_s)
    return float(np.mean(a.actuator_force_n[window])), float(np.mean(a.actuator_band_n[window]))


def campaign_faults(campaign) -> list:
    """The steps' faults on the run's clock (a step's times count from its start on the schedule)."""
    out, start = [], 0.0
    for step in campaign.steps:
        out += [f.shifted(start) for f in step.faults]
        start += round(step.duration_s / campaign.period_s) * campaign.period_s
    return out
