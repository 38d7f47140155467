"""`vdlm-hil tune`: PI gains for the displacement loop from a linearised model of the simulated rig.

Linearisation: the simulated rig is held at the operating point (speed, Δp, displacement) by a
proportional controller in the run's loop (`ControlLoop` on the `sim` backend), then the valve is opened by ±`PROBE_COMMAND` for 25 ms each way; the
actuator's speed per unit command is the gain Kv [m/s] of the integrator the valve and actuator
make. It differs between extending and retracting (the load's sign; up to 4× here), so a design is
for one direction or for the mean of both. With the spool's
second-order dynamics from the parameter file: P(s) = Kv/s · ωs²/(s² + 2ζωs·s + ωs²), discretised by
zero-order hold at the loop period (the loop reads, then writes in the same period: no extra delay).

Design: the discrete PI of `vdlm_hil.run.controller` (u = kp·e + Σ ki·T·e) with its integral corner a
fifth of the crossover (ki = kp·ωc/5, phase margin near 70° before the spool's lag); the crossover
ωc = kp·Kv is scanned so that the discrete closed loop's 2 % settling time (or its −3 dB bandwidth)
comes closest to the request. python-control gives the models, the margins and the responses.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np

from plant.errors import OptionError, output_folder
from plant.parameters import DEFAULT_PARAMETER_FILE, Prototype, load_prototype
from vdlm_hil.run.controller import PiGains, settling_time

if TYPE_CHECKING:  # python-control, scipy.signal and the rig load in seconds: imported where used,
    import control as ct  # so that the CLI starts fast

    from plant.kinematics import MotorKinematics

PROBE_COMMAND = 0.05
"""Valve opening of the linearisation (5 %: moves the DAM well past stick, stays far from saturation)."""
HOLD_GAIN_PER_M = 150.0
"""Proportional gain that holds the rig at the operating point before the probe."""
INTEGRAL_RATIO = 5.0
"""Crossover over the PI's integral corner."""
SCAN_HORIZON_S = 2.0
"""Length of the step responses the design compares (settling times up to about a second)."""


@dataclass(frozen=True)
class TuneResult:
    """Gains and what the linear model predicts for them."""

    kv_m_s: float  # actuator speed per unit valve command at the operating point
    gains: PiGains
    period_s: float
    crossover_rad_s: float
    gain_margin: float  # factor (inf if the phase never crosses -180°)
    phase_margin_deg: float
    predicted_settling_s: float  # 2 % settling of a setpoint step
    bandwidth_hz: float  # closed loop, -3 dB
    plant: ct.TransferFunction  # discrete plant
    closed_loop: ct.TransferFunction  # discrete, reference → l14


@dataclass(frozen=True)
class ValveGain:
    """Actuator speed per unit valve command [m/s] at an operating point, extending and retracting."""

    extend_m_s: float
    retract_m_s: float

    def towards(self, direction: float) -> float:
        """The gain for a move in `direction` (> 0 extends, < 0 retracts, 0: the mean of both)."""
        if direction > 0:
            return self.extend_m_s
        if direction < 0:
            return self.retract_m_s
        return 0.5 * (self.extend_m_s + self.retract_m_s)


