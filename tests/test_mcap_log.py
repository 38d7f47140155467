"""The run's MCAP file: standard readers open it, every sample and event comes back exactly, and a
file cut short (a killed process) still gives its complete chunks."""

import json
import math
import struct
import subprocess

import numpy as np
import pytest
from log_streams import synthetic_samples
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from vdlm_hil.recording.channels import EVENTS_TOPIC, GROUPS
from vdlm_hil.recording.mcap_log import RESERVED_START_KEYS, McapSink, RunLogError, exit_status, read_run
from vdlm_hil.recording.recover import rerun_cli
from vdlm_hil.run.samples import SAMPLE_DTYPE, Event

RERUN = rerun_cli()
METADATA = {"run_id": "test-run", "rig": {"speed_rpm": 40.0}, "calibration": {"actuator1_cap": {"scale": 315.6}},
            "campaign": "campaigns/step.toml", "software_version": "0.1.0", "backend": "sim", "bus": "", "host": "ci"}
EVENTS = [Event(0.0, "phase", "step 0: hold 100 %", step=0),
          Event(0.2505, "alarm", "cap pressure above 9 MPa", channel="actuator1_cap_pa", value=9.1e6, action="indicate", step=0),
          Event(0.7, "stop", "completed")]


def write_run(path, n=1000, batch=50, **kwargs):
    sink = McapSink(path, **kwargs)
    sink.open(METADATA)
    for start in range(0, n, batch):
        part = synthetic_samples(min(batch, n - start), start)
        sink.write(part, [e for e in EVENTS if start <= round(e.t_s * 1e3) < start + batch])
    sink.close("completed")
    return synthetic_samples(n)


def test_samples_events_and_metadata_come_back_exactly(tmp_path):
    """Floats round-trip bit for bit (shortest repr), NaN as null, ints and bools as such."""
    path = tmp_path / "run.mcap"
    expected = write_run(path)
    samples, events, meta = read_run(path)
    assert samples.dtype == SAMPLE_DTYPE and len(samples) == len(expected)
    for name in SAMPLE_DTYPE.names:
        assert np.array_equal(samples[name], expected[name], equal_nan=True), name
    assert [(e.kind, e.cause, e.channel, e.value, e.step) for e in events if not math.isnan(e.value)] == \
        [(e.kind, e.cause, e.channel, e.value, e.step) for e in EVENTS if not math.isnan(e.value)]
    assert [e.cause for e in events] == [e.cause for e in EVENTS]
    for key, value in METADATA.items():
        assert meta[key] == value
    assert set(meta) == set(METADATA) | set(RESERVED_START_KEYS) | {"stop", "complete"}
    assert meta["complete"] and meta["stop"]["reason"] == "completed" and meta["stop"]["exit_status"] == "success"
    assert meta["stop"]["run_start"] == meta["uid"] == path.parent.name  # the run id, as rerun's recording id


def test_standard_reader_counts_timestamps_and_schemas(tmp_path):
    """make_reader: one message per sample on every group's channel, log times strictly increasing,
    JSON that strict parsers accept (no NaN), units and sensors in the schemas and channel metadata."""
    path = tmp_path / "run.mcap"
    write_run(path, n=1200)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == {g.topic: 1200 for g in GROUPS} | {EVENTS_TOPIC: len(EVENTS)}
        times: dict[str, list[int]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.log_time)
            json.loads(message.data, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
        for topic, t in times.items():
            assert np.all(np.diff(t) > 0), topic
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert set(metadata) == {"run_start", "run_stop"}
        for channel in summary.channels.values():
            if channel.topic == EVENTS_TOPIC:
                continue
            schema = json.loads(summary.schemas[channel.schema_id].data)
            units = json.loads(channel.metadata["units"])
            assert schema["properties"]["cylinder_pa" if channel.topic == "/motor/cylinder" else "t_s"]["unit"] in ("Pa", "s")
            assert set(units) == set(schema["properties"]) == set(schema["required"])
        for schema in summary.schemas.values():  # the types Foxglove's JSON Schema reader takes
            properties = json.loads(schema.data)["properties"].values()
            assert all(p["type"] in ("number", "integer", "boolean", "string") for p in properties), schema.name
        pressures = json.loads(next(s for s in summary.schemas.values() if s.name == "/actuator/pressures").data)
        assert "PX4201" in pressures["properties"]["actuator1_cap_pa"]["description"]
        assert "[Pa]" in pressures["properties"]["actuator1_cap_pa"]["description"]


def test_rerun_mcap_check_passes(tmp_path):
    path = tmp_path / "run.mcap"
    write_run(path, n=600)
    out = subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "ok" in out.stdout and "/actuator/pressures" in out.stdout


def test_flush_cadence_bounds_the_open_chunk(tmp_path):
    """With chunks closed every 0.5 s of loop time, the file on disk holds all but the open chunk:
    a cut right after the last flush keeps every period up to it."""
    path = tmp_path / "run.mcap"
    sink = McapSink(path, max_chunk_span_s=0.5, flush_interval_s=1e9)
    sink.open(METADATA)
    for start in range(0, 2000, 50):
        sink.write(synthetic_samples(50, start), [])
    on_disk = path.read_bytes()  # as a SIGKILL would leave it: footer never written
    sink.close("completed")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(on_disk)
    samples, _, meta = read_run(cut)
    assert not meta["complete"] and meta["stop"] is None
    assert np.array_equal(samples["period"], np.arange(len(samples)))
    assert 2000 - len(samples) <= 550  # the open chunk spans at most 0.5 s plus one batch


def test_truncated_anywhere_reads_a_prefix(tmp_path):
    """Cut at any byte: NonSeekingReader and read_run give a gapless prefix of the periods."""
    path = tmp_path / "run.mcap"
    write_run(path, n=3000, max_chunk_span_s=0.2)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    previous = -1
    for fraction in (0.05, 0.3, 0.6, 0.999):
        cut.write_bytes(data[:int(len(data) * fraction)])
        samples, events, meta = read_run(cut)
        assert np.array_equal(samples["period"], np.arange(len(samples)))
        assert len(samples) >= previous and meta["run_id"] == "test-run"
        previous = len(samples)
        n = 0
        with open(cut, "rb") as f, pytest.raises((McapError, struct.error)):  # the cut tail
            for _, channel, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += channel.topic == "/timing"
        assert n >= len(samples)
    assert previous > 2500


def test_not_a_run_log_is_one_line(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RunLogError, match="bad.mcap") as err:
        read_run(bad)
    assert "\n" not in str(err.value)


def test_reserved_metadata_key_is_refused(tmp_path):
    sink = McapSink(tmp_path / "run.mcap")
    with pytest.raises(ValueError, match="'uid'"):
        sink.open({"uid": "mine"})


@pytest.mark.parametrize("reason, status", [("completed", "success"), ("aborted: operator", "abort"),
                                            ("SIGTERM", "abort"), ("stopped: SIGINT", "abort"), ("fault: rig heartbeat lost", "fail")])
def test_exit_status(reason, status):
    assert exit_status(reason) == status
