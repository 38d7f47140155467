"""Batched Newton–Euler balance solve with friction: module-steps per second (median).

Run: python bench/bench_dynamics.py [--repeats N] [--steps N]
Goal (issue 3): at least 200 000 module-steps/s on the 2-core development machine. Two cases:
an adjustment (the DAM moves: one friction iteration loop per step) and constant displacement (the
DAM is still: the mid-point of the extending/retracting band needs two more loops), each with the
joint forces and with the actuator force alone (`joints=False`, what a sweep's summary needs), and
frictionless. Wall and CPU time (the process's own: steadier on a shared machine) are both printed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from plant.dynamics import InverseDynamics
from plant.kinematics import MotorKinematics
from plant.parameters import load_prototype
from plant.reference_motion import constant_motion, step_motion


def _pressure(kin, cam):
    local = cam[None, :] - kin.module_angles[:, None]
    return 2e6 + 33e6 * 0.5 * (1 + np.tanh(8 * np.sin(np.mod(-kin.n_lobes * local, 2 * np.pi))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args()
    kin = MotorKinematics(load_prototype())
    dyn = InverseDynamics(kin)
    speed = -96 * 2 * np.pi / 60
    t = np.linspace(0.0, 0.2, args.steps)
    cases = {
        "adjusting 100->50 %, T_s 50 ms": step_motion(t, 0.121, 0.150, 0.05, t_step_s=-0.001),
        "constant 100 %": constant_motion(t, 0.121),
    }
    variants = {"friction, joint forces": {}, "friction, actuator force only": {"joints": False},
                "frictionless": {"friction": False}}
    for name, mo in cases.items():
        st = kin.solve(speed * t, mo.l14_m, mo.l14_dot_m_s, mo.l14_ddot_m_s2, speed)
        p = _pressure(kin, speed * t)
        for variant, options in variants.items():
            dyn.solve(st, p, **options)
            walls, cpus, iterations = [], [], 0
            for _ in range(args.repeats):
                wall, cpu = time.perf_counter(), time.process_time()
                iterations = dyn.solve(st, p, **options).friction_iterations
                walls.append(time.perf_counter() - wall)
                cpus.append(time.process_time() - cpu)
            wall, cpu = statistics.median(walls), statistics.median(cpus)
            n = kin.n_modules * args.steps
            print(f"{name}, {variant} ({iterations} iterations at most): median {wall * 1e3:.0f} ms wall "
                  f"-> {n / wall:,.0f} module-steps/s; CPU {cpu * 1e3:.0f} ms -> {n / cpu:,.0f} module-steps/s")


if __name__ == "__main__":
    main()
