"""`vdlm-hil run [CAMPAIGN.toml] [--backend sim|can ...]`: one campaign on a rig, its files in logs/<run-id>/.

Order: the campaign, parameters and rig config are checked, the references, model forces and
predicted settling times computed, and the DAQ opened, all before the run folder exists (a bad file
or an unreachable bus leaves nothing behind). Then the recorder (run.mcap, run.rrd) starts with the
run's metadata, the loop runs each step (the operating point is set between steps), a progress bar
follows the ring from its own thread, and summary.json / summary.md are written, also after an
abort or a SIGINT/SIGTERM (the loop stops after the current period; the valve gets its safe value).

Backends: `sim` (the rig in-process), `virtual` (the rig node and the CAN backend on an in-process
python-can bus, in simulated time: the frame path, deterministic), `can` (a rig over a bus).
Pacing: simulated time on sim and virtual (as fast as the computer goes), real time on can.

Faults (`drivers.faults`): a step's `[step.fault]` tables (times from the step's start) and
`--fault SPEC` (times from the run's start) are injected by the layer that can apply them: frame
faults in the virtual rig node (or in front of the application on can), value faults on the
measurement (every backend); each start and end is an event of kind `fault`.

Log folder: before anything is run the folder must be writable and hold `MIN_FREE_BYTES` plus
`LOG_BYTES_PER_S` per second of campaign; a sink that fails during the run (disk full) stops the
run within `_Progress`'s 0.2 s, the valve safe, with the stop reason "log write failed: …".
Exit codes: 0 every step passed; 1 a step failed; 3 the run aborted (alarm) or was stopped by a
signal; 2 bad input or a rig that cannot be reached (nothing run).

Operator (vdlm_hil.operator): the steps run through its `Sequencer` (the safe-state policy, pause,
resume, skip, recovery along Eq 7), its `OperatorSession` gives the control socket of `vdlm-hil ctl`,
the keys and the console lines, and `_command` runs its pre-run check before a real rig is driven.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from plant.parameters import DEFAULT_PARAMETER_FILE

SAFE_START_TIMEOUT_S = 5.0
"""How long a bus backend may take to deliver every control channel and the rig's heartbeat."""
RIG_READY_S = 0.5
"""How long the data must have been steady before the first step starts."""
REALTIME_SWITCH_INTERVAL_S = 1e-4
"""The interpreter's thread switch interval during a real-time run (Python's default is 5 ms)."""
EXIT_PASSED, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 3
MIN_FREE_BYTES = 100 << 20
"""Free space the log folder's file system must keep beyond the run's own files (100 MiB)."""
LOG_BYTES_PER_S = 2 << 20
"""Room asked for per second of campaign: run.mcap + run.rrd at 1 kHz take ~0.6 MB/s (measured on
the default campaign), the bus trace on can about as much again; 2 MiB/s leaves a margin."""


class LogFolderError(OSError):
    """The log folder cannot take the run: one line naming it and why."""


def check_log_folder(out: Path, duration_s: float) -> None:
    """The run's folder can be written and its file system has room for the run (see the module docstring)."""
    import shutil
    import tempfile

    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-check-"):
            pass
    except OSError as exc:
        raise LogFolderError(f"log folder {out}: not writable: {exc.strerror or exc}") from None
    need = MIN_FREE_BYTES + int(LOG_BYTES_PER_S * duration_s)
    free = shutil.disk_usage(out).free
    if free < need:
        raise LogFolderError(f"log folder {out}: {free / 2**20:.0f} MiB free, the run needs {need / 2**20:.0f} MiB "
                             f"({duration_s:g} s × {LOG_BYTES_PER_S / 2**20:g} MiB/s + {MIN_FREE_BYTES / 2**20:g} MiB)")


