"""`vdlm-hil replay bus.blf [--out DIR] [--campaign C] [--rig-config R] [--params P]`: a recorded CAN
trace (the can backend's bus.blf) through the estimator and the recorder again, into a run folder of
its own (run.mcap, run.rrd, summary.json/.md, report.html) that `vdlm-hil compare` takes.

The frames go through the replay backend (`drivers.replay.ReplayDaq`: the DBC, counters and
checksums, the calibration), the estimator (displacement, actuator forces) and into the sample
record, which the recorder hands to its sinks as in a run. Two ways to place the frames on periods:

- The trace in its run folder (beside the run.mcap it was recorded with, as `vdlm-hil run --backend
  can` leaves it): each of the run's periods takes the frames stamped up to the newest one that
  period read (its `daq_t_s`, on the bus clock the trace keeps, plus `STAMP_SLACK_S` for the BLF's
  rounding). The campaign, the parameter file and the calibration are the run's (its start
  document); `--rig-config` replaces the calibration (a corrected certificate), `--params` the
  parameters. The run's periods, times and steps, what its controller and safety did (setpoint,
  valve command, PI parts, alarm bits, safe state) and its events are kept: that is what happened.
  The measured channels, their freshness and the estimates are the replay's; with the run's own
  calibration they equal the run's (tests/test_replay.py).
- A trace on its own (`--campaign` required, `--rig-config` default sim): the campaign's plan from
  step 1's start, the first operating point the application sent (the sequencer sends it just
  before that step's first period), one period every period_s of the trace's clock, each taking the
  frames stamped up to its deadline. The setpoint is the plan's, the valve command the last one the
  application sent, the PI parts NaN (no controller runs), the alarm bits and safe state those of
  the campaign's safety run again on the replayed measurement (a safe state then holds to the end:
  no recovery is replayed). A run that paused, retried a step or skipped deadlines is placed wrong
  this way: replay it from its run folder.

The steps are judged on the replayed samples by the campaign's criteria, each ended as in the run
(its summary.json), else as far as the samples reach. The metadata is the run's with `backend`
"replay", `bus` the trace, and `replay`: the trace, the run it came from, how its frames were
placed, and where the calibration came from.
"""

from __future__ import annotations

import argparse
import math
import socket
import tempfile
import time
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from plant.errors import OptionError
from plant.parameters import DEFAULT_PARAMETER_FILE

STAMP_SLACK_S = 1e-6
"""A BLF stores times as ns offsets from a start rounded to ms: read back, a frame's stamp may differ
from the one the run saw by float rounding (~0.2 µs at today's Unix times)."""


@dataclass(frozen=True)
class _Run:
    """The run a trace was recorded with: its samples, events, start document and summary."""

    folder: Path
    samples: np.ndarray
    events: list
    metadata: dict
    summary: dict | None


def _recorded_run(trace: Path) -> _Run | None:
    from vdlm_hil.recording.mcap_log import read_run
    from vdlm_hil.recording.run_data import read_summary

    mcap = trace.parent / "run.mcap"
    if not mcap.is_file():
        return None
    samples, events, meta = read_run(mcap)
    return _Run(trace.parent, samples, sorted(events, key=lambda e: e.t_s), meta, read_summary(trace.parent / "summary.json"))


def campaign_of(meta: dict, source: Path):
    """The campaign a run ran, loaded from the text its start document holds (the file may have changed since)."""
    from vdlm_hil.recording.mcap_log import RunLogError
    from vdlm_hil.run.campaign import load_campaign

    camp = meta.get("campaign") or {}
    if not camp.get("text"):
        raise RunLogError(f"{source}: its start document holds no campaign text; replay the trace on its own with --campaign")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / Path(camp.get("path") or "campaign.toml").name
        path.write_text(camp["text"], encoding="utf-8")
        campaign = load_campaign(path)
    return replace(campaign, path=camp.get("path") or campaign.path)


