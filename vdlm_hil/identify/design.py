"""The identification campaign (`vdlm_hil/campaigns/identification.toml`), derived from the model.

    python -m vdlm_hil.identify.design [--params FILE] > vdlm_hil/campaigns/identification.toml

Holds at `DISPLACEMENTS` (100 … 55 %), each at two Δp and at both `SPEEDS_RPM`, with a slow dither
both ways (the friction band: the paper's §3.1 averages the two directions' forces); moves between
neighbouring holds (Eq 7, the shorter settling time) and 100 ↔ 55 % both ways at both
`SETTLING_TIMES_S`. The Δp are chosen from the model so that a rig whose forces are `FORCE_MARGIN`
times the model's still stays within the actuators' capacity at the 10.34 MPa supply
(`plant.geometry_design.actuator_force_limits_n`): at each hold the model's peak force over a force
period with its friction band, at the hold's actuator length ± the dither ± the Hall sensor's
accuracy (a rig whose displacement map is off sits elsewhere on the same force curve), and along
every move its peak force with friction and inertia. Per displacement the higher Δp is the largest
such one up to `MAX_DELTA_P_PA`, the lower one half of it (the two separate what grows with Δp, the
pistons' virtual work, from what does not: inertia and the seals); every move runs at one Δp, the
largest that keeps every move and the holds at its ends within the margin. The lowest displacement, 55 %, keeps its dither 5 % of displacement (about 2 mm of l14)
away from the 50 % end stop, so a rig whose displacement map is a few percent off still reaches it.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import numpy as np

from plant.geometry_design import actuator_force_limits_n
from plant.kinematics import MotorKinematics
from plant.parameters import DEFAULT_PARAMETER_FILE, Prototype, load_prototype
from plant.reference_motion import step_motion
from vdlm_hil.identify.model import HoldCondition, Trajectory, kinematics, predict_holds, predict_trajectory
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
from vdlm_hil.run.estimator import DisplacementMap

DISPLACEMENTS = (1.0, 0.9, 0.8, 0.7, 0.62, 0.55)
SPEEDS_RPM = (40.0, 96.0)
SETTLING_TIMES_S = (0.3, 0.15)
"""The 100 ↔ 55 % moves' settling times (Eq 7); the inertial force grows with 1/T_s², the friction does not."""
FORCE_MARGIN = 1.3
"""A rig whose forces are 30 % above the model's still stays within the actuators' capacity."""
MAX_DELTA_P_PA = 22e6
"""The highest Δp of a hold: the shipped campaigns' and the paper's lower analysis pressure."""
MIN_DELTA_P_PA = 2e6
"""The lowest Δp: the lower hold at a displacement is half the higher one, at least this."""
DELTA_P_STEP_PA = 0.5e6
DITHER_AMPLITUDE_M = 5e-4
"""±0.5 mm of l14: the DAM slides each way (2 mm/s); the force moves along its curve by ±0.7 kN at most."""
DITHER_PERIOD_S = 1.0
HOLD_START_S = 0.5
"""A hold's start-up: the cylinder pressures after the Δp step and the DAM after the move (not judged, not used)."""
DITHER_PERIODS = 2
MOVE_HOLD_S = 0.3
"""Time a move step holds its target after settling (Eq 7 settles in T_s)."""
HOLD_TRACKING_M = 0.5e-3
"""The tracking error of a dithered hold in l14: the Hall sensor's noise, the load's ripple against
the oil springs and the dither's lag. A hold's hold_within is this through the displacement map's
slope there (`hold_within`), rounded up to 0.1 %: the map is steepest at 100 % (3.4 % per mm of l14
with the shipped geometry), where the same tracking is the largest fraction of displacement."""


@dataclass(frozen=True)
class StepDesign:
    """One campaign step and the margin the model gives it (capacity over the largest force, per side)."""

    name: str
    speed_rpm: float
    delta_p_pa: float
    displacement: float
    duration_s: float
    settling_time_s: float | None = None
    dither: bool = False
    margin: float = math.inf
    full_move: bool = False  # 100 <-> 55 %: judged on settling (a short move's 2 % band is smaller than the ripple's motion)