def add_parser(sub) -> None:
    """Register `vdlm-hil run`."""
    from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN

    p = sub.add_parser("run", help="run a test campaign on the simulated rig or on a rig over CAN")
    p.add_argument("campaign", nargs="?", default=str(DEFAULT_CAMPAIGN), help="campaign file (default: campaigns/default.toml)")
    p.add_argument("--backend", choices=("sim", "virtual", "can"), default="sim",
                   help="sim: the rig in-process (default); virtual: the rig node on an in-process CAN bus; can: over a CAN bus")
    p.add_argument("--interface", help="python-can interface (default: the rig config's)")
    p.add_argument("--channel", help="python-can channel (default: the rig config's)")
    p.add_argument("--host", help="socketcand host (default: the rig config's)")
    p.add_argument("--port", type=int, help="socketcand port (default: the rig config's)")
    p.add_argument("--rig-config", help="rig config: bus and calibration (default: rigs/sim.toml)")
    p.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file of the motor (TOML)")
    p.add_argument("--pacing", choices=("simulated", "realtime"), help="default: simulated on sim, realtime on can")
    p.add_argument("--out", default="logs", help="folder of the run folders (default: logs)")
    p.add_argument("--no-logs", action="store_true", help="no run.mcap / run.rrd (summary files only)")
    p.add_argument("--viewer", action="store_true", help="also show the run live in a spawned rerun viewer")
    p.add_argument("--viewer-port", type=int, default=9876, help="port of the viewer --viewer spawns (default 9876)")
    p.add_argument("--viewer-url", metavar="URL",
                   help="stream live to a rerun viewer or server already running, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no event lines, no keys")
    p.add_argument("--operator", help="who runs the campaign (default: the campaign's [campaign] operator)")
    p.add_argument("--yes", action="store_true", help="on a real rig (--backend can, not virtual/vcan/loopback): "
                   "start without asking after the pre-run summary")
    p.add_argument("--allow-uncalibrated", action="store_true",
                   help="drive a real rig although its rig config's certificates read 'to enter'")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, KIND[:CHANNEL][@START_S[+DURATION_S]][,key=value] (repeatable; see drivers/faults.py)")
    p.set_defaults(func=_command)


@dataclass
class Plan:
    """Everything computed before a run starts."""

    references_m: list[np.ndarray]
    start_l14_m: list[float]
    target_l14_m: list[float]
    model_force_n: list[float | None]
    predicted_settling_s: list[float | None]


@dataclass
class RunResult:
    run_dir: Path
    status: str  # "passed", "failed", "aborted"
    exit_code: int
    summary: dict = field(default_factory=dict)
    records: np.ndarray | None = None  # every period's record (SAMPLE_DTYPE)
    events: list = field(default_factory=list)  # every Event


def plan_campaign(campaign, proto, kin, displacement_map) -> Plan:
    """References per step (Eq 7 or a held setpoint, as l14 [m]), the model's mean actuator force for
    steps judged on it, and the linear model's settling time for steps that move the setpoint (the
    rig linearised half-way through the move, in its direction; at the target instead the 50 -> 100 %
    prediction was 40 % off, against 2 % here)."""
    from vdlm_hil.run.controller import eq7_reference, hold_reference, settling_time

    period = campaign.period_s
    refs, starts, targets, forces, predicted = [], [], [], [], []
    force_cache, gain_cache = {}, {}
    for step in campaign.steps:
        n = int(round(step.duration_s / period))
        try:
            start = displacement_map.l14_at(step.previous_displacement)
            target = displacement_map.l14_at(step.displacement)
        except ValueError as exc:
            raise ValueError(f"{campaign.path}: [[step]] {step.index + 1} ({step.name!r}) displacement: {exc}") from None
        if step.settling_time_s is not None:
            ref = eq7_reference(start, target, step.settling_time_s, n, period, proto.cam.tolerance_fraction)
        else:
            ref = hold_reference(target, n)
        refs.append(ref)
        starts.append(start)
        targets.append(target)
        force = None
        if step.criteria.mean_force_within is not None:
            key = (step.speed_rpm, step.delta_p_pa, step.displacement)
            if key not in force_cache:
                force_cache[key] = model_mean_force(proto, kin, step.speed_rpm, step.delta_p_pa, target)
            force = force_cache[key]
        forces.append(force)
        settle = None
        if step.moves:
            from vdlm_hil.analysis.tune import evaluate, linearise, plant_model, predict

            mid = 0.5 * (start + target)
            key = (step.speed_rpm, step.delta_p_pa, round(mid, 6))
            if key not in gain_cache:
                gain_cache[key] = linearise(proto, kin, step.speed_rpm, step.delta_p_pa, mid, period, campaign.seed)
            kv = gain_cache[key].towards(target - start)
            model = evaluate(plant_model(kv, proto, period), kv, campaign.gains, period, margins=False)
            t = np.arange(n) * period
            settle = settling_time(t, predict(model, ref, start), start, target, proto.cam.tolerance_fraction)
        predicted.append(settle)
    return Plan(refs, starts, targets, forces, predicted)