def calibration_of(meta: dict, source: Path):
    """The calibration a run applied, from its start document."""
    from drivers.calibration import Calibration
    from drivers.daq import CHANNELS
    from vdlm_hil.recording.mcap_log import RunLogError

    cal = meta.get("calibration") or {}
    if set(cal) != set(CHANNELS):
        raise RunLogError(f"{source}: its start document has no calibration of every channel; give --rig-config")
    return Calibration(tuple(tuple(float(c) for c in cal[ch]["coefficients"]) for ch in CHANNELS),
                       tuple(str(cal[ch]["certificate"]) for ch in CHANNELS))


def application_frames(trace: Path) -> tuple[float, np.ndarray, np.ndarray]:
    """What the application sent, read from a trace the replay backend has opened: the time of its
    first operating point (nan without one), and the times and values of its valve commands (good
    frames only)."""
    import can

    from drivers.codec import FrameCodec

    codec = FrameCodec(receives=("HilValveCommand", "HilOperatingPoint"))
    first_op, times, commands = math.nan, [], []
    reader = can.LogReader(str(trace))
    frames = iter(reader)
    while True:
        try:
            msg = next(frames, None)
        except Exception:  # a file corrupt part-way: what came before it, as the replay backend does
            msg = None
        if msg is None:
            break
        decoded = codec.decode(msg)
        if decoded is None:
            continue
        name, values = decoded
        if name == "HilOperatingPoint" and math.isnan(first_op):
            first_op = msg.timestamp
        elif name == "HilValveCommand" and "ValveCommand" in values:
            times.append(msg.timestamp)
            commands.append(values["ValveCommand"])
    reader.stop()
    order = np.argsort(times, kind="stable")
    return first_op, np.asarray(times)[order], np.asarray(commands, dtype=float)[order]


def _outcome(text: str | None, complete: bool, cause: str):
    """A step's ending: the run's summary's text ("completed", "safe state: …"), else whether the
    samples hold the step whole."""
    from vdlm_hil.run.loop import Outcome, StepResult

    if text:
        head, _, reason = text.partition(": ")
        try:
            return StepResult(Outcome(head), reason)
        except ValueError:
            pass
    return StepResult(Outcome.COMPLETED) if complete else StepResult(Outcome.STOPPED, cause)


@dataclass(frozen=True)
class _Inputs:
    """What a replay applies: the campaign, parameters and calibration, and the run if there is one;
    `config` the rig config given (None: the run's calibration)."""

    trace: Path
    run: _Run | None
    campaign: object
    proto: object
    calibration: object
    config: object | None


def _inputs(trace: Path, campaign, rig_config, params) -> _Inputs:
    from drivers.calibration import SIM_RIG, load_rig_config
    from drivers.daq import DaqError
    from plant.parameters import load_prototype
    from vdlm_hil.run.campaign import load_campaign

    if not trace.is_file():
        raise DaqError(f"cannot replay {trace}: no such file")
    run = _recorded_run(trace)
    if run is not None and campaign is not None:
        raise OptionError(f"--campaign: {trace} sits in its run folder {run.folder}, whose campaign it replays; "
                          "--campaign is for a trace on its own")
    if run is None and campaign is None:
        raise OptionError(f"{trace}: no run.mcap beside it: give the campaign it ran (--campaign)")
    source = trace.parent / "run.mcap"
    meta = run.metadata if run else {}
    camp = campaign_of(meta, source) if run else load_campaign(campaign)
    proto = load_prototype(params or meta.get("parameters") or DEFAULT_PARAMETER_FILE)
    config = load_rig_config(rig_config or SIM_RIG) if rig_config or not run else None
    return _Inputs(trace, run, camp, proto, config.calibration if config else calibration_of(meta, source), config)