def linearise(proto: Prototype, kin: MotorKinematics, speed_rpm: float, delta_p_pa: float, l14_m: float,
              period_s: float, seed: int = 0, displacement_map=None) -> ValveGain:
    """The valve gains of the simulated rig at the operating point (module docstring): the rig starts
    at l14_m with its load balanced and is held there by the run's loop (`ControlLoop` on the `sim`
    backend, a proportional controller on the Hall reading, the standard alarms; the loop's bumpless
    start makes it hold the position it starts from, whatever the Hall sensor's offset); the probe
    then opens the valve by hand and follows the rig's true length."""
    from drivers.daq import Readiness, Status
    from drivers.sim import SimDaq
    from plant.rig import Rig
    from vdlm_hil.run.controller import PiController, PiGains, hold_reference
    from vdlm_hil.run.estimator import Estimator
    from vdlm_hil.run.loop import ControlLoop, LoopConfig, Outcome
    from vdlm_hil.run.safety import CONTROL_CHANNELS, Safety, SafetyConfig
    from vdlm_hil.run.samples import EventLog, SampleRing

    hold = int(round(0.4 / period_s))  # the pressures and the spool settle
    probe = int(round(0.025 / period_s))
    est = Estimator(kin, displacement_map)
    gains = []
    for sign in (1.0, -1.0):
        daq = SimDaq(Rig(proto, speed_rpm, delta_p_pa, l14_m, seed=seed, kin=kin), period_s)
        events = EventLog()
        loop = ControlLoop(daq, est, Safety(SafetyConfig(), est, events, period_s),
                           PiController(PiGains(HOLD_GAIN_PER_M, 0.0), period_s), SampleRing(hold + 1), events,
                           LoopConfig(period_s))
        with daq:
            if daq.activate(Readiness(CONTROL_CHANNELS)) is not Status.SUCCESS:
                raise RuntimeError(f"the simulated rig did not start: {daq.reason}")
            result = loop.run_step(hold_reference(l14_m, hold), 0)
            if result.outcome is not Outcome.COMPLETED:
                raise RuntimeError(f"the hold before the probe at l14 = {l14_m:.4f} m did not complete: {result}")
            track = []
            for k in range(hold, hold + probe):
                daq.write(k * period_s, period_s, sign * PROBE_COMMAND)
                track.append(daq.rig.truth().l14_m)
        last = int(round(0.010 / period_s))  # the last 10 ms: spool open, speed steady
        gains.append((track[-1] - track[-1 - last]) / (last * period_s) / (sign * PROBE_COMMAND))
    return ValveGain(*gains)


def plant_model(kv_m_s: float, proto: Prototype, period_s: float) -> ct.TransferFunction:
    """The discrete valve-and-actuator model: integrator with the spool's second-order lag, ZOH."""
    import control as ct

    from plant.servo_hydraulics import ServoCircuit

    c = ServoCircuit.from_prototype(proto)
    continuous = ct.tf([kv_m_s * c.wn**2], [1.0, 2 * c.zeta * c.wn, c.wn**2, 0.0])
    return ct.sample_system(continuous, period_s, method="zoh")


def pi_transfer(gains: PiGains, period_s: float) -> ct.TransferFunction:
    """The controller of `vdlm_hil.run.controller.PiController`: kp + ki·T·z/(z − 1)."""
    import control as ct

    return ct.tf([gains.kp_per_m + gains.ki_per_m_s * period_s, -gains.kp_per_m], [1.0, -1.0], period_s)


def _step_response(closed: ct.TransferFunction, n: int) -> np.ndarray:
    """Unit step response of a discrete SISO transfer function over n periods (scipy's filter:
    a thousand times faster than a state-space simulation, which matters inside the design scan)."""
    from scipy.signal import lfilter

    num, den = np.atleast_1d(closed.num[0][0]), np.atleast_1d(closed.den[0][0])
    return lfilter(np.r_[np.zeros(len(den) - len(num)), num], den, np.ones(n))


def evaluate(plant_d: ct.TransferFunction, kv_m_s: float, gains: PiGains, period_s: float,
             margins: bool = True) -> TuneResult:
    """Settling, bandwidth and (if `margins`) the gain and phase margins of the loop with these gains."""
    import control as ct

    loop = pi_transfer(gains, period_s) * plant_d
    closed = ct.feedback(loop, 1)
    gm = pm = math.nan
    if margins:
        gm, pm = (float(x) for x in ct.stability_margins(loop, method="frd")[:2])
    if np.all(np.abs(ct.poles(closed)) < 1.0):
        n = int(round(SCAN_HORIZON_S / period_s))
        settle = settling_time(np.arange(n) * period_s, _step_response(closed, n), 0.0, 1.0)
        w = np.logspace(-1, math.log10(math.pi / period_s) - 1e-6, 2000)
        below = np.flatnonzero(np.abs(closed(np.exp(1j * w * period_s))) < 1 / math.sqrt(2))
        bandwidth = float(w[below[0]] / (2 * math.pi)) if below.size else math.inf
    else:
        settle, bandwidth = math.nan, math.nan
    return TuneResult(kv_m_s, gains, period_s, gains.kp_per_m * kv_m_s, gm, pm, settle, bandwidth, plant_d, closed)