def model_mean_force(proto, kin, speed_rpm: float, delta_p_pa: float, l14_m: float) -> float:
    """The model's mean actuator force [N] at constant displacement (inverse dynamics with friction,
    the paper's §3.1 mid-band force), over one lobe period (five force periods) after the pressures'
    start-up, sampled at 4 kHz (within 0.05 % of the 20 kHz default, a tenth of the time)."""
    from plant.analysis import MotorModel, analyse
    from plant.dynamics import InverseDynamics

    model = MotorModel(proto, kin, InverseDynamics(kin))
    lobe_s = 2 * math.pi / proto.motor.n_lobes / (speed_rpm * 2 * math.pi / 60)
    a = analyse(model, speed_rpm, delta_p_pa, l14_m, duration_s=3 * lobe_s, dt_s=2.5e-4)
    return float(np.mean(a.actuator_force_n[a.window(a.t_step_s)]))


def new_run_dir(out: Path, name: str) -> Path:
    """logs/<UTC time>-<campaign name>, with -2, -3, … if taken (not created here)."""
    slug = "".join(c if c.isalnum() or c in "-_" else "-" for c in name.lower()).strip("-") or "campaign"
    base = f"{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}-{slug}"
    run_dir, k = out / base, 2
    while run_dir.exists():
        run_dir, k = out / f"{base}-{k}", k + 1
    return run_dir


def wait_for_rig(daq, safe_command: float, period_s: float, timeout_s: float = SAFE_START_TIMEOUT_S) -> None:
    """Send the safe command once a period until every control channel has been fresh and the rig's
    heartbeat seen for `RIG_READY_S` in a row (the bus's backlog drained, its code paths warm);
    DaqError if that does not happen within timeout_s."""
    from drivers.daq import CHANNEL_INDEX, DaqError
    from vdlm_hil.run.safety import CONTROL_CHANNELS

    needed = [CHANNEL_INDEX[c] for c in CONTROL_CHANNELS]
    end = time.monotonic() + timeout_s
    ready_since = None
    while True:
        m = daq.read()
        now = time.monotonic()
        if m.rig_alive and all(m.age_s[k] < 5 * period_s for k in needed):
            ready_since = ready_since or now
            if now - ready_since >= RIG_READY_S:
                return
        else:
            ready_since = None
        if now > end:
            missing = [c for c, k in zip(CONTROL_CHANNELS, needed) if not m.age_s[k] < 5 * period_s]
            raise DaqError(f"no steady data from the rig within {timeout_s:g} s (rig heartbeat "
                           f"{'seen' if m.rig_alive else 'missing'}; stale: {', '.join(missing) or 'none'})")
        daq.write(safe_command)
        time.sleep(period_s)


def metadata(campaign, proto, alarms, rig_config, backend: str, bus: dict | None, pacing: str, run_id: str) -> dict:
    """The run's start document: who, what, with which configuration and software; `alarms` the
    `AlarmSpec`s the run checks (`Safety.specs`, in the order of their bits)."""
    from drivers.daq import CHANNELS
    from vdlm_hil import __version__

    cal = rig_config.calibration
    return {
        "run_id": run_id,
        "start_time": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "host": socket.gethostname(),
        "software_version": __version__,
        "backend": backend,
        "bus": bus,
        "pacing": pacing,
        "period_s": campaign.period_s,
        "campaign": {"name": campaign.name, "operator": campaign.operator, "rig": campaign.rig,
                     "description": campaign.description, "path": str(Path(campaign.path).resolve()),
                     "text": campaign.text, "steps": [asdict(s) for s in campaign.steps]},
        "controller": asdict(campaign.gains),
        "alarms": [asdict(a) for a in alarms],
        "parameters": str(proto.source),
        "rig_config": {"path": rig_config.source, "bus": rig_config.bus, "node": asdict(rig_config.node)},
        "calibration": {c: {"coefficients": list(cal.coefficients[k]), "certificate": cal.certificates[k]}
                        for k, c in enumerate(CHANNELS)},
    }