def _start_document(inp: _Inputs, run_id: str, bus: dict, replay_info: dict, alarms) -> dict:
    """The replay's run_start: the run's own (its campaign, operator, controller, alarms) or, for a
    trace on its own, what `vdlm-hil run` would write; then this replay's software, host and time,
    the backend, the calibration applied and `replay`."""
    from drivers.daq import CHANNELS
    from vdlm_hil import build_info
    from vdlm_hil.recording.mcap_log import RESERVED_START_KEYS
    from vdlm_hil.run.runner import metadata

    cal = inp.calibration
    if inp.run is None:
        meta = metadata(inp.campaign, inp.proto, alarms, inp.config, "replay", bus, "replay", run_id) \
            | {"operator": inp.campaign.operator}
    else:
        build = build_info()
        meta = {k: v for k, v in inp.run.metadata.items()
                if k not in (*RESERVED_START_KEYS, "stop", "complete", "recovered")}
        meta |= {"run_id": run_id, "start_time": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
                 "host": socket.gethostname(), "software_version": build["version"],
                 "software_commit": build["commit"], "software_dirty": build["dirty"],
                 "parameters": str(inp.proto.source)}
        if inp.config is not None:
            meta["rig_config"] = {"path": inp.config.source, "bus": inp.config.bus}
    return meta | {"backend": "replay", "bus": bus, "pacing": "replay", "realtime": None, "replay": replay_info,
                   "calibration": {c: {"coefficients": list(cal.coefficients[k]), "certificate": cal.certificates[k]}
                                   for k, c in enumerate(CHANNELS)}}


RUN_FIELDS = ("period", "t_s", "lateness_s", "work_s", "step", "setpoint", "valve_command", "pi_p", "pi_i",
              "alarm_bits", "safe_state")
"""The fields a replay from the run folder takes from the run's own record: what happened."""


class _Placement:
    """Which trace time each period reads at, and the fields of its record the trace does not give
    (module docstring): from the run's records, or from the campaign's plan and the application's frames."""

    def __init__(self, inp: _Inputs, plan, dmap, safety):
        self.run, self.period = inp.run, inp.campaign.period_s
        if inp.run is not None:
            self.reads_s = np.fmax.accumulate(inp.run.samples["daq_t_s"]) + STAMP_SLACK_S
            self.text = "as the run read them: each period the frames up to its newest one (daq_t_s)"
            self.pending = list(inp.run.events)  # its events, handed on as the replay passes their time
            return
        first_op, self.command_t, self.commands = application_frames(inp.trace)
        if math.isnan(first_op):
            from drivers.daq import DaqError

            raise DaqError(f"cannot replay {inp.trace}: it holds no operating point from the application, "
                           "so step 1's start is not known")
        self.reads_s = first_op + self.period * np.arange(plan.periods)
        self.text = f"the campaign's plan from the first operating point (trace time {first_op:.6f} s)"
        self.step_of = np.repeat(np.arange(len(plan.references_m)), [len(r) for r in plan.references_m])
        self.setpoint = [dmap.fraction_at(float(x)) for x in np.concatenate(plan.references_m)]
        self.names = [s.name for s in inp.campaign.steps]
        self.safety, self.pending = safety, []

    def fill(self, r: np.ndarray, k: int, m) -> None:
        """The record's fields that are not the replay's own measurement and estimates."""
        if self.run is not None:
            src = self.run.samples[k]
            for name in RUN_FIELDS:
                r[name] = src[name]
            return
        from vdlm_hil.run.samples import Event, EventKind

        t, step = k * self.period, int(self.step_of[k])
        if k == 0 or step != self.step_of[k - 1]:
            self.pending.append(Event(t, EventKind.PHASE, f"step {step + 1}: {self.names[step]}", step=step))
        safe = self.safety.check(t, step, m)
        j = int(np.searchsorted(self.command_t, self.reads_s[k], side="right")) - 1
        r["period"], r["t_s"], r["lateness_s"], r["work_s"], r["step"] = k, t, 0.0, math.nan, step
        r["setpoint"], r["valve_command"] = self.setpoint[k], self.commands[j] if j >= 0 else math.nan
        r["pi_p"] = r["pi_i"] = math.nan
        r["alarm_bits"], r["safe_state"] = self.safety.alarm_bits, safe is not None

    def ended(self, daq, k: int, m) -> bool:
        """A trace on its own ends before the plan: the period reads past its last rig frame."""
        return self.run is None and daq.finished and self.reads_s[k] > m.t_s + self.period


