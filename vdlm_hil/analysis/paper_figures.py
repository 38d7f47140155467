"""The analogues of the paper's Figs 9–12 as PNGs (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from plant.analysis import Analysis, MotorModel  # noqa: E402
from vdlm_hil.analysis.sweep import Case  # noqa: E402


def _time_ms(a: Analysis) -> np.ndarray:
    return (a.t_s - a.t_step_s) * 1e3


def fig9(a: Analysis, path: Path) -> None:
    """Single piston (module 0) during a 100 → 50 % adjustment: position, pressure, force, torque."""
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    t = _time_ms(a)
    ax[0].plot(t, a.piston_s_m[0] * 1e3, lw=0.8)
    ax[0].set_ylabel("piston position [mm]")
    ax[1].plot(t, a.cylinder_pressure_pa[0] / 1e6, lw=0.8)
    ax[1].set_ylabel("cylinder pressure [MPa]")
    for y, label in ((a.actuator_force_n, "inertia + friction"), (a.actuator_force_no_friction_n, "inertia, no friction"),
                     (a.actuator_force_no_inertia_n, "friction, no inertia"), (a.actuator_force_pressure_only_n, "pressure only")):
        ax[2].plot(t, y / 1e3, lw=0.8, label=label)
    ax[2].set_ylabel("actuator force [kN]")
    ax[2].legend(fontsize=7, ncol=2)
    ax[3].plot(t, a.module_torque_n_m[0], lw=0.8, label="computed (module 0)")
    ax[3].plot(t, a.ideal_torque_n_m[0], lw=0.8, ls="--", label="ideal, Eq 38")
    ax[3].set_ylabel("torque [N·m]")
    ax[3].set_xlabel("time from the start of the adjustment [ms]")
    ax[3].legend(fontsize=7)
    fig.suptitle(f"Fig 9 analogue: 100 → 50 % in {a.settling_time_s:.1f} s, {a.speed_rpm:.0f} rpm, Δp = {a.delta_p_pa / 1e6:.0f} MPa")
    _save(fig, path)


def fig10(series: dict, path: Path) -> None:
    """Actuator force for three settling times, decreasing (a) and increasing (b) displacement."""
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for panel, prefix, title in ((ax[0], "dec", "(a) 100 → 50 %"), (ax[1], "inc", "(b) 50 → 100 %")):
        for key in sorted(k for k in series if k.startswith(prefix)):
            a = series[key]
            panel.plot(_time_ms(a), a.actuator_force_n / 1e3, lw=0.8, label=f"T_s = {a.settling_time_s * 1e3:.0f} ms")
        panel.set_title(title)
        panel.set_xlabel("time from the start of the adjustment [ms]")
        panel.legend(fontsize=8)
    ax[0].set_ylabel("actuator force [kN]")
    fig.suptitle("Fig 10 analogue: 96 rpm, Δp = 33 MPa")
    _save(fig, path)


def fig11(summaries: dict, model: MotorModel, path: Path) -> None:
    """Peak force magnitude against settling time, per speed, pressure and direction."""
    full, half = model.proto.motor.l14_full_m, model.proto.motor.l14_half_m
    speeds = sorted({k.speed_rpm for k in summaries if k.settling_time_s})
    pressures = sorted({k.delta_p_pa for k in summaries if k.settling_time_s})
    fig, ax = plt.subplots(len(pressures), 2, figsize=(11, 4 * len(pressures)), sharex=True, squeeze=False)
    for i, dp in enumerate(pressures):
        for j, (start, end, name) in enumerate(((full, half, "100 → 50 %"), (half, full, "50 → 100 %"))):
            panel = ax[i, j]
            for speed in speeds:
                pts = sorted((k.settling_time_s, v.max_abs_force_n) for k, v in summaries.items()
                             if k.speed_rpm == speed and k.delta_p_pa == dp and k.l14_start_m == start and k.l14_end_m == end)
                ts, f = zip(*pts)
                panel.plot(np.array(ts) * 1e3, np.array(f) / 1e3, "o-", ms=3, label=f"{speed:.0f} rpm")
                const = summaries[Case(speed, dp, end)].max_abs_force_n
                panel.axhline(const / 1e3, lw=0.6, ls=":", color=panel.lines[-1].get_color())
            panel.set_title(f"{name}, Δp = {dp / 1e6:.0f} MPa (dotted: constant at the end position)", fontsize=9)
            panel.set_ylabel("max |actuator force| [kN]")
            panel.legend(fontsize=7)
    for panel in ax[-1]:
        panel.set_xlabel("settling time T_s [ms]")
    fig.suptitle("Fig 11 analogue: actuation forces, motoring clockwise")
    _save(fig, path)


def fig12(series: dict, path: Path) -> None:
    """Flow to the actuators for the adjustments 100 → 50 % at several settling times."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for key in ("dec0.019", "flow25", "flow50", "dec0.15"):
        a = series[key]
        ax.plot(_time_ms(a), a.actuator_flow_m3_s * 60e3, lw=0.9, label=f"T_s = {a.settling_time_s * 1e3:.0f} ms")
    ax.set_xlabel("time from the start of the adjustment [ms]")
    ax.set_ylabel("actuator flow [l/min]")
    ax.set_title("Fig 12 analogue: 100 → 50 %, both actuators, rig's areas")
    ax.legend(fontsize=8)
    _save(fig, path)


def draw_figures(out: Path, series: dict, summaries: dict, model: MotorModel) -> None:
    out.mkdir(parents=True, exist_ok=True)
    fig9(series["fig9"], out / "fig9.png")
    fig10(series, out / "fig10.png")
    fig11(summaries, model, out / "fig11.png")
    fig12(series, out / "fig12.png")


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
