"""`vdlm-hil run [CAMPAIGN.toml] [--backend sim|can ...]`: one campaign on a rig, its files in logs/<run-id>/.

The run's lifecycle, each stage in the module named after it:

    plan        vdlm_hil.run.plan      campaign → references, model forces, predicted settling; no hardware
    configure   vdlm_hil.run.backends  the backend from the registry, its faults; `configure()` loads,
                                       opens, compiles (FAILURE: one line, exit 2, no run folder)
    folder      vdlm_hil.run.folders   the log folder checked before, the run's own folder made atomically
    activate    the backend's readiness handshake (FAILURE: one line, exit 2, the run folder removed)
    steps       vdlm_hil.operator.sequencer  per step the operating point, the safe-state policy, the operator, the loop
    deactivate  the safe command out (always, also after an abort or a signal), then `close()`
    judge, summary                     each step against its criteria; summary.json / summary.md

The recorder (run.mcap, run.rrd) starts with the run's metadata once the folder exists; a progress
bar follows the ring from its own thread; SIGINT/SIGTERM stop the loop after the current period.
A signal once the run's folder is made, before the steps (the logs and the logger process starting,
the rig's handshake), is held (`_Signals`): the run stops at its first period, the valve safe, with
its summary and finished logs, rather than dying with neither.

Backends (`drivers.BACKENDS`): `sim` (the rig in-process), `virtual` (the rig node and the CAN backend
on an in-process python-can bus, in simulated time: the frame path, deterministic), `can` (a rig over
a bus). Pacing: each backend's default (simulated time on sim and virtual, real time on can).

Faults (`drivers.faults`): a step's `[step.fault]` tables (times from the step's start) and
`--fault SPEC` (times from the run's start) are injected by the layer that can apply them: the
kinds a backend declares in its own data path (frames in the virtual rig node, or in front of the
application on can), value faults on the measurement (every backend); each start and end is an
event of kind `fault`. A fault no layer of the backend can apply is refused with one line.

Real time (`vdlm_hil.run.realtime`): a run paced in real time asks for SCHED_FIFO at the rig
config's [realtime] priority (or `--rt-priority`), pins the loop, the logger process and the rig
node to different CPUs, locks memory and keeps the garbage collector out of the steps; `--no-rt`
asks for none of it, `--require-rt` refuses to run without SCHED_FIFO (exit 2, before anything
runs). What was granted is in the metadata's and the summary's `realtime`.

In real time the sinks run in the logger process (`Recorder(process=True)`), in simulated time in
the recorder's thread. A sink that fails during the run (disk full, an exception) sets the
recorder's `failed` flag; a backend whose link is lost or whose bus trace fails sets its `failure`;
the loop checks both every period (`vdlm_hil.run.stops.RunStop`): the run stops within about 0.1
s, the valve safe, with the stop reason "log write failed: …" or "link lost: …". Logs that cannot
start (disk full) stop the run before the rig is driven; logs that fail as they close make a
completed run's stop reason "log write failed: …". The summary files go to a fallback folder the
console names when the run folder cannot take them (`vdlm_hil.run.summary_files`).
Operator (`vdlm_hil.operator`): the steps run through its `Sequencer` (the safe-state policy, pause,
resume, skip, recovery along Eq 7), its `OperatorSession` gives the control socket of `vdlm-hil ctl`,
the keys and the console lines, and `_command` runs its pre-run check before a real rig is driven.

Exit codes: 0 every step passed; 1 a step failed; 3 the run aborted (alarm) or was stopped by a
signal, a lost link or a failed log; 2 bad input or a rig that cannot be reached (nothing run).
"""

from __future__ import annotations

import argparse
import shutil
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from enum import StrEnum
from pathlib import Path

import numpy as np

from plant.errors import OptionError
from plant.parameters import DEFAULT_PARAMETER_FILE
from vdlm_hil.run.folders import LogFolderError
from vdlm_hil.run.summary import EXIT_ABORTED, EXIT_BAD_INPUT, EXIT_FAILED, EXIT_PASSED  # noqa: F401 (exit codes of `run`)
from vdlm_hil.run.summary import build_summary as _summary, fmt as _fmt, realtime_line, timing, write_summary

REALTIME_SWITCH_INTERVAL_S = 1e-4
"""The interpreter's thread switch interval during a real-time run (Python's default is 5 ms)."""


