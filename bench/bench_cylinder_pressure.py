"""Median wall time of the cylinder pressures over one revolution at 96 rpm, Δp = 33 MPa, 100 %.

    python bench/bench_cylinder_pressure.py [--repeats N]

Times `plant.cylinder_pressure.motor_pressures` (kinematics on a 0.25 ms grid, then the pressures at
the default largest step) and, apart, the pressure integration alone on the same kinematics.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from plant.cylinder_pressure import integrate_pressures, motor_pressures
from plant.kinematics import MotorKinematics
from plant.parameters import load_prototype
from plant.reference_motion import constant_motion
from timing import timed

SPEED_RAD_S = -96.0 * 2.0 * math.pi / 60.0  # clockwise: the paper's motoring direction
DELTA_P_PA = 33e6
OUTPUT_STEP_S = 2.5e-4


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    repeats = parser.parse_args().repeats
    proto = load_prototype()
    kinematics = MotorKinematics(proto)
    revolution_s = 2.0 * math.pi / abs(SPEED_RAD_S)
    t = np.linspace(0.0, revolution_s, round(revolution_s / OUTPUT_STEP_S) + 1)
    motion = constant_motion(t, proto.motor.l14_full_m)
    whole, _ = timed(lambda: motor_pressures(kinematics, SPEED_RAD_S, DELTA_P_PA, t, motion), repeats, warmup=True)

    angle = SPEED_RAD_S * t
    lk = kinematics.solve(angle, motion.l14_m, 0.0, 0.0, SPEED_RAD_S).linkage
    p_low = proto.cylinder.low_pressure_pa
    pressures = lambda: integrate_pressures(proto, t, lk.s, lk.s_dot, angle, -1, p_low + DELTA_P_PA, p_low)  # noqa: E731
    alone, last = timed(pressures, repeats, warmup=True)
    steps = last.steps

    print(f"one revolution at 96 rpm, dp = 33 MPa, 100 %: {t.size} output points, {steps} steps x {proto.motor.n_pistons} cylinders")
    print(f"  motor_pressures (kinematics + pressures): median {whole * 1e3:.1f} ms over {repeats} runs")
    print(f"  integrate_pressures alone:                median {alone * 1e3:.1f} ms over {repeats} runs")


if __name__ == "__main__":
    main()
