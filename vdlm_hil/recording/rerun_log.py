"""The run's rerun recording (`logs/<run-id>/run.rrd`, and live in a viewer: `vdlm-hil run --viewer`).

Entity paths: every sample field `f` of group `g` (`vdlm_hil.recording.channels`) is a scalar series at
`/measured<g.topic>/<f>` (e.g. `/measured/motor/cylinder/cylinder_pa`); a model prediction of the
same quantity goes to `/model<g.topic>/<f>`, so the default views show both wherever both exist.
The linkage is drawn as 2D line strips at `/measured/linkage` (`/model/linkage` for the model) at
about `LINKAGE_RATE_HZ`; events are a text log at `/events`; the run's start and stop documents are
text at `/run/start` and `/run/stop`. One timeline, `time` (duration: the loop's t_s; period k is
at k·period_s, so a second `period` timeline would only add 8 bytes per value).

All data goes through `send_columns`, one call per entity per ~250 records from the recorder (its
thread, or the logger process), never per sample (one `log` call costs tens of µs). The recording
id is the run id, so a model recording written later with `write_model_recording` merges with the
run in the viewer (`rerun run.rrd model.rrd`) or on disk (`rerun rrd merge`).
"""

from __future__ import annotations

import collections
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from plant.kinematics import MotorKinematics
from plant.errors import OptionError
from vdlm_hil import strict_json
from vdlm_hil.recording.channels import FIELDS, GROUPS, Field
from vdlm_hil.recording.rrd_pipe import RrdPipe
from vdlm_hil.run.samples import Event

APPLICATION_ID = "vdlm-hil"
MEASURED, MODEL = "/measured", "/model"
RESIDUAL = "/residual"
"""The twin's residuals, `/residual/<name>` (`vdlm_hil.twin.RESIDUALS`)."""
EVENTS_ENTITY = "/events"
LINKAGE_RATE_HZ = 30.0
"""Display rate of the linkage drawing: smooth to the eye, ~1 kinematic solve per 33 ms of data."""
LINE_RADIUS_M = 6e-4
SEND_SAMPLES = 250
SEND_INTERVAL_S = 0.25
CLOSE_FLUSH_TIMEOUT_S = 30.0
"""How long closing waits for run.rrd's writer and its pipe's copy; past it the sink is reported failed
(`log write failed`) rather than the run waiting for ever."""
"""The sink sends when it holds this many records or this much wall time has passed: fewer, larger
chunks (each chunk costs ~2 kB and ~0.1 ms per entity) at a live-view delay of at most ~0.3 s."""

_TOPIC = {f.name: g.topic for g in GROUPS for f in g.fields}
_LEVEL = {"alarm": "WARN", "overrun": "WARN", "fault": "ERROR", "log_lost": "ERROR", "stop": "INFO", "recovery": "WARN",
          "operator": "INFO"}


def entity(field: str, prefix: str = MEASURED) -> str:
    """Entity path of a sample field's series, e.g. entity("cylinder_pa", MODEL)."""
    return f"{prefix}{_TOPIC[field]}/{field}"


# The paper's Fig 8 rows (title, fields), then the panels of the loop.
FIG8_ROWS = (
    ("piston position", ("piston_travel_m",)),
    ("cylinder pressure", ("cylinder_pa",)),
    ("cap/rod pressures", ("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa")),
    ("displacement", ("displacement", "setpoint")),
    ("actuator force", ("force_n", "force1_n", "force2_n")),
)
LOOP_PANELS = (
    ("controller", ("valve_command", "pi_p", "pi_i")),
    ("timing", ("lateness_s", "work_s")),
    ("safety", ("alarm_bits", "safe_state", "step")),
    ("shaft", ("shaft_speed_rad_s",)),
    ("actuator stroke", ("actuator_stroke_m",)),
)


def _series_view(title: str, fields: tuple[str, ...]) -> rrb.TimeSeriesView:
    units = sorted({FIELDS[f].unit for f in fields})
    contents = [f"+ {entity(f, prefix)}" for f in fields for prefix in (MEASURED, MODEL)]
    return rrb.TimeSeriesView(name=f"{title} [{', '.join(units)}]", origin="/", contents=contents)