def add_parser(sub) -> None:
    """Register `vdlm-hil run`."""
    from drivers import RUN_BACKENDS

    p = sub.add_parser("run", help="run a test campaign on the simulated rig or on a rig over CAN")
    # the default by its shipped name: importing the campaign module here would load the model, whose
    # first import compiles kernels before the command can say so (vdlm_hil.operator.compiling)
    p.add_argument("campaign", nargs="?", default="default",
                   help="campaign file, or a shipped one by name: default, paper_experiment, faults (default: default)")
    p.add_argument("--backend", choices=RUN_BACKENDS, default="sim",
                   help="sim: the rig in-process (default); virtual: the rig node on an in-process CAN bus; can: over a CAN bus")
    p.add_argument("--interface", help="python-can interface (default: the rig config's)")
    p.add_argument("--channel", help="python-can channel (default: the rig config's)")
    p.add_argument("--host", help="socketcand host (default: the rig config's)")
    p.add_argument("--port", type=int, help="socketcand port (default: the rig config's)")
    p.add_argument("--rig-config", help="rig config: bus and calibration; a file or a shipped one: sim, prototype (default: sim)")
    p.add_argument("--params", default=str(DEFAULT_PARAMETER_FILE), help="parameter file of the motor (TOML)")
    p.add_argument("--pacing", choices=("simulated", "realtime"), help="default: simulated on sim, realtime on can")
    p.add_argument("--out", default="logs", help="folder of the run folders (default: logs)")
    p.add_argument("--no-logs", action="store_true", help="no run.mcap / run.rrd (summary files only)")
    p.add_argument("--viewer", action="store_true", help="also show the run live in a spawned rerun viewer")
    p.add_argument("--viewer-port", type=int, default=9876, help="port of the viewer --viewer spawns (default 9876)")
    p.add_argument("--viewer-url", metavar="URL",
                   help="stream live to a rerun viewer or server already running, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no event lines, no keys")
    p.add_argument("--operator", help="who runs the campaign (default: the campaign's [campaign] operator; "
                   "required for a real rig)")
    p.add_argument("--tag", action="append", default=[], metavar="TAG",
                   help="a tag for the catalog (repeatable); runs tagged test or fault-matrix are left out "
                        "of `vdlm-hil runs` unless asked for")
    p.add_argument("--yes", action="store_true", help="on a real rig (--backend can, not virtual/vcan/loopback): "
                   "start without asking after the pre-run summary")
    p.add_argument("--allow-uncalibrated", action="store_true",
                   help="drive a real rig although its rig config's certificates read 'to enter'")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, KIND[:CHANNEL][@START_S[+DURATION_S]][,key=value] (repeatable; see drivers/faults.py)")
    from vdlm_hil.run.realtime import add_arguments as add_realtime_arguments

    add_realtime_arguments(p)
    p.set_defaults(func=_command)


class RunStatus(StrEnum):
    """A run's verdict (summary.json's "status")."""

    PASSED = "passed"  # every step passed
    FAILED = "failed"  # a step failed its criteria
    ABORTED = "aborted"  # an abort alarm, a signal, the rig's data lost


@dataclass
class RunResult:
    """A run's folder, its summary and, for tests and benchmarks, every record and event."""

    run_dir: Path
    status: RunStatus
    exit_code: int
    summary: dict = field(default_factory=dict)
    records: np.ndarray | None = None  # every period's record (SAMPLE_DTYPE)
    events: list = field(default_factory=list)  # every Event
    summary_folder: Path | None = None  # where summary.json/.md and report.html went (the run folder, a fallback, none)


class _KeepRigLink:
    """While the main thread waits for something slow before the loop (the logger process's start: a
    few seconds, far more on a loaded machine), a thread reads the bus and sends the safe command once
    a period, before the run's clock (no fault window open), so that the rig node neither drops the
    application for not reading (its backlog limit) nor sees the commands stop. `daq=None`: nothing
    to keep. `rt` (the run's RealtimeSession): the thread joins the loop's CPU just below the loop at
    once; at normal priority on a loaded machine it fell behind, the rig node dropped the link at its
    backlog limit and the handshake then found no data ("rig heartbeat missing")."""

    def __init__(self, daq, safe_command: float, period_s: float, rt=None):
        self.daq, self.safe, self.period_s, self.rt = daq, safe_command, period_s, rt
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vdlm-hil rig link", daemon=True)

    def _run(self):
        from drivers.daq import BEFORE_RUN_S

        while not self._stop.wait(self.period_s):
            self.daq.read(BEFORE_RUN_S, self.period_s)
            self.daq.write(BEFORE_RUN_S, self.period_s, self.safe)

    def __enter__(self):
        if self.daq is not None:
            self._thread.start()
            if self.rt is not None:
                self.rt.adopt_threads()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


