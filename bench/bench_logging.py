"""Cost of logging a run: the loop's lateness with both loggers off, on in the recorder's thread, and
on in the logger process (same run, alternating blocks), the recorder's throughput in samples/s against the 1 000 a 1 kHz loop needs, and the
size of a minute of files at 1 kHz.

The loop here is a stand-in for the application's: absolute deadlines, sleep to 200 µs before the
deadline then spin, read → fill the ring slot → write on the in-process simulated rig (SimDaq), a
proportional valve command. Run: python bench/bench_logging.py [--block-s 2] [--rounds 8] [--minutes 1] [--switch-interval-s 1e-4]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

from drivers.daq import CHANNEL_INDEX, CHANNELS
from drivers.sim import SimDaq
from plant.kinematics import MotorKinematics
from plant.parameters import load_prototype
from plant.rig import Rig
from vdlm_hil.recording.mcap_log import McapSink
from vdlm_hil.recording.recorder import Recorder
from vdlm_hil.recording.rerun_log import RerunSink
from vdlm_hil.run.samples import EventLog, SampleRing

PERIOD_S = 1e-3
SPIN_S = 2e-4


class StandInLoop:
    """One period of a loop: read, a proportional command towards a stroke setpoint, write, commit."""

    def __init__(self, daq: SimDaq, ring: SampleRing, setpoint_stroke_m: float):
        self.daq, self.ring, self.setpoint = daq, ring, setpoint_stroke_m
        self.k = 0
        self._index = [(name, i) for i, name in enumerate(CHANNELS)]
        self._stroke = CHANNEL_INDEX["actuator_stroke_m"]

    def period(self, lateness_s: float, t_s: float) -> None:
        t0 = time.perf_counter()
        m = self.daq.read(t_s, self.daq.period_s)
        slot = self.ring.slot()
        slot["period"], slot["t_s"], slot["daq_t_s"], slot["lateness_s"] = self.k, t_s, m.t_s, lateness_s
        values = m.values.tolist()
        for name, i in self._index:
            slot[name] = values[i]
        error = self.setpoint - values[self._stroke]
        command = max(-1.0, min(1.0, 150.0 * error))
        slot["valve_command"], slot["pi_p"], slot["setpoint"], slot["step"] = command, command, 0.5, 0
        self.daq.write(t_s, self.daq.period_s, command)
        slot["work_s"] = time.perf_counter() - t0
        self.ring.commit()
        self.k += 1


def run_paced(loop: StandInLoop, seconds: float) -> np.ndarray:
    """Run `loop` at 1 kHz on the wall clock for `seconds`; the lateness of every period run [s].
    Deadlines already missed are skipped, as the application's loop does, so one stall counts once."""
    n = int(seconds / PERIOD_S)
    late = []
    period_ns, spin_ns = int(PERIOD_S * 1e9), int(SPIN_S * 1e9)
    start = time.perf_counter_ns()
    deadline, end = start + period_ns, start + n * period_ns
    while deadline < end:
        wait = deadline - spin_ns - time.perf_counter_ns()
        if wait > 0:
            time.sleep(wait * 1e-9)
        while time.perf_counter_ns() < deadline:
            pass
        lateness = (time.perf_counter_ns() - deadline) * 1e-9
        late.append(lateness)
        loop.period(lateness, (deadline - start) * 1e-9)
        deadline += period_ns
        now = time.perf_counter_ns()
        if now > deadline:
            deadline += (now - deadline) // period_ns * period_ns + period_ns
    return np.array(late)


def recorder(mode: str, ring, events, folder: Path, kin: MotorKinematics) -> Recorder:
    """Both loggers, their work in the recorder's thread or in the logger process."""
    if mode == "thread":
        return Recorder(ring, events, [McapSink(folder / "run.mcap"), RerunSink(folder / "run.rrd", kin)])
    return Recorder(ring, events, [partial(McapSink, folder / "run.mcap"), partial(RerunSink.from_parameters, folder / "run.rrd")],
                    process=True)


MODES = ("off", "thread", "process")


