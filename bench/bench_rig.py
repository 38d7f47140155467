"""One 1 ms step of the simulated rig (5 pistons, friction, servo, all sensors): median wall time.

Run: python bench/bench_rig.py [--steps N]
Goal (issue 4): median under 200 µs, i.e. at least 5× faster than real time beside a 1 kHz loop.
Also printed: the step without the sensor read, the kernel's call overhead (zero substeps) and the
CPU time of a step (the process's own: steadier on a shared machine).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from plant.parameters import load_prototype
from plant.rig import Rig


def _median_us(work, steps: int) -> tuple[float, float, float]:
    walls, cpus = [], []
    for k in range(steps):
        wall, cpu = time.perf_counter_ns(), time.process_time_ns()
        work(k)
        walls.append(time.perf_counter_ns() - wall)
        cpus.append(time.process_time_ns() - cpu)
    return statistics.median(walls) / 1e3, float(np.percentile(walls, 99)) / 1e3, statistics.median(cpus) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    rig = Rig(load_prototype(), speed_rpm=40.0, delta_p_pa=22e6)

    def full(k):
        rig.step(0.1 * np.sin(k / 50.0), 1e-3)
        rig.sensors()

    def step_only(k):
        rig.step(0.1 * np.sin(k / 50.0), 1e-3)

    full(0)
    for name, work in (("step of 1 ms + sensor read", full), ("step of 1 ms", step_only),
                       ("kernel call, no substep", lambda k: rig.advance_substeps(0, rig.substep_s, 0.0))):
        med, p99, cpu = _median_us(work, args.steps)
        print(f"{name} ({rig.substep_s * 1e6:.0f} µs substeps): median {med:.1f} µs, p99 {p99:.1f} µs, CPU {cpu:.1f} µs "
              f"over {args.steps} calls" + (f"; real-time factor {1e3 / med:.1f}" if "1 ms" in name else ""))


if __name__ == "__main__":
    main()