def metadata(campaign, proto, alarms, rig_config, backend: str, bus: dict | None, pacing: str, run_id: str) -> dict:
    """The run's start document: who, what, with which configuration and software; `alarms` the
    `AlarmSpec`s the run checks (`Safety.specs`, in the order of their bits)."""
    from drivers.daq import CHANNELS
    from vdlm_hil import build_info
    from vdlm_hil.parameter_file import sha256

    cal = rig_config.calibration
    build = build_info()
    return {
        "run_id": run_id,
        "start_time": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "host": socket.gethostname(),
        "software_version": build["version"], "software_commit": build["commit"], "software_dirty": build["dirty"],
        "backend": backend,
        "bus": bus,
        "pacing": pacing,
        "period_s": campaign.period_s,
        "campaign": {"name": campaign.name, "operator": campaign.operator, "rig": campaign.rig,
                     "description": campaign.description, "path": str(Path(campaign.path).resolve()),
                     "text": campaign.text, "steps": [asdict(s) for s in campaign.steps]},
        "controller": asdict(campaign.gains),
        "alarms": [asdict(a) for a in alarms],
        "parameters": str(proto.source), "parameters_sha256": sha256(proto.source),
        "rig_config": {"path": rig_config.source, "bus": rig_config.bus, "node": asdict(rig_config.node)},
        "calibration": {c: {"coefficients": list(cal.coefficients[k]), "certificate": cal.certificates[k]}
                        for k, c in enumerate(CHANNELS)},
    }


class _Signals:
    """SIGINT/SIGTERM while the run's folder exists: the loop's `stop_requested` (held until the
    loop exists, then handed to it); the previous handlers back on `restore`."""

    def __init__(self):
        self.name, self.loop = "", None
        self._previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, sig, _frame) -> None:
        self.name = signal.Signals(sig).name
        if self.loop is not None:
            self.loop.stop_requested = self.name

    def attach(self, loop) -> None:
        """The loop stops for a signal from here, and at its first period for one that came before."""
        self.loop = loop
        if self.name:
            loop.stop_requested = self.name

    def restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


class _Progress:
    """A tqdm bar over the campaign's periods; `update` from a `Watch`'s thread (no terminal I/O in the loop)."""

    def __init__(self, ring, total: int, disable: bool):
        from tqdm import tqdm

        self.ring, self.step_name, self.shown = ring, "", 0
        self.bar = tqdm(total=total, unit="period", unit_scale=True, disable=disable, file=sys.stderr, leave=False)

    def update(self) -> None:
        count = self.ring.count
        self.bar.set_description(self.step_name, refresh=False)
        self.bar.update(count - self.shown)
        self.shown = count

    def close(self) -> None:
        self.bar.close()


TWIN_LEAD_PERIODS = 40
SIMULATED_DRAIN_S = 0.01
"""In simulated time the loop stays at most 40 periods (0.04 s of loop time) ahead of the records its
recorder has taken, and the recorder drains every 10 ms: the twin's residual alarms reach the loop's
safety within ~0.05 s of loop time whatever the host's speed (at 100 periods a loaded machine put a
stroke drift's alarm 0.117 s after the twin's decision, past the 0.6 s goal); in real time the
logger's pipe and its 50 ms drain set that delay."""


