"""CAN path figures: frame latency sender → application over the cross-process socketcand bus and
over python-can's `virtual` bus (median, p99), bare and from the rig node; throughput of the cross-process bus; with the rig
node in another process at 1 kHz, the application's CPU time per period in `read()`; the codec's
cost per frame. The machine is shared: compare figures within one run.

    python bench/bench_can.py
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import can
import numpy as np

from drivers import open_daq
from drivers.can_daq import CanDaq  # noqa: F401 (quiets python-can's socketcand client on partial reads)
from drivers.codec import SENSOR_FRAMES, FrameCodec, MeasurementDecoder
from vdlm_hil.run.rig_command import start_rig_process

N_LATENCY = 3000

# A child process serving socketcand that sends stamped frames: at 1 kHz (latency) or flat out (throughput).
SENDER = """
import sys, time, can
from drivers.socketcand_server import SocketcandServerBus
bus = SocketcandServerBus(port=0)
print(bus.address[1], flush=True)
while bus.n_clients == 0:
    time.sleep(0.01)
time.sleep(0.3)
n, paced = int(sys.argv[1]), sys.argv[2] == "paced"
t = time.perf_counter()
data = bytes(range(8))
for k in range(n):
    bus.send(can.Message(arbitration_id=0x101, data=data, is_extended_id=False, timestamp=time.time()))
    if paced:
        t += 1e-3
        time.sleep(max(0.0, t - time.perf_counter()))