def default_blueprint() -> rrb.Blueprint:
    """Fig 8's rows on the left; the linkage, the loop's panels and the events on the right."""
    left = rrb.Vertical(*(_series_view(t, f) for t, f in FIG8_ROWS), name="Fig 8")
    right = rrb.Vertical(
        rrb.Spatial2DView(name="linkage", origin="/", contents=[f"+ {MEASURED}/linkage", f"+ {MODEL}/linkage"]),
        rrb.Tabs(*(_series_view(t, f) for t, f in LOOP_PANELS),
                 rrb.TimeSeriesView(name="residuals (the twin) [Pa, m, m^3/s, N]", origin="/", contents=[f"+ {RESIDUAL}/**"])),
        rrb.TextLogView(name="events", origin=EVENTS_ENTITY),
        row_shares=[3, 2, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), collapse_panels=True)


def _label(f: Field, prefix: str) -> str:
    return f"{f.name} ({prefix.strip('/')})"


_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75))
_COLOUR = {f: _PALETTE[k] for _, fields in FIG8_ROWS + LOOP_PANELS for k, f in enumerate(fields)}


def series_style(field: str, prefix: str = MEASURED, name: str | None = None) -> rr.SeriesLines:
    """A series' name and colour: distinct within its panel; the model's the same hue, lighter and thinner."""
    colour = _COLOUR.get(field, _PALETTE[0])
    if prefix == MEASURED:
        return rr.SeriesLines(names=name or _label(FIELDS[field], prefix), colors=[colour], widths=[1.5])
    light = tuple(int(c + 0.55 * (255 - c)) for c in colour)
    return rr.SeriesLines(names=name or _label(FIELDS[field], prefix), colors=[light], widths=[1.0])


def _indexes(t_s: np.ndarray) -> list:
    return [rr.TimeColumn("time", duration=t_s)]


# ---------------------------------------------------------------------- the linkage
_LINKAGE_COLOURS = {"link I": (255, 127, 14), "link II": (140, 86, 75), "rocker": (31, 119, 180),
                    "coupler": (44, 160, 44), "piston": (230, 230, 230), "ring": (148, 103, 189),
                    "actuator": (214, 39, 40), "cam": (127, 127, 127)}
_CAM_POINTS = 421


def linkage_parts(kin: MotorKinematics) -> list[str]:
    """Names of the strips `linkage_strips` returns per frame, in order."""
    per_module = ["link I", "link II", "rocker", "coupler", "piston"]
    return per_module * kin.n_modules + ["ring"] * kin.n_modules + ["actuator", "cam"]


def linkage_strips(kin: MotorKinematics, shaft_angle_rad: np.ndarray, l14_m: np.ndarray) -> np.ndarray:
    """The mechanism as line strips per frame, world frame [m]: an object array (frames, strips) of
    (points, 2) arrays, in the order of `linkage_parts`. l14 is clipped to the end stops."""
    lo, hi = kin.l14_range_m
    cam = np.asarray(shaft_angle_rad, dtype=float)
    l14 = np.clip(np.asarray(l14_m, dtype=float), lo, hi)
    state = kin.solve(cam, l14)
    j = kin.joint_positions(state)
    turn = np.exp(1j * kin.module_angles)[:, None]  # module frame → world
    pivot, joint, wrist, roller = (p * turn for p in (j.pivot, j.rocker_joint, j.wrist_pin, j.roller))
    pivot_1 = kin.dam.pivot_1 * turn
    link2 = kin.proto.links.l12_m * np.exp(1j * state.dam.theta12)[None, :] * turn
    ring_joint = kin.proto.links.l13_m * np.exp(1j * state.dam.theta13)
    axis = (1.0 + 0j) * turn  # the piston axis (+x of each module frame)
    phi = np.linspace(0.0, 2 * np.pi, _CAM_POINTS)
    pitch = kin.cam.series(phi) * np.exp(1j * phi)
    n, frames = kin.n_modules, cam.size
    out = np.empty((frames, len(linkage_parts(kin))), dtype=object)
    for k in range(frames):
        strips = []
        for m in range(n):
            w = wrist[m, k]
            strips += [(pivot_1[m, 0], pivot[m, k]), (pivot[m, k], link2[m, k]), (pivot[m, k], joint[m, k]),
                       (joint[m, k], w, roller[m, k], joint[m, k]), (w - 0.012 * axis[m, 0], w)]
        strips += [(0j, link2[m, k]) for m in range(n)]
        strips += [(kin.dam.actuator_pivot, ring_joint[k])]
        out[k, :-1] = [np.column_stack([np.real(s), np.imag(s)]) for s in map(np.asarray, strips)]
        z = pitch * np.exp(1j * cam[k])
        out[k, -1] = np.column_stack([z.real, z.imag])
    return out