def execute(campaign, *, backend: str = "sim", out: str | Path = "logs", params: str | Path = DEFAULT_PARAMETER_FILE,
            rig_config_path: str | Path | None = None, bus_options: dict | None = None, pacing: str | None = None,
            logs: bool = True, viewer: bool = False, progress: bool = False, faults=(), realtime=None,
            viewer_url: str | None = None, viewer_port: int = 9876, operator: str | None = None,
            socket_folder: str | Path | None = None, tags=(), compiling=None, status: bool | None = None,
            twin: bool = True) -> RunResult:
    """Run a loaded campaign (see the module docstring); the run folder and its summary. `faults`:
    `drivers.faults.Fault`s on the run's clock, beside the campaign steps' own. `realtime`: a
    `RealtimeRequest` for a run paced in real time (default: SCHED_FIFO at the rig config's priority);
    `RealtimeRefused` if it is required and refused. `viewer_url`/`viewer_port`: the live view
    (`vdlm_hil.recording.rerun_log`); `operator`: who runs it (default the campaign's, then "ci" in
    CI, then the login name: `vdlm_hil.operator.prerun.run_operator`); `socket_folder`: where the
    control socket of `vdlm-hil ctl` goes (`vdlm_hil.operator.channel`); `tags`: the catalog's tags
    of the run; `compiling`: a `KernelCompileProgress` to close before the steps (its bar must not
    sit under the run's); `status`: the live status line under the progress bar (default: with
    `progress` on a terminal); `twin`: the model beside the rig in the recorder (`vdlm_hil.twin`;
    False: without it, for a benchmark side by side)."""
    from drivers.calibration import SIM_RIG, load_rig_config
    from drivers.daq import DaqError, Pacing, RunSetup, Status
    from plant.kinematics import MotorKinematics
    from plant.parameters import load_prototype
    from plant.rig import Rig
    from vdlm_hil.run.backends import open_run_backend, run_pacing, run_readiness
    from vdlm_hil.run.campaign import check_rig_limits
    from vdlm_hil.run.controller import PiController
    from vdlm_hil.run.estimator import DisplacementMap, Estimator
    from vdlm_hil.run.folders import check_log_folder, make_run_dir
    from vdlm_hil.run.loop import ControlLoop, LoopConfig
    from vdlm_hil.run.plan import campaign_faults, plan_campaign
    from vdlm_hil.run.safety import Safety
    from vdlm_hil.run.samples import Event, EventKind, EventLog, SampleRing
    from vdlm_hil.recording.recorder import RecorderError
    from vdlm_hil.run.stops import LOG_WRITE_FAILED, RunStop
    from vdlm_hil.operator.prerun import run_operator
    from vdlm_hil.twin import TwinStage, operating_points
    from vdlm_hil.operator.sequencer import Sequencer, ring_capacity
    from vdlm_hil.operator.session import OperatorSession

    # plan: nothing touched yet (the backend built, not configured: a setup that does not fit it is one line now)
    pacing = run_pacing(backend, pacing)
    if viewer and not 0 < viewer_port < 65536:
        raise OptionError(f"--viewer-port {viewer_port}: must be a port number in 1 ... 65535")
    proto = load_prototype(params)
    rig_config = load_rig_config(rig_config_path or SIM_RIG)
    check_rig_limits(campaign, rig_config.limits)  # a campaign tightens the rig's limits, never loosens them
    who, who_from = run_operator(operator, campaign)
    tags = sorted({str(t) for t in tags})
    if status is None:
        status = progress and sys.stderr.isatty()
    events = EventLog()
    sequence: list[Sequencer] = []
    model: dict = {}  # the kinematics and the displacement map, once planned

    def on_fault(t_s, fault, started):
        step = sequence[0].current_step if sequence else -1
        events.append(Event(t_s, EventKind.FAULT, f"{fault.describe()}: {'injected' if started else 'cleared'}",
                            fault.channel, action="inject" if started else "clear", step=step))

    def make_rig():
        first = campaign.steps[0]
        return Rig(proto, first.speed_rpm, first.delta_p_pa, model["dmap"].l14_at(campaign.initial_displacement),
                   seed=campaign.seed, kin=model["kin"], as_built=rig_config.as_built)

    faults = [*faults, *campaign_faults(campaign)]
    daq = open_run_backend(backend, RunSetup(rig_config, campaign.period_s, make_rig, dict(bus_options or {})),
                           faults, on_fault)
    kin = model["kin"] = MotorKinematics(proto)
    dmap = model["dmap"] = DisplacementMap(kin)
    plan = plan_campaign(campaign, proto, kin, dmap)
    rt = None  # real-time scheduling: checked here, before anything runs (--require-rt refuses now)
    if pacing is Pacing.REALTIME:
        from vdlm_hil.run.realtime import RealtimeRequest, RealtimeSession

        rt = RealtimeSession(realtime or RealtimeRequest(priority=rig_config.realtime.priority))
    check_log_folder(Path(out), campaign.duration_s)  # the summary files need it too, with or without logs
    # configure
    if daq.configure() is not Status.SUCCESS:
        raise DaqError(daq.reason)
    recorder = None
    # real time from here (the rig handshake on a loaded machine needs it too) to the end, also on errors
    grant = rt.enter() if rt else None
    signals = _Signals()
    try:
        run_dir = make_run_dir(Path(out), campaign.name)
        bus = daq.bus_info
        # The ring holds the whole run, so that the steps are judged after it, off the schedule
        # (np.zeros is lazy: memory is taken as records are written).
        ring = SampleRing(ring_capacity(campaign, plan))  # the plan, retries, pauses (vdlm_hil.operator)
        for f in faults:
            events.append(Event(0.0, EventKind.FAULT, f"planned: {f.describe()}", f.channel, action="planned"))
        est = Estimator(kin, dmap)
        safety = Safety(campaign.safety, est, events, campaign.period_s)
        loop = ControlLoop(daq, est, safety, PiController(campaign.gains, campaign.period_s), ring, events,
                           LoopConfig(campaign.period_s, realtime=pacing is Pacing.REALTIME))
        signals.attach(loop)
        sequencer = Sequencer(campaign, plan, loop, daq, events, tolerance_fraction=proto.cam.tolerance_fraction)
        sequence.append(sequencer)
        log_failure = ""  # the logs could not start (disk full, the folder gone): the rig is not driven
        try:
            daq.start_trace(run_dir)
            if logs:
                stage = TwinStage(proto.source, campaign.period_s, operating_points(campaign.steps)) if twin else None
                recorder = _recorder(ring, events, run_dir, proto, kin, rt, grant, viewer, viewer_port, viewer_url, stage,
                                     safety.residual_alarm)
                meta = metadata(campaign, proto, safety.specs, rig_config, backend, bus, pacing, run_dir.name) \
                    | {"operator": who, "operator_from": who_from, "tags": tags}
                with _KeepRigLink(daq if backend == "can" else None, campaign.safety.safe_valve_command,
                                  campaign.period_s, rt):
                    recorder.start(meta | {"realtime": grant.to_dict() if grant else None})
        except (OSError, RecorderError, DaqError) as exc:
            recorder, log_failure = None, f"{LOG_WRITE_FAILED}: {exc}"
        loop.stop_flag = RunStop(daq, recorder)  # a failed sink, a lost link: the run stops, the valve safe
        if recorder is not None and pacing is not Pacing.REALTIME:
            loop.logs_behind = lambda: recorder.behind
            loop.lead_periods = TWIN_LEAD_PERIODS
        if log_failure:
            wall_s, stop_reason, recorder_report = 0.0, log_failure, None
            events.append(Event(0.0, EventKind.STOP, log_failure, "valve_command", campaign.safety.safe_valve_command,
                                "safe_valve"))
        else:
            # activate: just before the steps (a bus's backlog drained, its code paths warm)
            if daq.activate(run_readiness(campaign)) is not Status.SUCCESS:
                if recorder is not None:
                    recorder.stop(f"fail: {daq.reason}")
                daq.close()
                shutil.rmtree(run_dir, ignore_errors=True)  # nothing ran: nothing is left behind
                raise DaqError(daq.reason)
            # steps
            session = OperatorSession(events, campaign.period_s, run_dir.name, loop, console=progress,
                                      socket_folder=socket_folder, on_control_lost=campaign.safe_state.on_control_lost)
            sequencer.control = session.control
            if compiling is not None:
                compiling.close()
            wall_s, stop_reason, recorder_report = _run_steps(sequencer, recorder, session, pacing, progress, rt,
                                                              status)
    finally:
        signals.restore()
        if rt:
            rt.leave()
        daq.close()  # the bus released, also after a failed log or a lost link
    stop_reason = loop.stop_flag.after_close(stop_reason)  # logs that failed as they closed: not a whole run
    # judge, summary
    results = _step_rows([(a, _judge(campaign, a.step, ring.buffer[a.first:a.last], events, plan, proto, a.outcome))
                          for a in sequencer.attempts])
    summary = _summary(campaign, run_dir, backend, bus, pacing, results, ring, loop, events, wall_s, stop_reason,
                       recorder_report)
    if logs and twin:  # the twin ran beside the loop: its residuals per step (recomputed from the records, as it formed them)
        _add_residuals(summary, ring.buffer[:ring.count], proto, campaign)
    summary["realtime"] = rt.grant.to_dict() if rt else None
    summary.update(operator=who, operator_from=who_from, tags=tags)
    folder = write_summary(run_dir, summary, ring.buffer[:ring.count])
    return RunResult(run_dir, RunStatus(summary["status"]), summary["exit_code"], summary, ring.buffer[:ring.count],
                     events.all(), folder)