def design(plant_d: ct.TransferFunction, kv_m_s: float, period_s: float, settling_time_s: float | None = None,
           bandwidth_hz: float | None = None) -> TuneResult:
    """The slowest PI (module docstring) whose predicted settling time or bandwidth meets the request,
    or its slower neighbour in the scan if that is closer; ValueError below 30° of phase margin."""
    if (settling_time_s is None) == (bandwidth_hz is None):
        raise ValueError("give exactly one of settling_time_s and bandwidth_hz")
    if not kv_m_s > 0:
        raise ValueError(f"the valve gain must be > 0 at the operating point, got {kv_m_s!r} m/s")
    best, previous = None, None
    for wc in np.logspace(0.5, math.log10(0.5 * math.pi / period_s), 200):  # slow to fast: the first crossing
        kp = wc / kv_m_s
        r = evaluate(plant_d, kv_m_s, PiGains(float(kp), float(kp * wc / INTEGRAL_RATIO)), period_s, margins=False)
        value = r.predicted_settling_s if settling_time_s else r.bandwidth_hz
        if not math.isfinite(value):
            continue
        reached = value <= settling_time_s if settling_time_s else value >= bandwidth_hz
        if reached:
            goal = settling_time_s or bandwidth_hz
            best = r if previous is None or abs(value - goal) <= abs(previous[0] - goal) else previous[1]
            break
        previous = (value, r)
    if best is None:
        raise OptionError("no stable PI reaches the request")
    r = evaluate(plant_d, kv_m_s, best.gains, period_s)
    if not r.phase_margin_deg >= 30.0:
        raise OptionError(f"the closest design has a phase margin of only {r.phase_margin_deg:.0f}°: ask for less")
    return r


def predict(result: TuneResult, reference_m: np.ndarray, start_m: float) -> np.ndarray:
    """The linear closed loop's l14 [m] along a reference sampled at the loop period, starting at rest."""
    import control as ct

    t = np.arange(len(reference_m)) * result.period_s
    return start_m + ct.forced_response(result.closed_loop, t, np.asarray(reference_m) - start_m).outputs


def write_figure(result: TuneResult, path: Path) -> Path:
    """Bode plot of the open loop and the closed loop's step response."""
    import control as ct
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loop = pi_transfer(result.gains, result.period_s) * result.plant
    w = np.logspace(0, math.log10(math.pi / result.period_s) - 1e-6, 600)
    resp = loop(np.exp(1j * w * result.period_s))
    fig, (ax_m, ax_p, ax_s) = plt.subplots(3, 1, figsize=(7, 9))
    ax_m.semilogx(w, 20 * np.log10(np.abs(resp)))
    ax_m.axhline(0, color="grey", lw=0.5)
    ax_m.set_ylabel("open loop |L| [dB]")
    ax_m.set_title(f"kp {result.gains.kp_per_m:.4g} /m, ki {result.gains.ki_per_m_s:.4g} /(m·s): "
                   f"GM {20 * math.log10(result.gain_margin):.1f} dB, PM {result.phase_margin_deg:.0f}°")
    ax_p.semilogx(w, np.degrees(np.unwrap(np.angle(resp))))
    ax_p.axhline(-180, color="grey", lw=0.5)
    ax_p.set_ylabel("phase [°]")
    ax_p.set_xlabel("ω [rad/s]")
    n = int(round(max(3 * result.predicted_settling_s, 0.1) / result.period_s))
    t = np.arange(n) * result.period_s
    ax_s.plot(t, ct.forced_response(result.closed_loop, t, np.ones(n)).outputs)
    ax_s.axvline(result.predicted_settling_s, color="grey", ls="--")
    ax_s.axhspan(0.98, 1.02, color="grey", alpha=0.2)
    ax_s.set_xlabel("t [s]")
    ax_s.set_ylabel("l14 / step")
    ax_s.set_title(f"step: settles (2 %) in {1e3 * result.predicted_settling_s:.1f} ms")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tune_at(proto: Prototype, kin: MotorKinematics, speed_rpm: float, delta_p_pa: float, displacement: float,
            period_s: float, settling_time_s: float | None = None, bandwidth_hz: float | None = None,
            direction: float = 0.0, seed: int = 0) -> TuneResult:
    """Linearise at the operating point for moves in `direction` (ValveGain.towards) and design."""
    from vdlm_hil.run.estimator import DisplacementMap

    l14 = DisplacementMap(kin).l14_at(displacement)
    kv = linearise(proto, kin, speed_rpm, delta_p_pa, l14, period_s, seed).towards(direction)
    return design(plant_model(kv, proto, period_s), kv, period_s, settling_time_s, bandwidth_hz)