def linkage_call(kin: MotorKinematics, t_s, shaft_angle_rad, l14_m, prefix: str = MEASURED) -> tuple:
    """The `send_columns` call (method, args, kwargs) drawing the linkage at the given instants
    under `prefix`/linkage."""
    t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
    strips = linkage_strips(kin, np.atleast_1d(shaft_angle_rad), np.atleast_1d(l14_m))
    columns = rr.LineStrips2D.columns(strips=list(strips.reshape(-1))).partition([strips.shape[1]] * strips.shape[0])
    return "send_columns", (f"{prefix}/linkage",), {"indexes": _indexes(t_s), "columns": columns}


def send_linkage(rec: rr.RecordingStream, kin: MotorKinematics, t_s, shaft_angle_rad, l14_m, prefix: str = MEASURED) -> None:
    """Draw the linkage at the given instants under `prefix`/linkage (one `send_columns`)."""
    if np.size(t_s):
        name, args, kwargs = linkage_call(kin, t_s, shaft_angle_rad, l14_m, prefix)
        getattr(rec, name)(*args, **kwargs)


def linkage_style_call(kin: MotorKinematics, prefix: str = MEASURED) -> tuple:
    """The static `log` call (method, args, kwargs) of the linkage strips' colours and widths (the
    model's drawn lighter and thinner)."""
    alpha = 255 if prefix == MEASURED else 110
    colours = [(*_LINKAGE_COLOURS[p], alpha) for p in linkage_parts(kin)]
    radius = LINE_RADIUS_M if prefix == MEASURED else LINE_RADIUS_M / 2
    return "log", (f"{prefix}/linkage", rr.LineStrips2D.from_fields(colors=colours, radii=[radius] * len(colours))), \
        {"static": True}


def log_linkage_style(rec: rr.RecordingStream, kin: MotorKinematics, prefix: str = MEASURED) -> None:
    """Log the linkage strips' static style (`linkage_style_call`) to a recording."""
    name, args, kwargs = linkage_style_call(kin, prefix)
    getattr(rec, name)(*args, **kwargs)


# ---------------------------------------------------------------------- the live view
VIEWER_START_TIMEOUT_S = 5.0
"""How long a spawned viewer or a viewer's URL may take to accept connections (a viewer's window
opens in 1-3 s here); the run does not wait for it: the live view's own thread does."""
SPAWN_GRACE_S = 1.0
"""A spawned viewer listens on its port before it opens its window (and exits without a display,
~0.1 s later here): it counts as started once it still runs this long after it listens."""
VIEWER_CLOSE_TIMEOUT_S = 2.0
"""How long the end of a run waits for the live view to send what is left to the viewer."""
LIVE_QUEUE_BATCHES = 64
"""Batches (~250 records each) the live view holds for a viewer that is slow or still starting; older
ones are dropped (and counted): the viewer then shows the run from later on, the file has it all."""


def viewer_address(url: str) -> tuple[str, int]:
    """Host and port of a viewer's gRPC URL (`rerun+http://127.0.0.1:9876/proxy`); ValueError if it has none."""
    from urllib.parse import urlparse

    parsed = urlparse(url)
    try:
        port = parsed.port
    except ValueError:
        port = None
    if not parsed.hostname or port is None or not parsed.scheme.startswith("rerun"):
        raise OptionError(f"--viewer-url {url!r}: not a rerun gRPC URL (e.g. rerun+http://127.0.0.1:9876/proxy)")
    return parsed.hostname, port