def _add_residuals(summary: dict, records, proto, campaign) -> None:
    """Each step's residual summary (`vdlm_hil.twin.residual_summary`) into its summary row, `residuals`."""
    from vdlm_hil.twin import operating_points, recompute, residual_summary

    residuals = recompute(records, proto, campaign.period_s, points=operating_points(campaign.steps))
    rows = {row["step"]: row for row in residual_summary(residuals, records["step"])}
    for step in summary.get("steps", []):
        row = rows.get(step.get("index"))
        step["residuals"] = {k: v for k, v in row.items() if k != "step"} if row else None


def _recorder(ring, events, run_dir: Path, proto, kin, rt, grant, viewer: bool, viewer_port: int, viewer_url,
              twin=None, on_residual_alarm=None):
    """The recorder of run.mcap and run.rrd: its sinks in the logger process in real time (`rt`),
    off the loop's interpreter lock, else in its thread; the twin (`vdlm_hil.twin`) beside them, its
    residual alarms to `on_residual_alarm` (the loop's safety)."""
    from functools import partial

    from vdlm_hil.recording.mcap_log import McapSink
    from vdlm_hil.recording.recorder import LOGGER_NICE, LOGGER_NICE_BESIDE_FIFO, Recorder
    from vdlm_hil.recording.rerun_log import RerunSink

    if rt:
        return Recorder(ring, events, [partial(McapSink, run_dir / "run.mcap"),
                                       partial(RerunSink.from_parameters, run_dir / "run.rrd", proto.source,
                                               spawn=viewer, port=viewer_port, connect=viewer_url)],
                        process=True, cpus=rt.logger_cpus, nice=LOGGER_NICE_BESIDE_FIFO if grant.fifo else LOGGER_NICE,
                        twin=twin, on_residual_alarm=on_residual_alarm)
    return Recorder(ring, events, [McapSink(run_dir / "run.mcap"),
                                   RerunSink(run_dir / "run.rrd", kin, spawn=viewer, port=viewer_port, connect=viewer_url)],
                    twin=twin, on_residual_alarm=on_residual_alarm, period_s=SIMULATED_DRAIN_S)


