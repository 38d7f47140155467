"""`vdlm-hil mechanism`: the displacement table and a drawing of the linkage at 100 % and 50 %."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant.geometry_design import (HOLDING_TARGET, PHASE_LIMIT_DEG, SIZED_EXTENSION_N, SIZED_RETRACTION_N,
                                   SIZING_SETTLING_TIME_S, TRANSMISSION_BOUND_RAD, TRANSMISSION_FLOOR_RAD, Identification,
                                   actuator_force_limits_n, holding_forces_n)
from plant.kinematics import MotorKinematics


MARGIN_PRESSURES_PA = (5e6, 22e6)
"""Δp of the campaigns' steps, where the table reports the holding force and the actuators' margin."""


@dataclass(frozen=True)
class DisplacementRow:
    l14_m: float
    stroke_m: float
    fraction: float
    displacement_m3: float
    holding_force_n: tuple[float, ...]
    """Frictionless mean holding force at each of MARGIN_PRESSURES_PA, 40 rpm quasi-static [N]."""
    margin: tuple[float, ...]
    """Share of the actuators' force in that direction left over (1 − F/F_max; below 0: cannot hold)."""


def displacement_table(kin: MotorKinematics, points: int = 11) -> list[DisplacementRow]:
    """Stroke, fractional displacement and cc/rev at evenly spaced actuator lengths, 100 % → 50 %."""
    m = kin.proto.motor
    l14 = np.linspace(m.l14_full_m, m.l14_half_m, points)
    stroke = kin.stroke(l14)
    volume = m.n_pistons * m.n_lobes * m.piston_area_m2 * stroke
    retract, extend = actuator_force_limits_n(kin.proto)
    forces = np.array([holding_forces_n(kin, l14, dp) for dp in MARGIN_PRESSURES_PA]).T
    margins = 1.0 - np.where(forces >= 0, forces / extend, forces / retract)
    return [DisplacementRow(*row[:4], tuple(map(float, row[4])), tuple(map(float, row[5])))
            for row in zip(l14, stroke, stroke / m.stroke_max_m, volume, forces, margins)]


def format_table(rows: list[DisplacementRow], limits_n: tuple[float, float] | None = None) -> str:
    """The displacement table with the holding force and the actuators' margin at each campaign Δp."""
    heads = "".join(f"   F {dp / 1e6:.0f} MPa [kN]  margin" for dp in MARGIN_PRESSURES_PA)
    lines = [f"  l14 [mm]   stroke [mm]   displacement [%]   [cc/rev]{heads}"]
    for r in rows:
        cells = "".join(f"   {f / 1e3:+13.2f}  {g:+6.0%}" for f, g in zip(r.holding_force_n, r.margin))
        lines.append(f"  {r.l14_m * 1e3:8.2f}   {r.stroke_m * 1e3:11.4f}   {r.fraction * 100:16.2f}   {r.displacement_m3 * 1e6:8.1f}{cells}")
    if limits_n is not None:
        lines.append(f"  holding force: frictionless, quasi-static (positive = extension); margin: share of the "
                     f"actuators' {limits_n[1] / 1e3:+.2f} / {limits_n[0] / 1e3:+.2f} kN left (10.34 MPa supply)")
    return "\n".join(lines)


GEOMETRY_FIELDS = ("theta8_rad", "theta12_full_rad", "tdc_x_m", "tdc_y_m", "fourbar_branch", "rocker_branch", "coupler_side")


def geometry_toml(ident: Identification, seconds: float) -> str:
    """The identified [geometry] values as lines of valid TOML (floats by repr(float)), with the
    targets they meet, the sizing's forces and the kinematic goals' price as comments."""
    g, f, m = ident.proto.geometry, ident.figures, ident.proto.motor
    t, z = HOLDING_TARGET, ident.sizing
    lines = [f"# [geometry] values for {Path(str(ident.proto.source)).name}, identified from {ident.candidates} seeds in {seconds:.1f} s"
             + ("" if ident.feasible else " (NOT every target met: see below)") + ":"]
    for name in GEOMETRY_FIELDS:
        value = getattr(g, name)
        lines.append(f"{name} = {repr(float(value)) if isinstance(value, float) else int(value)}")
    lines += [
        f"# stroke at l14 = {m.l14_half_m * 1e3:.1f} mm: {f.stroke_half_m * 1e3:.4f} mm (target {m.stroke_max_m / 2 * 1e3:.3f} mm, Table 1)",
        f"# holding force at 100 %, {t.speed_rpm:.0f} rpm, {t.delta_p_pa / 1e6:.0f} MPa: {ident.holding_force_n:.1f} N mean, "
        f"{ident.holding_force_peak_n:.1f} N peak magnitude (target {t.force_n:.1f} N, §3.1; "
        f"virtual-work proxy {f.holding_force_proxy_n:.1f} N, offset {ident.offsets.holding_n:.1f} N)",
        f"# holding force at 50 %, same speed and Δp: {ident.half_holding_force_n:.1f} N mean (virtual-work proxy "
        f"{f.holding_forces_proxy_n[-1]:.1f} N; " + ("no target)" if ident.half_force_target_n is None else
                                                     f"study target {ident.half_force_target_n:.1f} N, not a paper number)"),
        f"# largest forces of the paper's grid at T_s >= {SIZING_SETTLING_TIME_S * 1e3:.0f} ms (full model): extension "
        f"{z.extension_n:.0f} N ({_case(z.extension_case, m)}; sizing {SIZED_EXTENSION_N:.0f} N), retraction "
        f"{z.retraction_n:.0f} N ({_case(z.retraction_case, m)}; sizing {SIZED_RETRACTION_N:.0f} N)",
        f"# largest dead-centre phase shift: {f.max_phase_shift_deg:.2f} deg (limit {PHASE_LIMIT_DEG:.0f} deg)",
        f"# worst transmission angle: {f.worst_transmission_deg:.2f} deg (goal {np.rad2deg(TRANSMISSION_BOUND_RAD):.0f} deg, "
        f"floor {np.rad2deg(TRANSMISSION_FLOOR_RAD):.0f} deg)",
        f"# displacement map's slope at 100 %: {abs(f.stroke_slope_full) / m.stroke_max_m / 10:.2f} % per mm of l14",
        f"# dead-centre slopes ds/dl14 where the actuator is fastest (100->50 %, 50->100 %): "
        f"TDC {f.tdc_slopes[0]:+.3f}, {f.tdc_slopes[1]:+.3f}; BDC {f.bdc_slopes[0]:+.3f}, {f.bdc_slopes[1]:+.3f}",
        f"# TDC drift 100 -> 50 %: {f.tdc_drift_rms_m * 1e3:.2f} mm rms; objective {ident.objective:.4g}",
    ]
    return "\n".join(lines)