time.sleep(0.5)
bus.shutdown()
"""


def _stats(x) -> str:
    x = np.asarray(x) * 1e6
    return f"median {np.median(x):8.1f} µs   p99 {np.percentile(x, 99):8.1f} µs"


def _socketcand_sender(n: int, paced: bool):
    child = subprocess.Popen([sys.executable, "-c", SENDER, str(n), "paced" if paced else "flat"], stdout=subprocess.PIPE,
                             text=True)
    port = int(child.stdout.readline())
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)
    return child, bus


def latency_socketcand() -> list[float]:
    child, bus = _socketcand_sender(N_LATENCY, paced=True)
    latency = []
    while len(latency) < N_LATENCY:
        msg = bus.recv(timeout=5.0)
        if msg is None:
            break
        latency.append(time.time() - msg.timestamp)
    bus.shutdown()
    child.wait()
    return latency


def throughput_socketcand(n: int = 100_000) -> float:
    child, bus = _socketcand_sender(n, paced=False)
    count, start = 0, None
    while count < n:
        msg = bus.recv(timeout=2.0)
        if msg is None:
            break
        start = start or time.perf_counter()
        count += 1
    rate = count / (time.perf_counter() - start)
    bus.shutdown()
    child.wait()
    return rate


def latency_virtual() -> list[float]:
    rx = can.Bus(interface="virtual", channel="bench_latency")
    tx = can.Bus(interface="virtual", channel="bench_latency", preserve_timestamps=True)

    def send():
        t = time.perf_counter()
        for _ in range(N_LATENCY):
            tx.send(can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False, timestamp=time.time()))
            t += 1e-3
            time.sleep(max(0.0, t - time.perf_counter()))

    sender = threading.Thread(target=send)
    sender.start()
    latency = []
    while len(latency) < N_LATENCY:
        msg = rx.recv(timeout=5.0)
        if msg is None:
            break
        latency.append(time.time() - msg.timestamp)
    sender.join()
    rx.shutdown()
    tx.shutdown()
    return latency


def latency_from_the_node(bus: can.BusABC, n: int = N_LATENCY) -> list[float]:
    """Receive time minus stamp of the rig node's sensor frames: the node stamps a period's frames
    when it starts it, so this includes its rig step and encoding besides the bus."""
    latency = []
    while len(latency) < n:
        msg = bus.recv(timeout=5.0)
        if msg is None:
            break
        if msg.arbitration_id in (0x101, 0x102, 0x103, 0x104):
            latency.append(time.time() - msg.timestamp)
    return latency


def latency_node_socketcand() -> list[float]:
    with start_rig_process() as node, can.Bus(**node.daq_options) as bus:
        return latency_from_the_node(bus)


def latency_node_virtual() -> list[float]:
    from drivers.calibration import NodeSettings
    from drivers.rig_node import RigNode
    from plant.parameters import load_prototype
    from plant.rig import Rig

    node_bus = can.Bus(interface="virtual", channel="bench_node", preserve_timestamps=True)
    app_bus = can.Bus(interface="virtual", channel="bench_node")
    node = RigNode(node_bus, Rig(load_prototype()), NodeSettings())
    stop = threading.Event()
    runner = threading.Thread(target=node.run, args=(stop,))
    runner.start()
    try:
        return latency_from_the_node(app_bus)
    finally:
        stop.set()
        runner.join()
        node_bus.shutdown()
        app_bus.shutdown()


def read_cost_against_the_node(periods: int = 3000):
    """A 1 kHz read/write loop against `vdlm-hil rig` in another process: CPU and wall time per
    read(), frames per read, and the age of the newest sensor frame when read."""
    cpu, wall, frames, age = [], [], [], []
    with start_rig_process() as node, open_daq("can", **node.daq_options) as daq:
        time.sleep(0.5)
        deadline = time.perf_counter()
        for _ in range(periods):
            c0, w0 = time.thread_time(), time.perf_counter()
            m = daq.read(0.0, 1e-3)
            w1, c1 = time.perf_counter(), time.thread_time()
            daq.write(0.0, 1e-3, 0.0)
            cpu.append(c1 - c0)
            wall.append(w1 - w0)
            n = int(m.fresh.sum())
            frames.append(n)
            if n:
                age.append(float(m.age_s.min()))
            deadline += 1e-3
            time.sleep(max(0.0, deadline - time.perf_counter()))
        summary = node.stop()
    return cpu, wall, frames, age, summary


def codec_cost(n: int = 20_000):
    codec, decoder = FrameCodec(receives=()), MeasurementDecoder()
    counts = {"Actuator1CapPressure": 3000, "Actuator1RodPressure": 17000, "ActuatorStroke": 200}
    t0 = time.perf_counter()
    msgs = [codec.encode("RigActuator1", counts, scaling=False) for _ in range(n)]
    t1 = time.perf_counter()
    for msg in msgs:
        decoder.apply(msg)
    t2 = time.perf_counter()
    return (t1 - t0) / n, (t2 - t1) / n


def main() -> None:
    print("frame latency, sender stamp -> application recv, 1 kHz, blocking recv:")
    print(f"  socketcand over 127.0.0.1 (two processes)  {_stats(latency_socketcand())}")
    print(f"  python-can virtual (two threads)           {_stats(latency_virtual())}")
    print("rig node's sensor frames, period start -> application recv (blocking):")
    print(f"  socketcand, node in another process        {_stats(latency_node_socketcand())}")
    print(f"  virtual, node in a thread                  {_stats(latency_node_virtual())}")
    print(f"socketcand bus throughput, one client: {throughput_socketcand() / 1e3:7.1f} k frames/s")
    enc, dec = codec_cost()
    print(f"codec per frame: encode (counter, checksum) {enc * 1e6:5.1f} µs, check + decode into the measurement "
          f"{dec * 1e6:5.1f} µs")
    cpu, wall, frames, age, summary = read_cost_against_the_node()
    print(f"read() at 1 kHz against the rig node in another process ({len(SENSOR_FRAMES)} sensor frames per period):")
    print(f"  CPU time  {_stats(cpu)}")
    print(f"  wall time {_stats(wall)}")
    print(f"  channels fresh per read: mean {np.mean(frames):.2f} of 9; newest frame's age when read: {_stats(age)}")
    print(f"  node: {summary.strip()}")


if __name__ == "__main__":
    main()