def _run_steps(sequencer, recorder, session, pacing, progress: bool, rt=None, status: bool = False):
    """The steps on the active backend through the operator's `Sequencer`, then the backend's
    deactivation (the safe command out), whatever happened: signals stop the loop after the current
    period (`_Signals`), a failed log sink too (the loop checks the recorder's flag); the operator's session is
    polled beside the progress bar; under real time (`rt`, a RealtimeSession) the helper threads join
    the loop's CPU and the collector runs between steps; `status`: the live status line beside the
    bar (`vdlm_hil.operator.console.StatusLine`, from the same thread). The loop's wall time, the
    run's stop reason and the recorder's report."""
    from drivers.daq import DaqError, Pacing
    from vdlm_hil.operator.console import StatusLine
    from vdlm_hil.run.samples import Event, EventKind
    from vdlm_hil.run.watch import Watch

    loop, campaign = sequencer.loop, sequencer.campaign
    bar = _Progress(loop.ring, sequencer.plan.periods, disable=not progress)
    if session.hint:
        bar.bar.set_postfix_str(session.hint, refresh=False)

    def on_step(step, state):
        if rt and not state:  # the collector runs here, between steps, never inside one
            rt.between_steps()
        bar.step_name = f"{step.name} [{state}]" if state else step.name

    sequencer.on_step = on_step
    line = StatusLine(loop.ring, loop.safety.specs, [s.name for s in campaign.steps]) if progress and status else None
    watch = Watch(bar.update, session.poll, *((line.update,) if line else ()))
    switch = sys.getswitchinterval()
    if pacing is Pacing.REALTIME:  # a logger thread holding the GIL then hands it over within 0.1 ms, not 5 ms
        sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    wall0 = time.perf_counter()
    stop_reason = "completed"
    try:
        if rt:  # the recorder's, the progress bar's and the bus's threads onto the loop's CPU, just below it
            rt.adopt_threads()
        _, stop_reason = sequencer.run()
    except DaqError as exc:
        stop_reason = f"fail: {exc}"
    finally:
        wall_s = time.perf_counter() - wall0
        sys.setswitchinterval(switch)
        loop.daq.deactivate()
        watch.close()
        if line is not None:
            line.close()
        bar.close()
        safe = campaign.safety.safe_valve_command  # what the deactivation wrote
        loop.events.append(Event(loop.k * campaign.period_s, EventKind.STOP, stop_reason, "valve_command", safe,
                                 "safe_valve"))
        session.close()
        recorder_report = recorder.stop(stop_reason) if recorder else None
    return wall_s, stop_reason, recorder_report