def _judge_steps(inp: _Inputs, plan, records: np.ndarray, events) -> list[dict]:
    """A row per step that ran: its last attempt (from its last phase event) judged by the campaign's
    criteria (`runner._judge`), ended as the run's summary says, else as far as the samples reach."""
    from vdlm_hil.run.runner import _judge
    from vdlm_hil.run.samples import EventKind

    judged = {s["index"]: s for s in (inp.run.summary or {}).get("steps", [])} if inp.run else {}
    rows = []
    for step, ref in zip(inp.campaign.steps, plan.references_m):
        starts = [e.t_s for e in events.all() if e.kind == EventKind.PHASE and e.step == step.index]
        if not starts:
            continue
        first = int(np.searchsorted(records["t_s"], starts[-1]))
        own = first + np.flatnonzero(records["step"][first:] == step.index)
        if not len(own):
            continue
        outcome = _outcome(judged.get(step.index + 1, {}).get("outcome"), len(own) >= len(ref),
                           "the run did not close" if inp.run else "the trace ends")
        rows.append(_judge(inp.campaign, step, records[first:own[-1] + 1], events, plan, inp.proto, outcome)
                    | {"attempts": []})
    return rows


def replay_trace(trace: str | Path, *, out: str | Path = "logs", campaign: str | Path | None = None,
                 rig_config: str | Path | None = None, params: str | Path | None = None):
    """Replay a CAN trace into a new run folder under `out` (see the module docstring); the
    `runner.RunResult` of the replayed run. One-line errors (`UserError`) for a trace that cannot
    be read, a campaign missing or given twice, a bad config or log folder."""
    from drivers.daq import CHANNELS, DaqError, Status
    from drivers.replay import ReplayDaq
    from plant.kinematics import MotorKinematics
    from vdlm_hil.recording.mcap_log import McapSink
    from vdlm_hil.recording.recorder import Recorder
    from vdlm_hil.recording.rerun_log import RerunSink
    from vdlm_hil.run.estimator import DisplacementMap, Estimator
    from vdlm_hil.run.folders import check_log_folder, make_run_dir
    from vdlm_hil.run.plan import plan_campaign
    from vdlm_hil.run.runner import RunResult, RunStatus
    from vdlm_hil.run.safety import Safety
    from vdlm_hil.run.samples import SAMPLE_DTYPE, Event, EventKind, EventLog, SampleRing
    from vdlm_hil.run.summary import build_summary, write_summary

    inp = _inputs(Path(trace), campaign, rig_config, params)
    camp, period = inp.campaign, inp.campaign.period_s
    kin = MotorKinematics(inp.proto)
    dmap = DisplacementMap(kin)
    plan = plan_campaign(camp, inp.proto, kin, dmap)
    est, events = Estimator(kin, dmap), EventLog()
    safety = Safety(camp.safety, est, events, period)  # re-judges a trace on its own; specs for its metadata
    daq = ReplayDaq(inp.trace, period_s=period, calibration=inp.calibration)
    try:
        if daq.configure() is not Status.SUCCESS or daq.activate() is not Status.SUCCESS:
            raise DaqError(daq.reason)
        place = _Placement(inp, plan, dmap, safety)
        n = len(place.reads_s)
        check_log_folder(Path(out), n * period)
        run_dir = make_run_dir(Path(out), f"{camp.name}-replay")
    except BaseException:
        daq.close()
        raise
    run = inp.run
    replay_info = {"trace": str(inp.trace.resolve()), "trace_bytes": inp.trace.stat().st_size,
                   "of_run": (run.metadata.get("run_id") or run.metadata.get("uid")) if run else None,
                   "run_folder": str(run.folder.resolve()) if run else None, "placed": place.text,
                   "calibration_from": inp.config.source if inp.config else "the run's start document"}
    bus = {"interface": "replay", "trace": replay_info["trace"]}
    ring = SampleRing(n + 2)
    recorder = Recorder(ring, events, [McapSink(run_dir / "run.mcap"), RerunSink(run_dir / "run.rrd", kin)])
    recorder.start(_start_document(inp, run_dir.name, bus, replay_info, safety.specs))
    wall0 = time.perf_counter()
    stop_reason = "completed"
    try:
        for k in range(n):
            m = daq.seek(float(place.reads_s[k]))
            if place.ended(daq, k, m):
                stop_reason = f"fail: the trace ends before the campaign does (at t = {k * period:.3f} s)"
                break
            est.update(m)
            r = np.zeros((), SAMPLE_DTYPE)
            place.fill(r, k, m)
            r["daq_t_s"] = m.t_s
            for c, name in enumerate(CHANNELS):
                r[name] = m.values[c]
            r["fresh_mask"] = sum(1 << b for b, fresh in enumerate(m.fresh) if fresh)
            r["displacement"], r["force_n"], r["force1_n"], r["force2_n"] = (est.displacement, est.force_n,
                                                                           est.force1_n, est.force2_n)
            while place.pending and place.pending[0].t_s <= r["t_s"]:
                events.append(place.pending.pop(0))
            ring.buffer[ring.count % ring.capacity] = r
            ring.commit()
    finally:
        daq.close()
        wall_s = time.perf_counter() - wall0
        records = ring.buffer[:ring.count]
        if run:
            stop_reason = (run.metadata.get("stop") or {}).get("reason") or "fail: the run did not close (its cut run.mcap replayed)"
        for e in place.pending:
            events.append(e)
        if not run:
            events.append(Event(float(records["t_s"][-1]) + period if len(records) else 0.0, EventKind.STOP, stop_reason))
        report = recorder.stop(stop_reason)
    loop = SimpleNamespace(k=int(records["period"][-1]) + 1 if len(records) else 0,
                           overruns=sum(1 for e in events.all() if e.kind == EventKind.OVERRUN))
    loop.skipped = loop.k - len(records)  # the run's deadlines skipped after overruns
    summary = build_summary(camp, run_dir, "replay", bus, "replay", _judge_steps(inp, plan, records, events), ring, loop,
                            events, wall_s, stop_reason, report) | {"realtime": None, "replay": replay_info}
    write_summary(run_dir, summary, records)
    return RunResult(run_dir, RunStatus(summary["status"]), summary["exit_code"], summary, records, events.all())


