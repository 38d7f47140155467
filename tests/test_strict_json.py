"""Every JSON the program writes parses with a strict parser (json.loads refusing NaN, Infinity,
-Infinity, as JavaScript's JSON.parse and jq do): summary.json, the MCAP file's run_start and
run_stop metadata and event messages, faults.json; compare.json and the catalog's exports are
parsed strictly in their own tests (tests/test_compare_run.py, tests/test_catalog.py)."""

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from vdlm_hil import strict_json
from vdlm_hil.recording.channels import EVENTS_TOPIC


def strict(text: str):
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))


def test_not_finite_numbers_are_null_and_the_reader_refuses_them():
    doc = {"nan": math.nan, "inf": np.float64(np.inf), "neg": -math.inf, "n": np.int32(3), "a": np.array([1.5, np.nan]),
           "t": (1, 2.5)}
    assert strict(strict_json.dumps(doc)) == {"nan": None, "inf": None, "neg": None, "n": 3, "a": [1.5, None], "t": [1, 2.5]}
    with pytest.raises(ValueError, match="NaN"):
        strict_json.loads('{"x": NaN}')


def test_a_runs_summary_and_mcap_metadata_are_strict(default_run):
    """summary.json and every metadata record and event message of run.mcap (the phase events have no
    value, NaN in memory; the alarms' open limits are ±inf in memory)."""
    summary = strict((default_run / "summary.json").read_text())
    stop = summary["events"][-1]
    assert summary["status"] == "passed" and stop["kind"] == "stop" and stop["value"] == 0.0  # the safe command out
    with open(default_run / "run.mcap", "rb") as f:
        reader = make_reader(f)
        records = list(reader.iter_metadata())
        assert {r.name for r in records} >= {"run_start", "run_stop"}
        for record in records:
            for value in record.metadata.values():
                strict(value)
        events = [strict(m.data) for _s, _c, m in reader.iter_messages(topics=[EVENTS_TOPIC])]
    assert events and any(e["value"] is None for e in events)
    alarms = strict(next(r for r in records if r.name == "run_start").metadata["alarms"])
    assert any(a.get("low") is None for a in alarms)  # -inf in memory: an open lower limit


def test_faults_json_is_strict(tmp_path, capsys):
    """`vdlm-hil faults --only nan:actuator_stroke_m`: the reference row and the NaN-fault row."""
    from vdlm_hil.cli import main

    main(["faults", "--only", "nan:actuator_stroke_m", "--out", str(tmp_path)])
    capsys.readouterr()
    table = strict((tmp_path / "faults.json").read_text())
    assert [row["fault"] for row in table][0] == "none" and len(table) == 2