def _judge(campaign, step, records, events, plan, proto, outcome) -> dict:
    """One step's row: each criterion measured against its limit, settling measured and predicted.
    A step that did not run to its end is not judged on its criteria (each holds over the whole
    step): each says "not judged (the step ended by …)" beside what it measured over what ran, and
    the step fails by how it ended."""
    from vdlm_hil.operator.console import ended_by, failed_by
    from vdlm_hil.operator.readings import alarm_text
    from vdlm_hil.operator.sequencer import step_clock
    from vdlm_hil.run.controller import settling_time
    from vdlm_hil.run.loop import Outcome

    k = step.index
    records, t = step_clock(records, k)  # a pause is outside the step's clock
    l14 = records["actuator_stroke_m"] + proto.servo.actuator_retracted_l14_m
    hold = records[t >= step.hold_start_s - 1e-9]
    c = step.criteria
    rows = []
    measured_settle = None
    if step.moves and len(records):
        measured_settle = settling_time(t, l14, plan.start_l14_m[k], plan.target_l14_m[k], proto.cam.tolerance_fraction)
    complete = outcome.outcome is Outcome.COMPLETED
    all_events = events.all()
    ended = ended_by(outcome, all_events, campaign.period_s)

    def verdict(ok: bool) -> dict:
        if not complete:
            return {"passed": None, "result": "not judged", "note": f"not judged (the step ended by {ended[1]})"}
        return {"passed": bool(ok), "result": "pass" if ok else "fail"}

    if c.settle_within_s is not None:
        ok = measured_settle is not None and measured_settle <= c.settle_within_s
        rows.append({"criterion": "settle within", "measured": measured_settle, "limit": c.settle_within_s,
                     "unit": "s", **verdict(ok)})
    if c.hold_within is not None:
        err = float(np.max(np.abs(hold["displacement"] - hold["setpoint"]))) if len(hold) else None
        rows.append({"criterion": "hold within ±", "measured": err, "limit": c.hold_within, "unit": "fraction",
                     **verdict(err is not None and err <= c.hold_within)})
    if c.mean_force_within is not None:
        from vdlm_hil.model_uncertainty import Transducers, mean_force_limit_n

        model = plan.model_force_n[k]
        mean = float(np.mean(hold["force_n"])) if len(hold) else None
        diff = abs(mean - model) if mean is not None else None
        limit = mean_force_limit_n(c.mean_force_within, model, plan.model_friction_band_n[k],
                                   Transducers.from_prototype(proto))
        rows.append({"criterion": "mean force within", "measured": diff, "limit": limit["limit_n"], "unit": "N",
                     **verdict(diff is not None and diff <= limit["limit_n"]),
                     "measured_force_n": mean, "model_force_n": model, "relative_limit": limit["relative"],
                     "absolute_limit_n": limit["absolute_n"], "friction_n": limit["friction_n"],
                     "transducers_n": limit["transducers_n"]})
    safe = bool(np.any(records["safe_state"])) if len(records) else False
    passed = complete and not safe and all(r["passed"] for r in rows)
    step_events = [e for e in all_events if e.step == k and e.kind in ("alarm", "overrun")]
    return {
        "index": k + 1, "name": step.name, "status": "pass" if passed else "skipped" if outcome.outcome is Outcome.SKIPPED
        else "fail", "outcome": str(outcome), "failed_by": None if passed else failed_by(outcome, rows, safe),
        "ended_by": ended[0] if ended else None,
        "speed_rpm": step.speed_rpm, "delta_p_pa": step.delta_p_pa, "displacement": step.displacement,
        "settling_time_s": step.settling_time_s, "duration_s": step.duration_s,
        "criteria": rows, "safe_state": safe,
        "settling": {"measured_s": measured_settle, "predicted_s": plan.predicted_settling_s[k]} if step.moves else None,
        "alarms": [alarm_text(e.cause, e.channel, campaign.period_s) for e in step_events if e.kind == "alarm"],
        "timing": timing(records, sum(1 for e in step_events if e.kind == "overrun")),
    }


