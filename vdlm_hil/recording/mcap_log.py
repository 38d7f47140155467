"""The run's MCAP file (`logs/<run-id>/run.mcap`): one JSON channel per signal group, an events
channel, the run's start document as a metadata record at the start and its stop document at the end.

Layout (`vdlm_hil.recording.channels`): one channel per `GROUPS` entry, each message a flat JSON object of
that group's fields plus `period` and `t_s`; `/events` carries each `Event`. Schemas are JSON Schema
with each field's unit and sensor in its description (and as `unit`/`sensor` keywords); the channel
metadata repeats them as `units`/`sensors` JSON maps. Non-finite floats are written as `null`
(JSON has no NaN). Message log and publish time: the run's wall-clock origin + `t_s`; `sequence`:
the period number.

Documents, after Bluesky's start/stop: metadata record `run_start` (uid: the run id, the name of the
run folder `logs/<run-id>/`, which is also the rerun recording's id; time, the layout's version,
the sample dtype, the channels, then every key of the run's metadata, each value as JSON text) and
`run_stop` (uid, run_start, time, exit_status "success" | "abort" | "fail", reason, messages per topic).
A file without `run_stop` is from a run that did not close (killed, power lost).

Salvage: the writer closes its chunk and flushes the file at least every `flush_interval_s` of wall
time or `max_chunk_span_s` of loop time, whichever comes first, so a killed process loses what the
recorder had not drained plus at most one open chunk (< 0.3 s at the defaults). `read_run` reads
such a file record by record (the streaming reader `NonSeekingReader` is built on) and keeps every
complete chunk.
"""

from __future__ import annotations

import json
import math
import struct
import time
import uuid
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from zstandard import ZstdError

from plant.errors import UserError
from vdlm_hil import __version__, strict_json
from vdlm_hil.recording.channels import EVENTS_TOPIC, FIELDS, GROUPS, JOIN, JOIN_FIELDS, RUN_LOG_FORMAT, Field, Group
from vdlm_hil.run.samples import SAMPLE_DTYPE, Event

FLUSH_INTERVAL_S = 0.25
"""Wall time between chunk closes at most: bounds what a kill loses (with the recorder's 50 ms)."""
MAX_CHUNK_SPAN_S = 0.5
"""Loop time one chunk spans at most (matters when the loop runs faster than real time)."""
CHUNK_SIZE_BYTES = 4 << 20
"""The writer's own size limit, only a backstop: chunks are closed by time (~250 kB at 1 kHz)."""

RESERVED_START_KEYS = ("uid", "time", "time_origin_ns", "log_format", "software", "sample_dtype", "channels")
"""Keys of the start document the log writes itself; the run's metadata may not use them."""

_EXIT_STATUS_ABORT = ("aborted", "abort", "stopped", "sigterm", "sigint", "interrupted", "keyboardinterrupt",
                      "operator abort")


class _Json:
    """A value that `%r` formats as a JSON literal (null, true, false)."""

    __slots__ = ("text",)

    def __init__(self, text: str):
        self.text = text

    def __repr__(self) -> str:
        return self.text


_NULL, _TRUE, _FALSE = _Json("null"), _Json("true"), _Json("false")


def _json_type(dtype: np.dtype) -> str:
    """One JSON Schema type per field: Foxglove's schema reader takes no type lists (such as
    ["number", "null"]), so a float field is "number" and its description says that null stands for
    a value that is not a number."""
    if dtype.kind == "b":
        return "boolean"
    if dtype.kind in "iu":
        return "integer"
    return "number"


def _field_schema(f: Field) -> dict:
    text = f"{f.description} [{f.unit}]" + (f"; sensor: {f.sensor}" if f.sensor else "")
    out = {"type": _json_type(SAMPLE_DTYPE[f.name]), "description": text, "unit": f.unit}
    if f.sensor:
        out["sensor"] = f.sensor
    return out


def _group_fields(group: Group) -> tuple[Field, ...]:
    return JOIN + group.fields


def group_schema(group: Group) -> dict:
    """JSON Schema of one group's messages."""
    fields = _group_fields(group)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": group.topic,
        "description": f"{group.title}; one message per loop period, SI units, pressures absolute; "
                       f"a number field is null where its value is not a number (NaN, inf)",
        "type": "object",
        "properties": {f.name: _field_schema(f) for f in fields},
        "required": [f.name for f in fields],
    }


EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": EVENTS_TOPIC,
    "description": "alarms, phase changes, faults and the stop of the run, each with its cause",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "loop time of the event [s]", "unit": "s"},
        "kind": {"type": "string", "description": "alarm, alarm_cleared, phase, fault, overrun, stop, log_lost, ..."},
        "cause": {"type": "string", "description": "what happened, one line"},
        "channel": {"type": "string", "description": "the signal concerned, if any"},
        "value": {"type": "number", "description": "the signal's value, if any (SI); null if none"},
        "action": {"type": "string", "description": "what the loop did: indicate, safe_state, abort, ..."},
        "step": {"type": "integer", "description": "campaign step index, -1 outside steps"},
    },
    "required": ["t_s", "kind", "cause", "channel", "value", "action", "step"],
}


def exit_status(stop_reason: str) -> str:
    """Bluesky's exit status of a stop reason: "success" for "completed", "abort" for an abort alarm, an
    operator's or a signal's stop ("aborted: …", "stopped: …", "SIGTERM"), "fail" for anything else."""
    reason = stop_reason.strip().lower()
    if reason == "completed":
        return "success"
    return "abort" if reason.startswith(_EXIT_STATUS_ABORT) else "fail"


def _message_template(group: Group) -> str:
    """`template % row` gives the JSON text of one message (every value formatted by `%r`)."""
    return "{" + ",".join(f'"{f.name}":%r' for f in _group_fields(group)) + "}"


def _column(values: np.ndarray) -> list:
    """One field of a batch as Python values whose repr is JSON."""
    if values.dtype.kind == "b":
        return [_TRUE if v else _FALSE for v in values.tolist()]
    out = values.tolist()
    if values.dtype.kind == "f":
        for k in np.flatnonzero(~np.isfinite(values)).tolist():
            out[k] = _NULL
    return out


RESIDUAL_TOPIC = "/residual/twin"
"""The twin's residuals and residual alarms (`vdlm_hil.twin`), one message per loop record."""