class _Progress:
    """A tqdm bar over the campaign's periods, updated from its own thread (no terminal I/O in the loop)."""

    def __init__(self, ring, total: int, disable: bool, watch=None):
        from tqdm import tqdm

        self.ring, self.step_name, self.watch = ring, "", watch
        self.bar = tqdm(total=total, unit="period", unit_scale=True, disable=disable, file=sys.stderr, leave=False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vdlm-hil progress", daemon=True)
        self._thread.start()

    def _run(self):
        shown = 0
        while not self._stop.wait(0.2):
            if self.watch is not None:
                self.watch()
            count = self.ring.count
            self.bar.set_description(self.step_name, refresh=False)
            self.bar.update(count - shown)
            shown = count

    def close(self):
        self._stop.set()
        self._thread.join()
        self.bar.close()


def execute(campaign, *, backend: str = "sim", out: str | Path = "logs", params: str | Path = DEFAULT_PARAMETER_FILE,
            rig_config_path: str | Path | None = None, bus_options: dict | None = None, pacing: str | None = None,
            logs: bool = True, viewer: bool = False, progress: bool = False, faults=(),
            viewer_url: str | None = None, viewer_port: int = 9876, operator: str | None = None,
            socket_folder: str | Path | None = None) -> RunResult:
    """Run a loaded campaign (see the module docstring); the run folder and its summary. `faults`:
    `drivers.faults.Fault`s on the run's clock, beside the campaign steps' own."""
    from drivers import open_daq
    from drivers.calibration import SIM_RIG, load_rig_config
    from drivers.daq import DaqError
    from drivers.faults import FRAME_KINDS, VALUE_KINDS, FaultyBus, FaultyDaq
    from plant.kinematics import MotorKinematics
    from plant.parameters import load_prototype
    from plant.rig import Rig
    from vdlm_hil.run.controller import PiController
    from vdlm_hil.run.estimator import DisplacementMap, Estimator
    from vdlm_hil.run.loop import ControlLoop, LoopConfig
    from vdlm_hil.run.safety import Safety
    from vdlm_hil.run.samples import Event, EventLog, SampleRing
    from vdlm_hil.operator.sequencer import Sequencer, ring_capacity
    from vdlm_hil.operator.session import OperatorSession

    pacing = pacing or ("realtime" if backend == "can" else "simulated")
    if backend == "can" and pacing == "simulated":
        raise ValueError("--pacing simulated needs the sim or virtual backend (a rig on a bus runs on its own clock)")
    proto = load_prototype(params)
    rig_config = load_rig_config(rig_config_path or SIM_RIG)
    kin = MotorKinematics(proto)
    dmap = DisplacementMap(kin)
    plan = plan_campaign(campaign, proto, kin, dmap)
    faults = [*faults, *campaign_faults(campaign)]
    frame_only = sorted({f.label for f in faults if backend == "sim" and f.kind not in VALUE_KINDS})
    if frame_only:
        raise ValueError(f"fault {frame_only[0]}: works on frames; the sim backend has none (use --backend virtual)")
    check_log_folder(Path(out), campaign.duration_s)  # the summary files need it too, with or without logs
    run_dir = new_run_dir(Path(out), campaign.name)
    events = EventLog()
    loop = None
    current_step = [-1]

    def on_fault(t_s, fault, started):
        events.append(Event(t_s, "fault", f"{fault.describe()}: {'injected' if started else 'cleared'}",
                            fault.channel, action="inject" if started else "clear", step=current_step[0]))

    def loop_time() -> float:
        return (loop.k if loop is not None else 0) * campaign.period_s

    bus = None
    if backend in ("sim", "virtual"):
        first = campaign.steps[0]
        rig = Rig(proto, first.speed_rpm, first.delta_p_pa, dmap.l14_at(campaign.initial_displacement),
                  seed=campaign.seed, kin=kin, as_built=rig_config.as_built)
        copy.deepcopy(rig).step(0.0, campaign.period_s)  # loads the rig's compiled kernels (~10 ms) off the schedule
        if backend == "sim":
            daq = open_daq("sim", rig=rig, config=rig_config, period_s=campaign.period_s)
        else:
            daq = open_daq("virtual", rig=rig, config=rig_config, period_s=campaign.period_s, faults=faults,
                           on_event=on_fault)
            bus = {"interface": daq.interface, "channel": daq.channel}
    else:
        options = dict(bus_options or {})
        daq = open_daq("can", config=rig_config, period_s=campaign.period_s, trace_path=run_dir / "bus.blf", **options)
        bus = {**options, "interface": daq.interface, "channel": daq.channel}
        if any(f.kind in FRAME_KINDS for f in faults):  # in front of the application: on frames as received
            daq.bus = FaultyBus(daq.bus, faults, loop_time, side="recv", on_event=on_fault)
    value_kinds = {"sim": None, "virtual": frozenset(("nan",)), "can": frozenset(("nan", "stop_rig"))}[backend]
    if faults:
        daq = FaultyDaq(daq, faults, loop_time, on_fault, kinds=value_kinds)
    stop_reason = "completed"
    with daq:
        if backend == "can":
            wait_for_rig(daq, campaign.safety.safe_valve_command, campaign.period_s)
        run_dir.mkdir(parents=True, exist_ok=True)
        # The ring holds the whole run, so that the steps are judged after it, off the schedule
        # (np.zeros is lazy: memory is taken as records are written).
        ring = SampleRing(ring_capacity(campaign, plan))  # the plan, retries, pauses (vdlm_hil.operator)
        for f in faults:
            events.append(Event(0.0, "fault", f"planned: {f.describe()}", f.channel, action="planned"))
        est = Estimator(kin, dmap)
        safety = Safety(campaign.safety, est, events, campaign.period_s)
        loop = ControlLoop(daq, est, safety, PiController(campaign.gains, campaign.period_s), ring, events,
                           LoopConfig(campaign.period_s, realtime=pacing == "realtime"))
        recorder = None
        if logs:
            from vdlm_hil.recording.mcap_log import McapSink
            from vdlm_hil.recording.recorder import Recorder
            from vdlm_hil.recording.rerun_log import RerunSink

            sinks = [McapSink(run_dir / "run.mcap"), RerunSink(run_dir / "run.rrd", kin, spawn=viewer,
                                                                         port=viewer_port, connect=viewer_url)]
            recorder = Recorder(ring, events, sinks)
            recorder.start(metadata(campaign, proto, safety.specs, rig_config, backend, bus, pacing, run_dir.name)
                           | {"operator": operator or campaign.operator})
        session = OperatorSession(events, campaign.period_s, run_dir.name, console=progress, socket_folder=socket_folder)
        session.attach(loop)
        previous = {s: signal.signal(s, lambda sig, _f: setattr(loop, "stop_requested", signal.Signals(sig).name))
                    for s in (signal.SIGINT, signal.SIGTERM)}
        def watch_logs():  # a sink that failed (disk full, folder gone) stops the run, the valve safe
            if recorder is not None and recorder.report.errors and not loop.stop_requested:
                name, error = next(iter(recorder.report.errors.items()))
                loop.stop_requested = f"log write failed: {name}: {error}"

        bar = _Progress(ring, sum(len(r) for r in plan.references_m), disable=not progress,
                        watch=lambda: (watch_logs(), session.poll()))
        if session.hint:
            bar.bar.set_postfix_str(session.hint, refresh=False)

        def on_step(step, state):
            bar.step_name = f"{step.name} [{state}]" if state else step.name
            current_step[0] = step.index
        sequencer = Sequencer(campaign, plan, loop, daq, events, session.control, on_step=on_step,
                              tolerance_fraction=proto.cam.tolerance_fraction)
        ran = sequencer.attempts  # what ran, also if the rig's data is lost mid-run
        switch = sys.getswitchinterval()
        if pacing == "realtime":  # a logger thread holding the GIL then hands it over within 0.1 ms, not 5 ms
            sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
        wall0 = time.perf_counter()
        try:
            if backend == "can":  # again just before the loop: drain what queued during the set-up, warm the paths
                wait_for_rig(daq, campaign.safety.safe_valve_command, campaign.period_s)
                wall0 = time.perf_counter()
            _, stop_reason = sequencer.run()
        except DaqError as exc:
            stop_reason = f"fail: {exc}"
        finally:
            wall_s = time.perf_counter() - wall0
            sys.setswitchinterval(switch)
            daq.write(campaign.safety.safe_valve_command)
            for s, handler in previous.items():
                signal.signal(s, handler)
            bar.close()
            events.append(Event(loop.k * campaign.period_s, "stop", stop_reason, "valve_command",
                                campaign.safety.safe_valve_command, "safe_valve"))  # what the line above wrote
            session.close()
            recorder_report = recorder.stop(stop_reason) if recorder else None
    results = _step_rows([(a, _judge(campaign, a.step, ring.buffer[a.first:a.last], events, plan, proto, a.outcome))
                          for a in ran])
    summary = _summary(campaign, run_dir, backend, bus, pacing, results, ring, loop, events, wall_s, stop_reason,
                       recorder_report) | {"operator": operator or campaign.operator}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n", encoding="utf-8")
    (run_dir / "summary.md").write_text(summary_markdown(summary), encoding="utf-8")
    return RunResult(run_dir, summary["status"], summary["exit_code"], summary, ring.buffer[:ring.count], events.all())


def campaign_faults(campaign) -> list:
    """The steps' faults on the run's clock (a step's times count from its start on the schedule)."""
    out, start = [], 0.0
    for step in campaign.steps:
        out += [f.shifted(start) for f in step.faults]
        start += round(step.duration_s / campaign.period_s) * campaign.period_s
    return out


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)