def _capacity_ratio(peak_extension_n: float, peak_retraction_n: float, limits: tuple[float, float]) -> float:
    """How many times the model's peak forces fit into the actuators' capacity (the smaller side)."""
    retract, extend = limits
    ratios = [math.inf]
    if peak_extension_n > 0:
        ratios.append(extend / peak_extension_n)
    if peak_retraction_n < 0:
        ratios.append(retract / peak_retraction_n)
    return min(ratios)


def hold_margins(kin: MotorKinematics, l14_m: float, delta_p_pa: list[float]) -> list[float]:
    """Capacity ratio of a dithered hold at each Δp: the worst over both speeds and over l14 ± dither ±
    the Hall sensor's accuracy (clipped to the end stops)."""
    proto = kin.proto
    lo, hi = kin.l14_range_m
    reach = DITHER_AMPLITUDE_M + proto.sensors.hall_accuracy_fs * proto.sensors.hall_range_m
    lengths = sorted({min(max(l14_m + d, lo), hi) for d in (-reach, 0.0, reach)})
    holds = [HoldCondition(l, rpm, dp) for dp in delta_p_pa for rpm in SPEEDS_RPM for l in lengths]
    pred = predict_holds(kin, holds)
    limits = actuator_force_limits_n(proto)
    per = len(SPEEDS_RPM) * len(lengths)
    return [min(_capacity_ratio(p.peak_extension_n, p.peak_retraction_n, limits) for p in pred[i * per:(i + 1) * per])
            for i in range(len(delta_p_pa))]


def move_margin(kin: MotorKinematics, l14_start_m: float, l14_end_m: float, settling_time_s: float, speed_rpm: float,
                delta_p_pa: float, dt_s: float = 2.5e-4) -> float:
    """Capacity ratio of an Eq 7 move (friction in the direction of motion, inertia), after two lobes held."""
    omega = -speed_rpm * 2 * math.pi / 60
    lead = 2 * 2 * math.pi / kin.n_lobes / abs(omega)
    t = np.arange(0.0, lead + 2 * settling_time_s, dt_s)
    motion = step_motion(t, l14_start_m, l14_end_m, settling_time_s, lead, kin.proto.cam.tolerance_fraction)
    traj = Trajectory(t, omega * t, np.full_like(t, omega), np.zeros_like(t), motion.l14_m, motion.l14_dot_m_s,
                      motion.l14_ddot_m_s2, np.full_like(t, delta_p_pa))
    force = predict_trajectory(kin, traj)
    moving = t >= lead
    return _capacity_ratio(float(np.max(force[moving])), float(np.min(force[moving])), actuator_force_limits_n(kin.proto))


def _grid(low: float, high: float) -> list[float]:
    return [low + k * DELTA_P_STEP_PA for k in range(int(round((high - low) / DELTA_P_STEP_PA)) + 1)]


def highest_delta_p(margin_of, candidates: list[float]) -> float | None:
    """The highest Δp among `candidates` (ascending) whose margin is at least FORCE_MARGIN, by bisection
    (the forces grow with Δp); None if even the lowest fails."""
    lo, hi = -1, len(candidates)  # candidates[lo] passes (or none), candidates[hi] fails (or none)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if margin_of(candidates[mid]) >= FORCE_MARGIN:
            lo = mid
        else:
            hi = mid
    return candidates[lo] if lo >= 0 else None