def _command(args: argparse.Namespace) -> int:
    from plant.kinematics import MotorKinematics

    for option, value in (("--settling-time-s", args.settling_time_s), ("--bandwidth-hz", args.bandwidth_hz),
                          ("--period-s", args.period_s), ("--speed-rpm", args.speed_rpm)):
        if value is not None and not value > 0:
            raise OptionError(f"{option}: must be > 0, got {value:g}")
    if not args.delta_p_pa >= 0:
        raise OptionError(f"--delta-p-pa: must be >= 0, got {args.delta_p_pa:g}")
    if not 0.5 <= args.displacement <= 1.0:
        raise OptionError(f"--displacement: must lie in [0.5, 1.0], got {args.displacement:g}")
    proto = load_prototype(args.params)
    out = output_folder(args.out)  # an unwritable folder stops here, before any work
    if args.settling_time_s is None and args.bandwidth_hz is None:
        args.settling_time_s = 0.1
    direction = {"both": 0.0, "extend": 1.0, "retract": -1.0}[args.direction]
    r = tune_at(proto, MotorKinematics(proto), args.speed_rpm, args.delta_p_pa, args.displacement, args.period_s,
                args.settling_time_s, args.bandwidth_hz, direction)
    gm_db = 20 * math.log10(r.gain_margin) if math.isfinite(r.gain_margin) else math.inf
    print(f"operating point: {args.speed_rpm:g} rpm, Δp {args.delta_p_pa / 1e6:g} MPa, displacement "
          f"{100 * args.displacement:g} %; valve gain Kv {r.kv_m_s:.4g} m/s per unit command")
    print(f"kp_per_m = {r.gains.kp_per_m:.6g}")
    print(f"ki_per_m_s = {r.gains.ki_per_m_s:.6g}")
    print(f"crossover {r.crossover_rad_s:.4g} rad/s; gain margin {gm_db:.1f} dB; phase margin {r.phase_margin_deg:.1f}°")
    print(f"predicted settling time (2 %) {1e3 * r.predicted_settling_s:.1f} ms; closed-loop bandwidth "
          f"{r.bandwidth_hz:.3g} Hz; discretised at {1e3 * args.period_s:g} ms")
    print(f"figure: {write_figure(r, out / 'tune.png')}")
    return 0


def add_parser(sub) -> None:
    """Register `vdlm-hil tune`."""
    p = sub.add_parser("tune", help="design the PI displacement controller on the linearised simulated rig")
    p.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file (TOML)")
    p.add_argument("--speed-rpm", type=float, default=40.0)
    p.add_argument("--delta-p-pa", type=float, default=5e6)
    p.add_argument("--displacement", type=float, default=0.75, help="operating point, fraction of full (default 0.75)")
    goal = p.add_mutually_exclusive_group()
    goal.add_argument("--settling-time-s", type=float, help="2 %% settling time of a setpoint step (default 0.1)")
    goal.add_argument("--bandwidth-hz", type=float, help="closed-loop -3 dB bandwidth instead")
    p.add_argument("--direction", choices=("both", "extend", "retract"), default="both",
                   help="moves the design is for: the valve gain differs with the load's sign (default: their mean)")
    p.add_argument("--period-s", type=float, default=1e-3, help="loop period (default 0.001)")
    p.add_argument("--out", default="logs/tune", help="folder for tune.png (default: logs/tune)")
    p.set_defaults(func=_command)