def lateness(kin, proto, block_s: float, rounds: int, out: Path) -> None:
    rig = Rig(proto, speed_rpm=40.0, delta_p_pa=5e6, kin=kin, seed=1)
    ring, events = SampleRing(), EventLog()
    loop = StandInLoop(SimDaq(rig), ring, proto.motor.l14_half_m - proto.servo.actuator_retracted_l14_m)
    run_paced(loop, 0.5)  # warm-up
    results: dict[str, list] = {mode: [] for mode in MODES}
    longest: dict[str, float] = {}
    for r in range(rounds):
        for mode in MODES:
            rec = None
            if mode != "off":
                rec = recorder(mode, ring, events, out / f"{mode}-{r}", kin)
                rec.start({"run_id": f"{mode}-{r}", "bench": "lateness"})  # the child's start-up is outside the block
            results[mode].append(run_paced(loop, block_s))
            if rec is not None:
                report = rec.stop("completed")
                assert not report.errors and report.lost == 0, report
                if mode == "thread":
                    for k, v in report.max_write_s.items():
                        longest[k] = max(longest.get(k, 0.0), v)
    print(f"loop lateness at 1 kHz, {rounds} rounds of {block_s:g} s blocks per mode (sleep + {SPIN_S * 1e6:.0f} µs spin, "
          f"switch interval {sys.getswitchinterval() * 1e3:g} ms):")
    stats = {}
    for mode, blocks in results.items():
        late = np.concatenate(blocks) * 1e6
        stats[mode] = np.percentile(late, [50, 99, 99.9]), late.max(), int(np.sum(late > PERIOD_S * 1e6))
        (p50, p99, p999), worst, overruns = stats[mode]
        block_p99 = float(np.median([np.percentile(b, 99) for b in blocks])) * 1e6
        stats[mode] = stats[mode] + (block_p99,)
        print(f"  loggers {mode:>7}: {late.size:6d} periods  p50 {p50:7.1f} µs   p99 {p99:7.1f} µs   p99.9 {p999:8.1f} µs"
              f"   max {worst:8.1f} µs   late > 1 ms: {overruns:4d}   median of block p99s {block_p99:7.1f} µs")
    for mode in MODES[1:]:
        print(f"  p99 {mode}/off: {stats[mode][0][1] / stats['off'][0][1]:.2f}x pooled, "
              f"{stats[mode][3] / stats['off'][3]:.2f}x median of blocks (goal <= 1.2x)")
    print("  longest single sink write in the thread (the loop may wait that long for the interpreter lock, "
          "less with a short switch interval): "
          + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in longest.items()))


def throughput_and_size(kin, proto, minutes: float, out: Path) -> None:
    n = int(minutes * 60 / PERIOD_S)
    rig = Rig(proto, speed_rpm=40.0, delta_p_pa=5e6, kin=kin, seed=2)
    ring, events = SampleRing(capacity=n), EventLog()
    loop = StandInLoop(SimDaq(rig), ring, proto.motor.l14_half_m - proto.servo.actuator_retracted_l14_m)
    t0 = time.perf_counter()
    for k in range(n):
        loop.period(0.0, k * PERIOD_S)
    print(f"\n{n} periods of the simulated rig in {time.perf_counter() - t0:.1f} s (simulated time)")
    folder = out / "minute"
    for label, chosen in (("mcap", [McapSink(folder / "run.mcap")]), ("rerun", [RerunSink(folder / "run.rrd", kin)])):
        rec = Recorder(ring, events, chosen, yield_s=0.0)
        rec.start({"run_id": "minute", "bench": "throughput"})
        t0 = time.perf_counter()
        report = rec.stop("completed")
        wall = time.perf_counter() - t0
        busy = sum(report.write_s.values())
        print(f"  {label:>5}: {report.samples / busy:9.0f} samples/s inside write ({report.samples / busy / 1000:.0f}x the 1 000/s"
              f" needed), {report.samples / wall:9.0f} samples/s drain to close")
    for name in ("run.mcap", "run.rrd"):
        size = (folder / name).stat().st_size
        print(f"  {name}: {size / 2**20 / minutes:.1f} MiB per minute at 1 kHz")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--block-s", type=float, default=2.0)
    parser.add_argument("--rounds", type=int, default=8, help="rounds of off/thread/process blocks, alternating "
                        "so that the shared machine's load falls on every mode alike")
    parser.add_argument("--switch-interval-s", type=float, default=1e-4,
                        help="interpreter switch interval, as `vdlm-hil run` sets it in real time (default 1e-4)")
    parser.add_argument("--minutes", type=float, default=1.0)
    args = parser.parse_args()
    proto = load_prototype()
    kin = MotorKinematics(proto)
    with tempfile.TemporaryDirectory() as tmp:
        sys.setswitchinterval(args.switch_interval_s)
        lateness(kin, proto, args.block_s, args.rounds, Path(tmp))
        throughput_and_size(kin, proto, args.minutes, Path(tmp))


if __name__ == "__main__":
    main()