def spawn_viewer(port: int, log) -> subprocess.Popen:
    """Start the rerun viewer shipped with rerun-sdk listening on 127.0.0.1:port, in its own session
    (Ctrl-C in the run's terminal leaves it open); its output goes to `log` (a file object)."""
    from vdlm_hil.recording.recover import rerun_cli

    return subprocess.Popen([rerun_cli(), "--bind", "127.0.0.1", "--port", str(port), "--memory-limit", "25%"],
                            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def _notify(line: str) -> None:
    print(f"vdlm-hil: {line}", file=sys.stderr, flush=True)


class LiveView:
    """A second recording stream, to a viewer, fed from its own thread.

    A gRPC sink with nothing listening blocks every send for seconds (measured: 5 s per batch) and
    its shutdown as long; so the file's stream never shares a sink with the viewer. The sink hands
    each batch of calls (`RecordingStream` method, arguments) to `submit`, which never waits; the
    thread first waits up to `VIEWER_START_TIMEOUT_S` for the viewer's port to accept a connection
    (and for a spawned viewer, that it still runs), then replays the static calls and sends the
    batches. A viewer that does not come is one line (`notify`) and the run goes on with its files.
    `close` waits at most `VIEWER_CLOSE_TIMEOUT_S` (the thread is a daemon: a viewer that hangs
    mid-run cannot hold the end of a run; rerun's own exit handler then waits at most its 5 s).
    """

    def __init__(self, url: str, recording_id: str, *, process: subprocess.Popen | None = None, log=None,
                 notify=_notify, start_timeout_s: float = VIEWER_START_TIMEOUT_S):
        self.url = url
        self.host, self.port = viewer_address(url)
        self.recording_id = recording_id
        self.process, self.log, self.notify = process, log, notify
        self.start_timeout_s = start_timeout_s
        self.dropped = 0  # batches dropped for a slow viewer
        self.connected = False
        self.failure = ""
        self._static: list[tuple] = []
        self._queue: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self._abandoned = False
        self._thread = threading.Thread(target=self._run, name="vdlm-hil live view", daemon=True)
        self._thread.start()

    def static(self, calls: list[tuple]) -> None:
        """Calls every viewer must get first (recording name, start document, styles)."""
        with self._cond:
            self._static += calls
            if self.connected:
                self._queue.append(calls)
                self._cond.notify()

    def submit(self, calls: list[tuple]) -> None:
        """Queue one batch of calls; never blocks (the oldest batch goes when the queue is full)."""
        with self._cond:
            if len(self._queue) >= LIVE_QUEUE_BATCHES:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(calls)
            self._cond.notify()

    def close(self, calls: list[tuple], timeout_s: float = VIEWER_CLOSE_TIMEOUT_S) -> bool:
        """Send the last calls and end the stream within timeout_s; whether it ended in time."""
        with self._cond:
            self._queue.append(calls)
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self._abandoned = True  # one line for the viewer's failure: the thread says nothing more
            self.notify(f"viewer {self.url}: did not take the end of the run within {timeout_s:g} s; "
                        "left behind (the files are complete)")
            return False
        return True

    def _reachable(self) -> bool:
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            listening = self._listening()
            if listening and self.process is None:
                return True
            if listening:  # the viewer serves its port before it opens its window: it must outlive that
                with self._cond:
                    self._cond.wait(SPAWN_GRACE_S)
                if self.process.poll() is None:
                    return True
                if self.process.returncode == 0 and self._listening():  # a viewer already ran there: use it
                    return True
            if self.process is not None and self.process.poll() is not None and not self._listening():
                self.failure = f"the viewer exited (code {self.process.returncode}): {self._last_output()}"
                return False
            with self._cond:
                if self._closing or time.monotonic() > deadline:
                    self.failure = f"nothing accepts connections on {self.host}:{self.port} within {self.start_timeout_s:g} s"
                    return False
                self._cond.wait(0.1)

    def _listening(self) -> bool:
        with socket.socket() as s:
            s.settimeout(0.2)
            return s.connect_ex((self.host, self.port)) == 0

    def _last_output(self) -> str:
        if self.log is None:
            return "no output"
        self.log.seek(0)
        lines = [ln.strip() for ln in self.log.read().decode(errors="replace").splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("Error")]
        return re.sub(r" at \S+\.rs:\d+:", ":", (errors or lines or ["no output"])[-1])[:200]

    def _run(self) -> None:
        if not self._reachable():
            self.notify(f"viewer {self.url}: {self.failure}; the run records to its files only")
            return
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        try:
            rec.set_sinks(rr.GrpcSink(self.url), default_blueprint=default_blueprint())
            with self._cond:
                self.connected = True
                pending, self._queue = [self._static, *self._queue], collections.deque()
            while True:
                for calls in pending:
                    for name, args, kwargs in calls:
                        getattr(rec, name)(*args, **kwargs)
                with self._cond:
                    while not self._queue and not self._closing:
                        self._cond.wait(0.5)
                    if not self._queue and self._closing:
                        break
                    pending, self._queue = list(self._queue), collections.deque()
            rec.flush(timeout_sec=VIEWER_CLOSE_TIMEOUT_S)
        except Exception as exc:  # a viewer gone mid-run: the files go on, the line says so
            if not self._abandoned:
                self.notify(f"viewer {self.url}: stopped streaming: {exc}")
        finally:
            rec.disconnect()


# ---------------------------------------------------------------------- the sink
class RerunSink:
    """`SampleSink` writing the run's recording to `path`, and live to a viewer.

    The recording id is the run folder's name (`logs/<run-id>/run.rrd`) unless given. Live: `spawn`
    starts the rerun viewer on 127.0.0.1:`port`; `connect` streams to a viewer or server already
    running (a gRPC URL, e.g. `rerun+http://127.0.0.1:9876/proxy`); either goes through a `LiveView`,
    which nothing of the run waits for beyond `VIEWER_CLOSE_TIMEOUT_S`. The file is written either way.
    `kin` draws the linkage from the measured shaft angle and actuator stroke (l14 = stroke +
    [servo] actuator_retracted_l14_m); every numeric field is a series (see the module docstring).
    """

    def __init__(self, path: str | Path, kin: MotorKinematics, *, spawn: bool = False, port: int = 9876,
                 connect: str | None = None, recording_id: str | None = None, linkage_rate_hz: float = LINKAGE_RATE_HZ,
                 notify=_notify):
        if connect is not None:
            viewer_address(connect)  # a malformed URL is bad input, before anything runs
        self.path = Path(path)
        self.kin = kin
        self.spawn = spawn
        self.port = port
        self.connect = connect
        self.recording_id = recording_id
        self.notify = notify
        self.linkage_period_s = 1.0 / linkage_rate_hz
        self.retracted_l14_m = kin.proto.servo.actuator_retracted_l14_m
        self.rec: rr.RecordingStream | None = None
        self.pipe: RrdPipe | None = None  # run.rrd's bytes from rerun's writer (`vdlm_hil.recording.rrd_pipe`)
        self.live: LiveView | None = None
        self._next_frame_t = -np.inf
        self._fields = [f for g in GROUPS for f in g.fields]
        self._last_t = 0.0
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self._residuals_pending: list[np.ndarray] = []
        self._last_send = 0.0

    @classmethod
    def from_parameters(cls, path: str | Path, params_file: str | Path | None = None, **kwargs) -> RerunSink:
        """A sink with the kinematics of a parameter file (default: the prototype's); picklable as a
        factory (`functools.partial(RerunSink.from_parameters, path)`) for the logger process."""
        from plant.parameters import DEFAULT_PARAMETER_FILE, load_prototype

        return cls(path, MotorKinematics(load_prototype(params_file or DEFAULT_PARAMETER_FILE)), **kwargs)

    def _apply(self, calls: list[tuple], static: bool = False) -> None:
        """Make the calls on the file's stream and hand them to the live view."""
        for name, args, kwargs in calls:
            getattr(self.rec, name)(*args, **kwargs)
        if self.live is not None:
            (self.live.static if static else self.live.submit)(calls)

    def _start_live(self, run_id: str) -> None:
        url, process, log = self.connect, None, None
        if self.spawn and not url:
            url = f"rerun+http://127.0.0.1:{self.port}/proxy"
            log = tempfile.TemporaryFile()
            try:
                process = spawn_viewer(self.port, log)
            except OSError as exc:
                self.notify(f"viewer: cannot start {exc.filename or 'rerun'}: {exc.strerror or exc}; "
                            "the run records to its files only")
                return
        if url:
            self.live = LiveView(url, run_id, process=process, log=log, notify=self.notify)

    def open(self, metadata: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        run_id = self.recording_id or self.path.parent.name  # logs/<run-id>/run.rrd
        self.pipe = RrdPipe(self.path)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id)
        try:
            self.rec.set_sinks(rr.FileSink(self.pipe.path), default_blueprint=default_blueprint())
        except BaseException:
            self.pipe.close(CLOSE_FLUSH_TIMEOUT_S)
            raise
        self._start_live(run_id)
        calls = [("send_recording_name", (run_id,), {}),
                 ("log", ("/run/start", rr.TextDocument(_document("run start", metadata),
                                                        media_type=rr.MediaType.MARKDOWN)), {"static": True})]
        calls += [("log", (entity(f.name), series_style(f.name)), {"static": True}) for f in self._fields]
        calls.append(linkage_style_call(self.kin))
        self._apply(calls, static=True)
        self._last_send = time.monotonic()

    def write(self, samples: np.ndarray, events: list[Event]) -> None:
        self.pipe.check()  # the disk full: the recorder learns it at the next batch
        if len(samples):
            self._pending.append(samples)
            self._pending_n += len(samples)
            self._last_t = float(samples["t_s"][-1])
            if self._pending_n >= SEND_SAMPLES or time.monotonic() - self._last_send >= SEND_INTERVAL_S:
                self._send_pending()
        if events:
            self._apply([self._events_call(events)])

    def write_residuals(self, residuals: np.ndarray) -> None:
        """The twin's residuals (`vdlm_hil.twin.RESIDUAL_DTYPE`), sent with the samples."""
        self._residuals_pending.append(residuals)

    def _residual_calls(self) -> list[tuple]:
        from vdlm_hil.twin import LIMITS, RESIDUALS

        if not self._residuals_pending:
            return []
        r = np.concatenate(self._residuals_pending)
        self._residuals_pending = []
        indexes = _indexes(r["t_s"])
        return [("send_columns", (f"{RESIDUAL}/{name}",), {"indexes": indexes, "columns": rr.Scalars.columns(scalars=r[name])})
                for name in RESIDUALS + LIMITS]

    def _send_pending(self) -> None:
        if not self._pending:
            self._apply(self._residual_calls())
            return
        samples = np.concatenate(self._pending)
        self._pending, self._pending_n = [], 0
        indexes = _indexes(samples["t_s"])
        calls = [("send_columns", (entity(f.name),),
                  {"indexes": indexes, "columns": rr.Scalars.columns(scalars=samples[f.name].astype(np.float64))})
                 for f in self._fields]
        calls += self._linkage_calls(samples)
        calls += self._residual_calls()
        self._apply(calls)
        self._last_send = time.monotonic()

    def _linkage_calls(self, samples: np.ndarray) -> list[tuple]:
        """Frames at the display rate: the first sample at or after each frame time (after a gap in
        the records, the schedule restarts at the next sample). A frame the kinematics cannot solve
        (a reading far off the mechanism) is left out: the drawing is for the eye, the data is in the
        series."""
        t = samples["t_s"].tolist()
        picks = []
        for k, tk in enumerate(t):
            if tk >= self._next_frame_t:
                picks.append(k)
                step = self._next_frame_t + self.linkage_period_s
                self._next_frame_t = step if step > tk else tk + self.linkage_period_s
        s = samples[picks]
        s = s[np.isfinite(s["shaft_angle_rad"]) & np.isfinite(s["actuator_stroke_m"])]
        if not len(s):
            return []
        try:
            return [linkage_call(self.kin, s["t_s"], s["shaft_angle_rad"], s["actuator_stroke_m"] + self.retracted_l14_m)]
        except ValueError:
            return []

    def _events_call(self, events: list[Event]) -> tuple:
        text = [_event_text(e) for e in events]
        level = [_LEVEL.get(e.kind, "INFO") for e in events]
        t = np.array([e.t_s if np.isfinite(e.t_s) else self._last_t for e in events])
        return ("send_columns", (EVENTS_ENTITY,), {"indexes": _indexes(t),
                                                   "columns": rr.TextLog.columns(text=text, level=level)})

    def close(self, stop_reason: str) -> None:
        if self.rec is None:
            return
        rec = self.rec
        self._send_pending()
        calls = [("send_columns", (EVENTS_ENTITY,),
                  {"indexes": _indexes(np.array([self._last_t])),
                   "columns": rr.TextLog.columns(text=[f"run stopped: {stop_reason}"], level=["INFO"])}),
                 ("log", ("/run/stop", rr.TextDocument(_document("run stop", {"reason": stop_reason}),
                                                       media_type=rr.MediaType.MARKDOWN)), {"static": True})]
        for name, args, kwargs in calls:
            getattr(rec, name)(*args, **kwargs)
        rec.flush(timeout_sec=CLOSE_FLUSH_TIMEOUT_S)
        rec.disconnect()  # rerun's writer finishes the file and closes the pipe
        self.rec = None
        try:
            self.pipe.close(CLOSE_FLUSH_TIMEOUT_S)
        finally:
            if self.live is not None:
                self.live.close(calls)
                if self.live.dropped:
                    self.notify(f"viewer {self.live.url}: {self.live.dropped} batches dropped for a slow viewer "
                                "(the files have every record)")


def _event_text(e: Event) -> str:
    extra = [f"{e.channel} = {e.value:g}" if e.channel else "", f"action: {e.action}" if e.action else "",
             f"step {e.step}" if e.step >= 0 else ""]
    return f"{e.kind}: {e.cause}" + "".join(f"; {x}" for x in extra if x)


def _document(title: str, doc: dict) -> str:
    return f"# {title}\n\n```json\n{strict_json.dumps(doc)}\n```\n"


# ---------------------------------------------------------------------- model series for the comparison
def send_model_series(rec: rr.RecordingStream, field: str, t_s, values, *, name: str | None = None) -> None:
    """Add a model prediction of sample field `field` at loop times t_s [s] to a recording, beside
    the measured series (entity `entity(field, MODEL)`)."""
    path = entity(field, MODEL)
    rec.log(path, series_style(field, MODEL, name), static=True)
    rec.send_columns(path, indexes=_indexes(np.asarray(t_s, dtype=float)),
                     columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))


def write_model_recording(run_dir: str | Path, series: dict[str, tuple], *, kin: MotorKinematics | None = None,
                          linkage: tuple | None = None, path: str | Path | None = None) -> Path:
    """Write model predictions for a run as `run_dir/model.rrd` (same recording id as the run).

    series: {sample field: (t_s, values)}; linkage: optional (t_s, shaft_angle_rad, l14_m) drawn at
    /model/linkage with `kin`. Open with `rerun run.rrd model.rrd` to see both in the run's layout.
    """
    run_dir = Path(run_dir)
    out = Path(path) if path else run_dir / "model.rrd"
    unknown = sorted(set(series) - set(_TOPIC))
    if unknown:
        raise ValueError(f"model series {unknown}: not sample fields (known: {sorted(_TOPIC)})")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_dir.name)
    rec.set_sinks(rr.FileSink(str(out)))
    for field, (t_s, values) in series.items():
        send_model_series(rec, field, t_s, values)
    if linkage is not None:
        if kin is None:
            raise ValueError("a model linkage needs the kinematics (kin)")
        log_linkage_style(rec, kin, MODEL)
        send_linkage(rec, kin, *linkage, prefix=MODEL)
    rec.flush()
    rec.disconnect()
    return out