def _stats_us(values: np.ndarray) -> dict:
    if len(values) == 0:
        return {"p50": None, "p99": None, "p99.9": None, "max": None}
    q = np.percentile(values, [50, 99, 99.9]) * 1e6
    return {"p50": float(q[0]), "p99": float(q[1]), "p99.9": float(q[2]), "max": float(np.max(values) * 1e6)}


def timing(records: np.ndarray, overruns: int) -> dict:
    """Lateness and work time statistics [µs] of a set of periods, and their overrun count."""
    return {"periods": int(len(records)), "lateness_us": _stats_us(records["lateness_s"]),
            "work_us": _stats_us(records["work_s"]), "overruns": overruns}


def _judge(campaign, step, records, events, plan, proto, outcome) -> dict:
    """One step's row: each criterion measured against its limit, settling measured and predicted."""
    from vdlm_hil.operator.console import failed_by
    from vdlm_hil.operator.sequencer import step_clock
    from vdlm_hil.run.controller import settling_time

    k = step.index
    records, t = step_clock(records, k)  # a pause is outside the step's clock
    l14 = records["actuator_stroke_m"] + proto.servo.actuator_retracted_l14_m
    hold = records[t >= step.hold_start_s - 1e-9]
    c = step.criteria
    rows = []
    measured_settle = None
    if step.moves and len(records):
        measured_settle = settling_time(t, l14, plan.start_l14_m[k], plan.target_l14_m[k], proto.cam.tolerance_fraction)
    complete = outcome == "completed"
    if c.settle_within_s is not None:
        ok = complete and measured_settle is not None and measured_settle <= c.settle_within_s
        rows.append({"criterion": "settle within", "measured": measured_settle, "limit": c.settle_within_s,
                     "unit": "s", "passed": bool(ok)})
    if c.hold_within is not None:
        err = float(np.max(np.abs(hold["displacement"] - hold["setpoint"]))) if len(hold) else None
        rows.append({"criterion": "hold within ±", "measured": err, "limit": c.hold_within, "unit": "fraction",
                     "passed": bool(complete and err is not None and err <= c.hold_within)})
    if c.mean_force_within is not None:
        model = plan.model_force_n[k]
        mean = float(np.mean(hold["force_n"])) if len(hold) else None
        rel = abs(mean - model) / abs(model) if mean is not None else None
        rows.append({"criterion": "mean force within", "measured": rel, "limit": c.mean_force_within,
                     "unit": "fraction of model", "passed": bool(complete and rel is not None and rel <= c.mean_force_within),
                     "measured_force_n": mean, "model_force_n": model})
    safe = bool(np.any(records["safe_state"])) if len(records) else False
    passed = complete and not safe and all(r["passed"] for r in rows)
    step_events = [e for e in events.all() if e.step == k and e.kind in ("alarm", "overrun")]
    return {
        "index": k + 1, "name": step.name, "status": "pass" if passed else "skipped" if outcome.startswith("skipped")
        else "fail", "outcome": outcome, "failed_by": None if passed else failed_by(outcome, rows, safe),
        "speed_rpm": step.speed_rpm, "delta_p_pa": step.delta_p_pa, "displacement": step.displacement,
        "settling_time_s": step.settling_time_s, "duration_s": step.duration_s,
        "criteria": rows, "safe_state": safe,
        "settling": {"measured_s": measured_settle, "predicted_s": plan.predicted_settling_s[k]} if step.moves else None,
        "alarms": [e.cause for e in step_events if e.kind == "alarm"],
        "timing": timing(records, sum(1 for e in step_events if e.kind == "overrun")),
    }