def design(proto: Prototype) -> list[StepDesign]:
    """The campaign's steps for a parameter file (see the module docstring); ValueError when no Δp down
    to MIN_DELTA_P_PA keeps the margin."""
    kin = kinematics(proto)
    dmap = DisplacementMap(kin)
    l14 = {d: dmap.l14_at(d) for d in DISPLACEMENTS}
    grid = _grid(MIN_DELTA_P_PA, MAX_DELTA_P_PA)

    def moves_margin(dp: float) -> float:
        pairs = [(a, b, SETTLING_TIMES_S[-1], rpm) for rpm in SPEEDS_RPM for a, b in zip(DISPLACEMENTS, DISPLACEMENTS[1:])]
        ends = (DISPLACEMENTS[0], DISPLACEMENTS[-1])
        pairs += [(a, b, ts, SPEEDS_RPM[0]) for ts in SETTLING_TIMES_S for a, b in (ends, ends[::-1])]
        holds = min(min(hold_margins(kin, l14[d], [dp])) for d in DISPLACEMENTS)
        return min([holds] + [move_margin(kin, l14[a], l14[b], ts, rpm, dp) for a, b, ts, rpm in pairs])

    moves_dp = highest_delta_p(moves_margin, grid)
    if moves_dp is None:
        raise ValueError(f"{proto.source}: no Δp down to {MIN_DELTA_P_PA / 1e6:g} MPa keeps the moves within "
                         f"the actuators' capacity with a {FORCE_MARGIN:g}× margin")
    high = {d: highest_delta_p(lambda dp, d=d: hold_margins(kin, l14[d], [dp])[0], [p for p in grid if p >= moves_dp])
            or moves_dp for d in DISPLACEMENTS}
    low = {d: max(MIN_DELTA_P_PA, DELTA_P_STEP_PA * math.floor(high[d] / 2 / DELTA_P_STEP_PA)) for d in DISPLACEMENTS}
    margins = {(d, dp): m for d in DISPLACEMENTS for dp, m in zip((high[d], low[d]), hold_margins(kin, l14[d], [high[d], low[d]]))}
    steps: list[StepDesign] = []
    hold_s = HOLD_START_S + DITHER_PERIODS * DITHER_PERIOD_S

    def holds_at(d: float, rpm: float) -> None:
        for dp in (high[d], low[d]):
            steps.append(StepDesign(f"hold {d:.0%} at {rpm:g} rpm, {dp / 1e6:g} MPa", rpm, dp, d, hold_s, dither=True,
                                    margin=margins[(d, dp)]))

    def move(a: float, b: float, rpm: float, ts: float, full: bool = False) -> None:
        margin = move_margin(kin, l14[a], l14[b], ts, rpm, moves_dp)
        steps.append(StepDesign(f"{a:.0%} -> {b:.0%} at {rpm:g} rpm, Eq 7, Ts {ts * 1e3:g} ms", rpm, moves_dp, b,
                                round(2 * ts + MOVE_HOLD_S, 3), ts, margin=margin, full_move=full))

    slow, fast = SPEEDS_RPM
    for i, d in enumerate(DISPLACEMENTS):
        if i:
            move(DISPLACEMENTS[i - 1], d, slow, SETTLING_TIMES_S[-1])
        holds_at(d, slow)
    ends = (DISPLACEMENTS[-1], DISPLACEMENTS[0])
    for ts in SETTLING_TIMES_S:
        move(*ends, slow, ts, full=True)
        move(*ends[::-1], slow, ts, full=True)
    back = DISPLACEMENTS[::-1]
    for i, d in enumerate(back):
        if i:
            move(back[i - 1], d, fast, SETTLING_TIMES_S[-1])
        holds_at(d, fast)
    return steps


def hold_within(kin: MotorKinematics, dmap: DisplacementMap, displacement: float) -> float:
    """A hold's band (fraction of full displacement): `HOLD_TRACKING_M` of l14 through the map's slope."""
    l14 = float(dmap.l14_at(displacement))
    low, high = kin.fractional_displacement([l14 - HOLD_TRACKING_M, l14 + HOLD_TRACKING_M])
    return math.ceil(abs(float(high - low)) / 2 * 1000 - 1e-9) / 1000