class McapSink:
    """`SampleSink` writing one run's MCAP file; see the module docstring."""

    def __init__(self, path: str | Path, *, flush_interval_s: float = FLUSH_INTERVAL_S,
                 max_chunk_span_s: float = MAX_CHUNK_SPAN_S, time_origin_ns: int | None = None,
                 compression: CompressionType = CompressionType.ZSTD):
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self.max_chunk_span_s = max_chunk_span_s
        self.time_origin_ns = time_origin_ns
        self.compression = compression
        self.uid = self.path.parent.name  # the run id (logs/<run-id>/run.mcap): also the rerun recording id
        self.counts: dict[str, int] = {}
        self._file = None
        self._writer: Writer | None = None
        self._later_events: list[Event] = []  # ahead of the samples written so far: wait for theirs

    def open(self, metadata: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.time_origin_ns is None:
            self.time_origin_ns = time.time_ns()
        self._file = open(self.path, "wb")
        w = self._writer = Writer(self._file, chunk_size=CHUNK_SIZE_BYTES, compression=self.compression)
        w.start(profile="", library=f"vdlm-hil {__version__}")
        self._channels = []
        for g in GROUPS:
            fields = _group_fields(g)
            schema = w.register_schema(g.topic, "jsonschema", json.dumps(group_schema(g)).encode())
            meta = {"units": json.dumps({f.name: f.unit for f in fields}),
                    "sensors": json.dumps({f.name: f.sensor for f in fields if f.sensor})}
            self._channels.append((w.register_channel(g.topic, "json", schema, meta), _message_template(g), g))
        schema = w.register_schema(EVENTS_TOPIC, "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        self._events_channel = w.register_channel(EVENTS_TOPIC, "json", schema)
        self.counts = {g.topic: 0 for g in GROUPS} | {EVENTS_TOPIC: 0}
        start = {
            "uid": self.uid, "time": self.time_origin_ns / 1e9, "time_origin_ns": self.time_origin_ns,
            "log_format": RUN_LOG_FORMAT, "software": f"vdlm-hil {__version__}",
            "sample_dtype": [[name, SAMPLE_DTYPE[name].str] for name in SAMPLE_DTYPE.names],
            "channels": {g.topic: list(g.names) for g in GROUPS} | {EVENTS_TOPIC: list(EVENT_SCHEMA["properties"])},
        }
        for key, value in metadata.items():
            if key in RESERVED_START_KEYS:
                raise ValueError(f"run metadata key {key!r} is reserved by the run log's start document")
            start[key] = value
        w.add_metadata("run_start", {k: strict_json.dumps(v, indent=None) for k, v in start.items()})  # null for NaN/inf
        self._file.flush()
        self._last_flush = time.monotonic()
        self._chunk_t0 = math.nan

    def _stamp(self, t_s: float) -> int:
        return self.time_origin_ns + round(t_s * 1e9)

    def write(self, samples: np.ndarray, events: list[Event]) -> None:
        w = self._writer
        n = len(samples)
        t = samples["t_s"].tolist()
        period = samples["period"].tolist()
        rows = [(cid, template, list(zip(*(_column(samples[name]) for name in (*JOIN_FIELDS, *g.names)))))
                for cid, template, g in self._channels]
        events = sorted([*self._later_events, *events], key=lambda e: e.t_s)
        e = 0
        for k in range(n):
            while e < len(events) and events[e].t_s <= t[k]:
                self._write_event(events[e])
                e += 1
            stamp = self._stamp(t[k])
            seq = period[k] & 0xFFFFFFFF
            for cid, template, row in rows:
                w.add_message(cid, stamp, (template % row[k]).encode(), stamp, seq)
        self._later_events = events[e:]  # written beside the samples of their time, so a cut file's events end where its samples do
        for cid, _, g in self._channels:
            self.counts[g.topic] += n
        if n:
            if math.isnan(self._chunk_t0):
                self._chunk_t0 = t[0]
            if time.monotonic() - self._last_flush >= self.flush_interval_s or t[-1] - self._chunk_t0 >= self.max_chunk_span_s:
                self.flush()

    def write_residuals(self, residuals: np.ndarray) -> None:
        """The twin's residuals (`vdlm_hil.twin.RESIDUAL_DTYPE`) on their own channel, `/residual/twin`
        (registered with the first batch: a run without the twin has none)."""
        from vdlm_hil.twin import RESIDUAL_UNITS

        w = self._writer
        names = residuals.dtype.names
        if RESIDUAL_TOPIC not in self.counts:
            schema = {"type": "object", "title": RESIDUAL_TOPIC,
                      "properties": {n: {"type": ["number", "null"] if residuals.dtype[n].kind == "f" else "integer"}
                                     for n in names}}
            sid = w.register_schema(RESIDUAL_TOPIC, "jsonschema", json.dumps(schema).encode())
            units = {n: FIELDS[n].unit for n in ("period", "t_s", "alarm_bits")} | RESIDUAL_UNITS
            self._residual_channel = w.register_channel(RESIDUAL_TOPIC, "json", sid, {"units": json.dumps(units)})
            self._residual_template = "{" + ",".join(f'"{n}":%r' for n in names) + "}"
            self.counts[RESIDUAL_TOPIC] = 0
        rows = list(zip(*(_column(residuals[n]) for n in names)))
        t, period = residuals["t_s"].tolist(), residuals["period"].tolist()
        for k, row in enumerate(rows):
            stamp = self._stamp(t[k])
            w.add_message(self._residual_channel, stamp, (self._residual_template % row).encode(), stamp,
                          period[k] & 0xFFFFFFFF)
        self.counts[RESIDUAL_TOPIC] += len(rows)

    def _write_event(self, event: Event) -> None:
        d = event.to_dict()
        if not math.isfinite(d["value"]):
            d["value"] = None
        stamp = self._stamp(event.t_s)
        self._writer.add_message(self._events_channel, stamp, strict_json.dumps(d, indent=None).encode(), stamp,
                                   self.counts[EVENTS_TOPIC])
        self.counts[EVENTS_TOPIC] += 1

    def flush(self) -> None:
        """Close the open chunk and hand everything to the operating system."""
        self._writer.flush()
        self._last_flush = time.monotonic()
        self._chunk_t0 = math.nan

    def close(self, stop_reason: str) -> None:
        if self._writer is None:
            return
        for event in self._later_events:
            self._write_event(event)
        self._later_events = []
        stop = {"uid": str(uuid.uuid4()), "run_start": self.uid, "time": time.time(), "exit_status": exit_status(stop_reason),
                "reason": stop_reason, "num_events": self.counts}
        self._writer.flush()
        self._writer.add_metadata("run_stop", {k: strict_json.dumps(v, indent=None) for k, v in stop.items()})
        self._writer.finish()
        self._file.close()
        self._writer = None


class RunLogError(UserError):
    """A run's MCAP file cannot be read as a run log: one line naming the file and the cause."""


def read_start(path: str | Path) -> dict:
    """The run_start metadata of a run's MCAP file (written before any message: only the file's
    head is read); RunLogError if the file has none."""
    path = Path(path)
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Metadata) and record.name == "run_start":
                    return {k: json.loads(v) for k, v in record.metadata.items()}
                if isinstance(record, Message):
                    break
        except (McapError, EOFError, ValueError, struct.error) as exc:
            raise RunLogError(f"{path}: not a readable run log: {type(exc).__name__} {exc}".rstrip()) from None
    raise RunLogError(f"{path}: no run_start metadata record: not a vdlm-hil run log")


def read_run(path: str | Path) -> tuple[np.ndarray, list[Event], dict]:
    """Samples (`SAMPLE_DTYPE`, sorted by period), events and metadata of a run's MCAP file.

    Metadata is the start document (the run's own keys and the log's: uid, time_origin_ns,
    log_format, ...) with `stop`: the stop document, or None if the run did not close; then
    `complete` says whether the file ended cleanly. An unfinished file (a killed process) gives
    every complete chunk; a period is kept only if every group's message of it was read.
    """
    path = Path(path)
    start: dict | None = None
    stop = None
    topics: dict[int, str] = {}
    group_rows: dict[str, dict[int, dict]] = {g.topic: {} for g in GROUPS}
    events: list[Event] = []
    complete = True
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Message):
                    topic = topics[record.channel_id]
                    body = json.loads(record.data)
                    if topic == EVENTS_TOPIC:
                        events.append(Event(**{**body, "value": math.nan if body["value"] is None else body["value"]}))
                    elif topic in group_rows:
                        group_rows[topic][body["period"]] = body
                elif isinstance(record, Metadata):
                    doc = {k: json.loads(v) for k, v in record.metadata.items()}
                    if record.name == "run_start":
                        start = doc
                    elif record.name == "run_stop":
                        stop = doc
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
        except (McapError, EOFError, ValueError, KeyError, struct.error, ZstdError) as exc:
            if start is None:
                raise RunLogError(f"{path}: not a readable run log: {type(exc).__name__} {exc}".rstrip()) from None
            complete = False  # a truncated tail: keep what was read
    if start is None:
        raise RunLogError(f"{path}: no run_start metadata record: not a vdlm-hil run log")
    periods = sorted(set.intersection(*(set(rows) for rows in group_rows.values())))
    samples = np.zeros(len(periods), dtype=SAMPLE_DTYPE)
    for topic, rows in group_rows.items():
        for name in next(g for g in GROUPS if g.topic == topic).names + JOIN_FIELDS:
            values = [rows[p][name] for p in periods]
            if SAMPLE_DTYPE[name].kind == "f":
                values = [math.nan if v is None else v for v in values]
            samples[name] = values
    metadata = dict(start, stop=stop, complete=complete and stop is not None)
    return samples, events, metadata


def read_residuals(path: str | Path) -> np.ndarray | None:
    """The twin's residual records of a run's MCAP file (`RESIDUAL_TOPIC`, `vdlm_hil.twin.RESIDUAL_DTYPE`
    sorted by period), None for a run logged without the twin."""
    from mcap.reader import make_reader

    from vdlm_hil.twin import RESIDUAL_DTYPE

    rows = {}
    with open(path, "rb") as f:
        try:
            for _, _, message in make_reader(f).iter_messages(topics=[RESIDUAL_TOPIC]):
                body = json.loads(message.data)
                rows[body["period"]] = body
        except (McapError, EOFError, ValueError, KeyError, struct.error, ZstdError):
            pass  # a truncated tail: what was read
    if not rows:
        return None
    out = np.zeros(len(rows), RESIDUAL_DTYPE)
    bodies = [rows[p] for p in sorted(rows)]
    for name in RESIDUAL_DTYPE.names:
        values = [b[name] for b in bodies]
        out[name] = [math.nan if v is None else v for v in values] if RESIDUAL_DTYPE[name].kind == "f" else values
    return out