def _step_rows(judged: list) -> list[dict]:
    """A row per step that ran: its last attempt's, with the attempts before it (`retry`) listed."""
    rows: dict[int, dict] = {}
    for attempt, row in judged:
        earlier = rows.get(row["index"])
        row["attempts"] = ([*earlier["attempts"], {"outcome": earlier["outcome"], "failed_by": earlier["failed_by"]}]
                           if earlier else [])
        rows[row["index"]] = row
    return sorted(rows.values(), key=lambda r: r["index"])


SUMMARY_EVENTS = 200
"""Events the summary lists per kind at most: overruns on a loaded machine must not push the
operator's actions, recoveries and the stop out of the list (run.mcap holds every event)."""


def summary_events(events: list) -> list[dict]:
    """The events summary.json lists, in time order, at most `SUMMARY_EVENTS` of each kind."""
    kinds = ("alarm", "alarm_cleared", "overrun", "fault", "recovery", "operator", "stop")
    count = dict.fromkeys(kinds, 0)
    out = []
    for e in events:
        if e.kind in count and count[e.kind] < SUMMARY_EVENTS:
            count[e.kind] += 1
            out.append(e.to_dict())
    return out


def _summary(campaign, run_dir, backend, bus, pacing, results, ring, loop, events, wall_s, stop_reason,
             recorder_report) -> dict:
    records = ring.buffer[:ring.count]
    aborted = stop_reason != "completed"  # an abort alarm, a signal, or the rig's data lost
    failed = any(r["status"] != "pass" for r in results)
    status = "aborted" if aborted else "failed" if failed else "passed"
    ran = {r["index"] for r in results}
    not_run = [{"index": s.index + 1, "name": s.name, "status": "not run"} for s in campaign.steps
               if s.index + 1 not in ran]
    loop_s = loop.k * campaign.period_s
    return {
        "run_id": run_dir.name, "campaign": campaign.name, "campaign_file": str(campaign.path),
        "status": status, "stop_reason": stop_reason,
        "exit_code": EXIT_ABORTED if aborted else EXIT_FAILED if failed else EXIT_PASSED,
        "backend": backend, "bus": bus, "pacing": pacing, "period_s": campaign.period_s,
        "loop_time_s": loop_s, "wall_time_s": wall_s, "realtime_factor": loop_s / wall_s if wall_s > 0 else None,
        "timing": timing(records, loop.overruns) | {"skipped_periods": loop.skipped},
        "steps": sorted(results + not_run, key=lambda r: r["index"]),
        "events": summary_events(events.all()),
        "recorder": asdict(recorder_report) if recorder_report else None,
    }