def _step_rows(judged: list) -> list[dict]:
    """A row per step that ran: its last attempt's, with the attempts before it (`retry`) listed."""
    rows: dict[int, dict] = {}
    for _attempt, row in judged:
        earlier = rows.get(row["index"])
        row["attempts"] = ([*earlier["attempts"], {"outcome": earlier["outcome"], "failed_by": earlier["failed_by"]}]
                           if earlier else [])
        rows[row["index"]] = row
    return sorted(rows.values(), key=lambda r: r["index"])


def _command(args: argparse.Namespace) -> int:
    from vdlm_hil.operator.compiling import KernelCompileProgress

    compiling = None if args.quiet else KernelCompileProgress()  # the model's first import may compile
    try:
        return _run_command(args, compiling)
    finally:
        if compiling is not None:
            compiling.close()


def _run_command(args: argparse.Namespace, compiling) -> int:
    from drivers.daq import DaqError
    from drivers.faults import parse_fault
    from vdlm_hil.operator.console import closing_block
    from vdlm_hil.run.campaign import check_rig_limits, load_campaign
    from vdlm_hil.text import printable

    campaign = load_campaign(args.campaign)  # a bad file: CampaignError, one line, exit 2 (cli.main)
    faults = [parse_fault(spec) for spec in args.fault]  # FaultError: one line, exit 2
    bus_options = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("host", args.host),
                                     ("port", args.port)) if v is not None}
    if args.viewer_url:
        from vdlm_hil.recording.rerun_log import viewer_address

        viewer_address(args.viewer_url)  # a malformed URL: one line, exit 2
    if args.backend == "can":  # before a real rig is driven: the summary, the confirmation (vdlm_hil.operator.prerun)
        from drivers.calibration import SIM_RIG, load_rig_config
        from vdlm_hil.operator.prerun import check_before_hardware

        rig_config = load_rig_config(args.rig_config or SIM_RIG)
        check_rig_limits(campaign, rig_config.limits)  # before the operator is asked anything
        check_before_hardware(campaign, rig_config, {**rig_config.bus, **bus_options}, operator=args.operator,
                              yes=args.yes, allow_uncalibrated=args.allow_uncalibrated)  # PreRunRefused: exit 2
    from vdlm_hil.run.realtime import request_from_args

    try:
        result = execute(campaign, backend=args.backend, out=args.out, params=args.params,
                         rig_config_path=args.rig_config, bus_options=bus_options, pacing=args.pacing,
                         logs=not args.no_logs, viewer=args.viewer, progress=not args.quiet, faults=faults,
                         realtime=request_from_args(args, args.rig_config), viewer_url=args.viewer_url,
                         viewer_port=args.viewer_port, operator=args.operator, tags=args.tag, compiling=compiling)
    except (DaqError, LogFolderError) as exc:
        print(printable(f"vdlm-hil: {exc}"), file=sys.stderr)
        return EXIT_BAD_INPUT
    s = result.summary
    for step in s["steps"]:
        print(printable(step_line(step)))
    t = s["timing"]
    print(f"loop: {s['loop_time_s']:.2f} s of loop time in {s['wall_time_s']:.2f} s; lateness p99 "
          f"{_fmt(t['lateness_us']['p99'])} µs, overruns {t['overruns']}")
    if s.get("realtime"):
        print(realtime_line(s["realtime"]))
    print("\n".join(closing_block(s, result.run_dir, result.summary_folder)))
    return result.exit_code


def step_line(step: dict) -> str:
    """A step's line at the end of the run: its result, how it ended or what failed it, each
    criterion measured against its limit (or not judged), the settling measured and predicted."""
    from vdlm_hil.run.summary import criterion_result

    detail = "; ".join(f"{r['criterion']} {_fmt(r['measured'], r['unit'])} (limit {_fmt(r['limit'], r['unit'])})"
                       + (", not judged" if criterion_result(r, step) == "not judged" else "")
                       for r in step.get("criteria", []))
    settle = step.get("settling")
    if settle:
        detail += f"; settling {_fmt(settle['measured_s'], 's')} measured, {_fmt(settle['predicted_s'], 's')} predicted"
    why = step.get("ended_by") and f"ended by {step['ended_by']}" or step.get("failed_by")
    return (f"step {step['index']} {step['name']}: {step['status']}" + (f" ({why})" if why else "")
            + (f" — {detail.lstrip('; ')}" if detail else ""))