def add_parser(sub) -> None:
    """Register `vdlm-hil replay`."""
    p = sub.add_parser("replay", help="re-run the estimator and the recorder on a recorded CAN trace (bus.blf) into a run folder")
    p.add_argument("trace", help="the CAN trace: a run folder's bus.blf (or any .blf/.asc/.log python-can reads)")
    p.add_argument("--out", default="logs", help="folder of the run folders (default: logs)")
    p.add_argument("--campaign", help="for a trace without its run folder: the campaign it ran (a file or a shipped name)")
    p.add_argument("--rig-config", help="the calibration to apply (default: the run's; sim for a trace on its own)")
    p.add_argument("--params", help="parameter file of the motor (default: the run's, else the prototype's)")
    p.set_defaults(func=_command)


def _command(args: argparse.Namespace) -> int:
    result = replay_trace(args.trace, out=args.out, campaign=args.campaign, rig_config=args.rig_config,
                          params=args.params)  # a UserError: one line, exit 2 (vdlm_hil.cli)
    s = result.summary
    for step in s["steps"]:
        print(f"step {step['index']} {step['name']}: {step['status']}"
              + (f" ({step['failed_by']})" if step.get("failed_by") else ""))
    print(f"replayed {s['replay']['trace']}: {s['timing']['periods']} periods, {s['status']}: {s['stop_reason']}")
    print(f"run folder: {result.run_dir}")
    return result.exit_code