def _fmt(value, unit: str = "") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if unit == "s":
        return f"{1e3 * value:.1f} ms"
    if unit == "fraction":
        return f"{100 * value:.3f} %"
    if unit == "fraction of model":
        return f"{100 * value:.1f} %"
    return f"{value:.4g}"


def summary_markdown(summary: dict) -> str:
    """summary.md: the run in a few lines and a table of steps."""
    t = summary["timing"]
    lines = [f"# Run {summary['run_id']}: {summary['campaign']} — {summary['status'].upper()}", "",
             f"- campaign file: `{summary['campaign_file']}`; backend {summary['backend']}, {summary['pacing']} pacing, "
             f"period {1e3 * summary['period_s']:g} ms",
             f"- stop reason: {summary['stop_reason']}; exit code {summary['exit_code']}; "
             f"operator: {summary.get('operator') or '(not given)'}",
             f"- loop time {summary['loop_time_s']:.3f} s in {summary['wall_time_s']:.2f} s wall "
             f"(real-time factor {summary['realtime_factor']:.2f})" if summary["realtime_factor"] else "",
             "- lateness p50/p99/p99.9/max: " + " / ".join(_fmt(v) for v in t["lateness_us"].values()) + " µs; "
             "work: " + " / ".join(_fmt(v) for v in t["work_us"].values()) + f" µs; overruns {t['overruns']}, "
             f"skipped periods {t['skipped_periods']}", "",
             "| # | step | result | criterion | measured | limit | settling measured / predicted | work p99 | overruns |",
             "|---|------|--------|-----------|----------|-------|-------------------------------|----------|----------|"]
    for s in summary["steps"]:
        if s["status"] == "not run":
            lines.append(f"| {s['index']} | {s['name']} | not run | | | | | | |")
            continue
        settle = s.get("settling")
        settle_text = f"{_fmt(settle['measured_s'], 's')} / {_fmt(settle['predicted_s'], 's')}" if settle else ""
        rows = s["criteria"] or [None]
        for j, r in enumerate(rows):
            head = (f"| {s['index']} | {s['name']} | {s['status']} |" if j == 0 else "| | | |")
            crit = (f" {r['criterion']} | {_fmt(r['measured'], r['unit'])} | {_fmt(r['limit'], r['unit'])} |"
                    if r else " | | |")
            tail = (f" {settle_text} | {_fmt(s['timing']['work_us']['p99'])} µs | {s['timing']['overruns']} |"
                    if j == 0 else " | | |")
            lines.append(head + crit + tail)
        if s.get("failed_by"):
            lines.append(f"| | | | failed by: {s['failed_by']} | | | | | |")
        for cause in s["alarms"][:5]:
            lines.append(f"| | | | alarm: {cause} | | | | | |")
    actions = [e for e in summary["events"] if e["kind"] in ("operator", "recovery")]
    if actions:
        lines += ["", "Operator actions and recoveries:", ""]
        lines += [f"- t = {e['t_s']:.3f} s: {e['cause']}" + (f" (from {e['channel']})" if e["channel"] else "")
                  for e in actions]
    return "\n".join(line for line in lines) + "\n"