def _case(case: tuple, m) -> str:
    speed, dp, start, _end, ts = case
    return f"{speed:.0f} rpm, {dp / 1e6:.0f} MPa, {'100->50' if start == m.l14_full_m else '50->100'} %, T_s {ts * 1e3:.0f} ms"


def _draw(ax, kin: MotorKinematics, l14: float, title: str) -> None:
    """One panel: all modules at cam angle 0, the DAM, the pitch curve and the 100 % TDC line."""
    state = kin.solve(0.0, l14)
    joints = kin.joint_positions(state)
    dam = kin.dam
    turn = np.exp(1j * kin.module_angles)
    phi = np.linspace(0, 2 * np.pi, 1400)
    pitch = kin.cam.series(phi) * np.exp(1j * phi)
    ax.plot(pitch.real * 1e3, pitch.imag * 1e3, color="0.55", lw=1.0, ls="--", label="cam pitch curve")
    ring_joint = kin.proto.links.l13_m * np.exp(1j * state.dam.theta13[0])
    link2_joint = kin.proto.links.l12_m * np.exp(1j * state.dam.theta12[0])
    ax.plot(*_xy([dam.actuator_pivot, ring_joint]), color="tab:red", lw=3, label="actuator L14")
    ax.plot(*_xy([0, ring_joint, link2_joint]), color="tab:purple", lw=1.5)
    for j, rot in enumerate(turn):
        o, b, w, c = (p[j, 0] for p in (joints.pivot, joints.rocker_joint, joints.wrist_pin, joints.roller))
        r = link2_joint
        lab = j == 0
        ax.plot(*_xy([0, r * rot]), color="tab:purple", lw=1.5, label="DAM ring" if lab else None)
        ax.plot(*_xy([dam.pivot_1 * rot, o * rot]), color="tab:orange", lw=2, label="DAM link I" if lab else None)
        ax.plot(*_xy([o * rot, r * rot]), color="tab:brown", lw=2, label="DAM link II" if lab else None)
        ax.plot(*_xy([o * rot, b * rot]), color="tab:blue", lw=2, label="rocker" if lab else None)
        ax.fill(*_xy([b * rot, w * rot, c * rot]), color="tab:green", alpha=0.5, label="coupler" if lab else None)
        axis = kin.tdc + np.array([-0.02, 0.03])
        ax.plot(*_xy(axis * rot), color="0.8", lw=0.8)
        ax.plot(*_xy(np.array([w - 0.012, w]) * rot), color="k", lw=5, solid_capstyle="butt", label="piston" if lab else None)
        tdc_line = kin.tdc + 1j * np.array([-0.01, 0.01])
        ax.plot(*_xy(tdc_line * rot), color="k", lw=0.8, ls=":", label="100 % TDC" if lab else None)
        ax.plot(*_xy([o * rot, b * rot, w * rot, c * rot]), "o", color="k", ms=2.5)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")


def _xy(points):
    z = np.asarray(points, dtype=complex)
    return z.real * 1e3, z.imag * 1e3


def draw_mechanism(kin: MotorKinematics, path: Path) -> Path:
    """Write a PNG of the mechanism at 100 % and 50 % displacement (the paper's Fig 4 analogue)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = kin.proto.motor
    fig, axes = plt.subplots(1, 2, figsize=(14, 7), sharex=True, sharey=True)
    for ax, l14, name in zip(axes, (m.l14_full_m, m.l14_half_m), ("100 %", "50 %")):
        stroke = float(kin.stroke(l14)[0])
        _draw(ax, kin, l14, f"{name} displacement: l14 = {l14 * 1e3:.1f} mm, stroke {stroke * 1e3:.2f} mm")
    axes[0].legend(loc="lower left", fontsize=7)
    fig.suptitle("VDLM linkage, all modules at cam angle 0 (module frames turned by 72°)")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