def campaign_text(proto: Prototype, steps: list[StepDesign]) -> str:
    """The campaign file for the designed steps, with the margins as comments."""
    retract, extend = actuator_force_limits_n(proto)
    kin = kinematics(proto)
    dmap = DisplacementMap(kin)
    gains = load_campaign(DEFAULT_CAMPAIGN).gains
    lines = [
        "# The identification campaign: what `vdlm-hil identify` fits the model to (README, \"Identifying the",
        "# model on a rig\"). Written by `python -m vdlm_hil.identify.design` from the parameter file",
        f"# {proto.source.rsplit('/', 1)[-1]}; run it again when the model changes (tests/test_identify.py checks the margins).",
        "#",
        "# Holds at 100 ... 55 % displacement at two Δp and two speeds, each with a dither of",
        f"# ±{DITHER_AMPLITUDE_M * 1e3:g} mm of l14 over {DITHER_PERIOD_S:g} s (the DAM slides both ways: the friction band; the paper's",
        "# §3.1 averages the two directions), moves between them, and 100 <-> 55 % both ways at",
        f"# T_s {' and '.join(f'{t * 1e3:g}' for t in SETTLING_TIMES_S)} ms. The Δp are the model's: at each step a rig whose forces are",
        f"# {FORCE_MARGIN:g}× the model's (peak over a force period with the friction band, at l14 ± the dither ± the",
        "# Hall's ±1 mm; along a move with inertia and friction) stays within the actuators' capacity at the",
        f"# 10.34 MPa supply: {extend / 1e3:.2f} kN extending, {-retract / 1e3:.2f} kN retracting. `margin` below is that",
        "# capacity over the model's largest force (at least 1.3). No criterion judges the model here (the rig",
        "# is the one to be measured): the holds are judged on tracking, the moves on settling.",
        "",
        "[campaign]",
        'name = "identification"',
        'operator = "ci"',
        'rig = "simulated prototype (plant/prototype.toml)"',
        f'description = "holds at {len(DISPLACEMENTS)} displacements x 2 dp x 2 speeds with a dither, moves at two settling times"',
        "period_s = 0.001",
        "seed = 0",
        "initial_displacement = 1.0",
        "",
        "[controller]",
        "# As campaigns/default.toml (`vdlm-hil tune --speed-rpm 40 --delta-p-pa 22e6 --displacement 0.975 --settling-time-s 0.08`).",
        f"kp_per_m = {gains.kp_per_m:g}",
        f"ki_per_m_s = {gains.ki_per_m_s:g}",
        "",
        "[safety]",
        "safe_valve_command = 0.0",
        "stale_periods = 20",
        "max_actuator_pressure_pa = 16.0e6",
        "position_margin_m = 0.0015",
        "overrun_budget = 200",
    ]
    for s in steps:
        lines += ["", "[[step]]", f'name = "{s.name}"', f"speed_rpm = {s.speed_rpm:g}", f"delta_p_pa = {s.delta_p_pa:.4g}",
                  f"displacement = {s.displacement:g}" + f"   # l14 {dmap.l14_at(s.displacement) * 1e3:.2f} mm; margin {s.margin:.2f}"]
        if s.settling_time_s is not None:
            lines.append(f"settling_time_s = {s.settling_time_s:g}")
        lines.append(f"duration_s = {s.duration_s:g}")
        if s.dither:
            lines += [f"dither_amplitude_m = {DITHER_AMPLITUDE_M:g}", f"dither_period_s = {DITHER_PERIOD_S:g}",
                      "[step.criteria]", f"hold_after_s = {HOLD_START_S:g}",
                      f"hold_within = {hold_within(kin, dmap, s.displacement):g}"]
        elif s.full_move:
            lines += ["[step.criteria]", f"settle_within_s = {s.settling_time_s + 0.1:g}"]
        else:  # the 2 % band of a short move is narrower than the DAM's motion under the load's ripple
            lines += ["[step.criteria]", f"hold_after_s = {2 * s.settling_time_s:g}",
                      f"hold_within = {hold_within(kin, dmap, s.displacement):g}"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vdlm_hil.identify.design", description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file (TOML)")
    args = parser.parse_args(argv)
    proto = load_prototype(args.params)
    sys.stdout.write(campaign_text(proto, design(proto)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