def _command(args: argparse.Namespace) -> int:
    from drivers.daq import DaqError
    from drivers.faults import parse_fault
    from vdlm_hil.run.campaign import load_campaign

    campaign = load_campaign(args.campaign)  # a bad file: CampaignError, one line, exit 2 (cli.main)
    faults = [parse_fault(spec) for spec in args.fault]  # FaultError: one line, exit 2
    if args.viewer_url:
        from vdlm_hil.recording.rerun_log import viewer_address

        viewer_address(args.viewer_url)  # ValueError: one line, exit 2
    bus_options = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("host", args.host),
                                     ("port", args.port)) if v is not None}
    if args.backend != "can" and bus_options:
        print("vdlm-hil: --interface/--channel/--host/--port need --backend can", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.backend == "can":  # before a real rig is driven: the summary, the confirmation (vdlm_hil.operator.prerun)
        from drivers.calibration import SIM_RIG, load_rig_config
        from vdlm_hil.operator.prerun import check_before_hardware

        rig_config = load_rig_config(args.rig_config or SIM_RIG)
        check_before_hardware(campaign, rig_config, {**rig_config.bus, **bus_options}, yes=args.yes,
                              allow_uncalibrated=args.allow_uncalibrated)  # PreRunRefused: one line, exit 2
    try:
        result = execute(campaign, backend=args.backend, out=args.out, params=args.params,
                         rig_config_path=args.rig_config, bus_options=bus_options, pacing=args.pacing,
                         logs=not args.no_logs, viewer=args.viewer, progress=not args.quiet, faults=faults,
                         viewer_url=args.viewer_url, viewer_port=args.viewer_port, operator=args.operator)
    except (DaqError, LogFolderError) as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    s = result.summary
    for step in s["steps"]:
        detail = "; ".join(f"{r['criterion']} {_fmt(r['measured'], r['unit'])} (limit {_fmt(r['limit'], r['unit'])})"
                           for r in step.get("criteria", []))
        settle = step.get("settling")
        if settle:
            detail += f"; settling {_fmt(settle['measured_s'], 's')} measured, {_fmt(settle['predicted_s'], 's')} predicted"
        why = f" ({step['failed_by']})" if step.get("failed_by") else ""
        print(f"step {step['index']} {step['name']}: {step['status']}{why}" + (f" — {detail.lstrip('; ')}" if detail else ""))
    t = s["timing"]
    print(f"{s['status']}: {s['stop_reason'].removeprefix('aborted: ')}; {s['loop_time_s']:.2f} s of loop time in "
          f"{s['wall_time_s']:.2f} s; "
          f"lateness p99 {_fmt(t['lateness_us']['p99'])} µs, overruns {t['overruns']}")
    print(f"run folder: {result.run_dir}")
    return result.exit_code
