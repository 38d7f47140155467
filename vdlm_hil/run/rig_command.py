"""`vdlm-hil rig`: the rig emulator node on a CAN bus, and `start_rig_process` to run it beside a
test.

    vdlm-hil rig --interface socketcan --channel vcan0
    vdlm-hil rig                      # the shipped sim rig config: socketcand served on 127.0.0.1:29536, bus can0

`--interface socketcand` makes the node the socketcand server itself (drivers/socketcand_server.py)
on --host/--port (127.0.0.1 unless another address is asked for): the bus across processes on a
machine without SocketCAN. Any other python-can interface is opened as a client of that bus.
`--fault SPEC` (repeatable, `drivers.faults`; times from the node's first period) puts a frame fault on
what the node sends: drop, delay or corrupt a channel's frames, freeze it or push it out of range,
flood the bus with foreign ids; or a plant fault on its rig (leak, stick, valve_null: `drivers.faults`).
The first line on stdout says where the node is (`start_rig_process` reads it); SIGINT/SIGTERM
stop it cleanly with a summary line.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path


def add_parser(sub) -> None:
    """Register the `rig` subcommand (one line in vdlm_hil/cli.py calls this)."""
    from drivers.calibration import SIM_RIG
    from plant.parameters import DEFAULT_PARAMETER_FILE

    p = sub.add_parser("rig", help="run the simulated rig behind a CAN bus (the rig emulator node)")
    p.add_argument("--config", default=str(SIM_RIG), help="rig config, a file or a shipped one: sim, prototype (default: sim)")
    p.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file of the motor (TOML)")
    p.add_argument("--interface", help="python-can interface; socketcand = serve it here (default: the config's)")
    p.add_argument("--channel", help="python-can channel, or the bus name served (default: the config's)")
    p.add_argument("--host", help="with socketcand: the address to listen on (default: the config's, 127.0.0.1)")
    p.add_argument("--port", type=int, help="with socketcand: the TCP port, 0 = any free one (default: the config's)")
    p.add_argument("--seed", type=int, help="sensor units' seed (default: the config's)")
    p.add_argument("--speed-rpm", type=float, help="initial shaft speed (default: the config's)")
    p.add_argument("--delta-p-pa", type=float, help="initial motor pressure difference (default: the config's)")
    p.add_argument("--duration-s", type=float, help="stop after this long (default: run until SIGINT/SIGTERM)")
    p.add_argument("--truth-log", help="on stop, write the rig's true values per period to this .npz")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="a frame fault on what the node sends or a plant fault of its rig, KIND[:CHANNEL][@START_S[+DURATION_S]][,key=value] (repeatable)")
    from vdlm_hil.run.realtime import add_arguments as add_realtime_arguments

    add_realtime_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drivers.calibration import load_rig_config
    from drivers.can_daq import open_bus
    from drivers.daq import DaqError
    from drivers.faults import FRAME_KINDS, PLANT_KINDS, FaultError, FaultyBus, PlantFaults, parse_fault
    from drivers.rig_node import RigNode
    from drivers.socketcand_server import DEFAULT_PORT, SocketcandServerBus
    from plant.parameters import load_prototype
    from plant.rig import Rig

    try:
        faults = [parse_fault(spec) for spec in args.fault]
    except FaultError as exc:
        print(f"vdlm-hil rig: {exc}", file=sys.stderr)
        return 2
    unsupported = [f.label for f in faults if f.kind not in FRAME_KINDS | PLANT_KINDS]
    if unsupported:
        print(f"vdlm-hil rig: --fault {unsupported[0]}: the node applies frame and plant faults only "
              f"({', '.join(sorted(FRAME_KINDS | PLANT_KINDS))}); stop the node itself to stop it", file=sys.stderr)
        return 2
    config = load_rig_config(args.config)
    proto = load_prototype(args.params)
    from vdlm_hil.run.realtime import RealtimeRefused, RealtimeSession, request_from_args

    try:  # SCHED_FIFO and the rig's own CPU, as the loop's (checked before the bus is served)
        rt = RealtimeSession(request_from_args(args, args.config), role="rig",
                             say=lambda line: print(f"vdlm-hil rig: real time: {line}", file=sys.stderr, flush=True))
    except RealtimeRefused as exc:
        print(f"vdlm-hil rig: {exc}", file=sys.stderr)
        return 2
    node = config.node
    node = replace(node, **{k: v for k, v in (("seed", args.seed), ("speed_rpm", args.speed_rpm),
                                              ("delta_p_pa", args.delta_p_pa)) if v is not None})
    interface = args.interface or config.bus["interface"]
    channel = args.channel or config.bus["channel"]
    options = config.bus_options if args.interface is None else {}
    if interface == "socketcand":
        host = args.host or options.get("host", "127.0.0.1")
        port = args.port if args.port is not None else options.get("port", DEFAULT_PORT)
        try:
            bus = SocketcandServerBus(channel, host, port)
        except OSError as exc:
            print(f"vdlm-hil rig: cannot serve socketcand on {host}:{port}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        where = f"socketcand {channel} on {bus.address[0]}:{bus.address[1]}"
    else:
        try:
            bus = open_bus(interface, channel, **{k: v for k, v in options.items() if k not in ("host", "port", "tcp_tune")})
        except DaqError as exc:
            print(f"vdlm-hil rig: {exc}", file=sys.stderr)
            return 2
        where = f"{interface} {channel}"
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    start = math.inf  # the faults' clock starts with the node's periods (below)
    frame_faults = [f for f in faults if f.kind in FRAME_KINDS]
    node_bus = FaultyBus(bus, frame_faults, lambda: time.time() - start, side="send") if frame_faults else bus
    try:
        rig = Rig(proto, node.speed_rpm, node.delta_p_pa, seed=node.seed, as_built=config.as_built)
        copy.deepcopy(rig).step(0.0, node.period_s)  # loads the compiled kernels before the faults' clock starts
        emulator = RigNode(node_bus, rig, node, keep_truth=args.truth_log is not None)
        grant = rt.enter()
        rt.adopt_threads()  # the socketcand server's thread beside the node's, just below it
        print(f"vdlm-hil rig: {where}, period {node.period_s * 1e3:g} ms, seed {node.seed}; {grant.describe()}", flush=True)
        # Fault times count from here: from the node's start, building its rig took ~1 s, past a fault at 0.5 s.
        start = time.time()
        emulator.plant_faults = PlantFaults([f.shifted(start) for f in faults if f.kind in PLANT_KINDS])  # on time.time()
        emulator.run(stop, args.duration_s)
    finally:
        rt.leave()
        node_bus.shutdown()  # a FaultyBus shuts the bus inside down too
    if args.truth_log:
        emulator.save_truth(args.truth_log)
    errors = ", ".join(f"{k} {v}" for k, v in emulator.codec.errors.items() if v) or "none"
    try:
        print(f"vdlm-hil rig: stopped after {emulator.ticks} periods ({emulator.late_periods} late, at most "
              f"{emulator.max_lag_s * 1e3:.1f} ms behind while commanded, {emulator.schedule_resets} schedule resets), {emulator.commands} valve commands ({emulator.command_timeouts} timeouts), bad frames: {errors}",
              flush=True)
    except BrokenPipeError:  # whoever read the node's output has gone (a test harness, a closed pipe): not a crash
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


@dataclass
class RigProcess:
    """A rig node running in a child process (`start_rig_process`)."""

    process: subprocess.Popen
    host: str
    port: int
    channel: str
    truth_log: Path | None
    banner: str = ""  # the node's first line: where it is and the real-time scheduling it was granted
    summary: str = ""  # what the node printed after it, once stopped (`stop`)

    @property
    def daq_options(self) -> dict:
        """Options for `drivers.open_daq("can", **options)` to reach this node."""
        return {"interface": "socketcand", "channel": self.channel, "host": self.host, "port": self.port, "tcp_tune": True}

    def stop(self, timeout_s: float = 10.0) -> str:
        """SIGTERM, wait, and return what the node printed after its first line (its summary)."""
        if self.process.stdout.closed:  # stopped and read before
            return self.summary
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            out, _ = self.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            out, _ = self.process.communicate()
        self.summary = out or ""
        return self.summary

    @property
    def max_lag_s(self) -> float | None:
        """The longest the stopped node's ticks woke past their deadlines while an application commanded
        the valve [s] (its summary), None before it stopped."""
        found = re.search(r"at most ([\d.]+) ms behind while commanded", self.summary)
        return float(found.group(1)) * 1e-3 if found else None

    def __enter__(self) -> RigProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_rig_process(*extra_args: str, truth_log: str | Path | None = None, channel: str = "can0",
                      timeout_s: float = 60.0, nice: int = 0) -> RigProcess:
    """Start `vdlm-hil rig` serving socketcand on 127.0.0.1 at a free port in a child process and
    wait until it publishes. `extra_args` go to the command line (e.g. "--seed", "3"). `nice` > 0 runs
    the node at that niceness: on a machine with few cores the emulator then takes the CPU from the
    application's loop as little as the separate hardware it stands in for would. Use as a
    context manager, or call `stop()`; `daq_options` opens the application's side:

        with start_rig_process() as node, open_daq("can", **node.daq_options) as daq: ...
    """
    cmd = [sys.executable, "-m", "vdlm_hil.cli", "rig", "--interface", "socketcand", "--channel", channel,
           "--host", "127.0.0.1", "--port", "0", *extra_args]
    if truth_log is not None:
        cmd += ["--truth-log", str(truth_log)]
    errors = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: a chatty stderr cannot block the node
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=errors, text=True,
                               preexec_fn=(lambda: os.nice(nice)) if nice else None)
    timer = threading.Timer(timeout_s, process.kill)
    timer.start()
    try:
        line = process.stdout.readline()
    finally:
        timer.cancel()
    found = re.search(r"on ([\d.]+):(\d+)", line)
    if not found:
        process.kill()
        process.communicate()
        errors.seek(0)
        last = (line + errors.read()).strip().splitlines()[-1:]
        raise RuntimeError(f"the rig node did not start: {last[0] if last else 'no output'}")
    return RigProcess(process, found.group(1), int(found.group(2)), channel,
                      Path(truth_log) if truth_log is not None else None, line.strip())
