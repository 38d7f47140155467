"""report.html and the summary of every kind of run: passed (the default campaign), failed (a hold
limit no rig meets), aborted (an abort alarm), and recovered (`vdlm-hil recover` on a copy of the
default run cut to 45 % of its files, as a kill leaves them). Each report is one self-contained
file (no script, style, image or link from elsewhere), and the numbers it shows are summary.json's."""

import getpass
import json
import os
import shutil
from html.parser import HTMLParser

import numpy as np
import pytest

from vdlm_hil.run.campaign import load_campaign
from vdlm_hil.run.runner import execute
from vdlm_hil.run.summary import fmt
from vdlm_hil.strict_json import loads
from campaign_texts import HOLD_100, campaign, step as campaign_step

SHORT = campaign("short", campaign_step(criteria="hold_within = {hold}\n"), campaign_step("later", 0.2),
                 header='operator = "a. tester"\nrig = "simulated prototype"\n', tables="{safety}\n")
ABORT = '[[safety.alarm]]\nname = "always"\nsignal = "shaft_angle_rad"\nhigh = -1e9\naction = "abort"\n'


class Page(HTMLParser):
    """Every tag with its attributes, the cells that carry a summary value, the embedded summary."""

    def __init__(self, text):
        super().__init__()
        self.tags, self.cells, self.embedded, self._json = [], {}, None, False
        self._cell = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if "data-key" in a:
            self._cell = a["data-key"]
            self.cells[self._cell] = {"value": a.get("data-value"), "text": ""}
        self._json = tag == "script" and a.get("type") == "application/json"

    def handle_endtag(self, tag):
        if tag == "td":
            self._cell = None

    def handle_data(self, data):
        if self._json:
            self.embedded = data
            self._json = False
        elif self._cell:
            self.cells[self._cell]["text"] += data


def campaign(tmp_path, hold=HOLD_100, safety=""):
    path = tmp_path / "short.toml"
    path.write_text(SHORT.format(hold=hold, safety=safety))
    return load_campaign(path)


def check_report(run_dir) -> tuple[dict, Page, str]:
    """The report is self-contained and shows summary.json's numbers; (summary, page, text)."""
    summary = loads((run_dir / "summary.json").read_text())
    text = (run_dir / "report.html").read_text(encoding="utf-8")
    page = Page(text)
    for tag, attrs in page.tags:  # nothing fetched from elsewhere: no src, no stylesheet link, no external href
        assert tag not in ("link", "img", "iframe", "object", "embed"), tag
        assert "src" not in attrs, (tag, attrs)
        assert attrs.get("href", "#").startswith("#"), (tag, attrs)
    assert "url(" not in text and "@import" not in text
    assert loads(page.embedded.replace("<\\/", "</")) == summary
    for k, step in enumerate(summary["steps"]):
        for j, row in enumerate(step.get("criteria", [])):
            for field in ("measured", "limit"):
                cell = page.cells[f"steps.{k}.criteria.{j}.{field}"]
                assert loads(cell["value"]) == row[field]
                assert cell["text"] == fmt(row[field], row["unit"])
            shown = page.cells[f"steps.{k}.criteria.{j}.passed"]["text"]
            if row["passed"] is None:  # a step that did not run to its end: never "fail" beside its value
                assert shown == row["note"] and shown.startswith("not judged (the step ended by ")
            else:
                assert shown == ("pass" if row["passed"] else "fail")
    assert summary["status"].upper() in text
    return summary, page, text


def test_passing_run_report(default_run):
    summary, page, text = check_report(default_run)
    from vdlm_hil.operator.prerun import in_ci

    who = "ci" if in_ci() else getpass.getuser()  # the default campaign names nobody: CI, else the login
    assert summary["status"] == "passed" and summary["operator"] == who and summary["operator_from"]
    assert summary["start_time_local"] and summary["software"]["version"]
    assert summary["calibration"]["cylinder_pa"] in text  # the certificates, from the run's metadata
    assert text.count("<svg") == 3 * 5 + 1  # three plots per step and the timeline
    md = (default_run / "summary.md").read_text()
    assert f"operator: {who} (" in md and summary["start_time_local"] in md and "commit" in md


def test_failing_run_report_says_what_failed(tmp_path):
    result = execute(campaign(tmp_path, hold=1e-6), out=tmp_path)
    summary, _page, text = check_report(result.run_dir)
    row = summary["steps"][0]["criteria"][0]
    assert summary["status"] == "failed" and not row["passed"]
    assert (f"Step 1 (hold): hold within ± {fmt(1e-6, 'fraction')} was missed: measured "
            f"{fmt(row['measured'], 'fraction')}.") in text
    assert "operator</th><td>a. tester" in text
    assert "FAILED: step 1 (hold) missed hold within ±" in text  # the banner: the criterion it missed


def test_aborted_run_report_says_why_and_what_was_not_run(tmp_path):
    result = execute(campaign(tmp_path, safety=ABORT), out=tmp_path)
    summary, _page, text = check_report(result.run_dir)
    assert summary["status"] == "aborted"
    assert summary["stop_reason"] == "aborted: always: 0 above -1e+09"  # summary.json keeps the cause as it was
    # the page in the signal's unit (shaft_angle_rad: degrees), the console's words
    assert "The run stopped early: aborted: always: 0.0 °, above its limit of -57295779513.1 °." in text
    assert "Not run: step 2 (later)." in text


def test_a_step_ended_by_a_safe_state_is_not_judged_on_its_criteria(tmp_path):
    """The issue's case: a cap pressure reads full scale for 50 ms in step 1, a safe state ends the
    step; its hold error (inside the limit over what ran) is "not judged (the step ended by a safe
    state: …)" in summary.json, summary.md and report.html, never FAIL; the banner names the safe
    state, not missed criteria; the closing block names report.html and summary.md."""
    from drivers.faults import parse_fault
    from vdlm_hil.operator.console import closing_block

    result = execute(campaign(tmp_path), out=tmp_path, faults=[parse_fault("out_of_range:actuator1_cap_pa@0.15+0.05")])
    summary, _page, text = check_report(result.run_dir)
    step = summary["steps"][0]
    row = step["criteria"][0]
    assert summary["status"] == "failed" and step["status"] == "fail" and step["outcome"].startswith("safe state: ")
    assert row["measured"] < row["limit"] and row["passed"] is None and row["result"] == "not judged"
    assert row["note"] == "not judged (the step ended by a safe state: over_pressure:actuator1_cap_pa)"
    cause = "a safe state: over_pressure:actuator1_cap_pa: 22.85 MPa, above its limit of 16.00 MPa"
    assert step["ended_by"] == cause
    banner = f"FAILED: step 1 (hold) ended by {cause}"
    assert banner in text and "missed" not in text and "FAIL<" not in text
    md = (result.run_dir / "summary.md").read_text()
    assert f"**{banner}**" in md and f"| {row['note']} |" in md and "**fail**" not in md
    block = closing_block(summary, result.run_dir, result.summary_folder)
    assert block[0] == banner
    assert f"report:  {result.run_dir / 'report.html'}" in block and f"summary: {result.run_dir / 'summary.md'}" in block
    assert block[-2:] == [f"compare with the model: vdlm-hil compare {result.run_dir}", f"run folder: {result.run_dir}"]


def test_aborted_run_without_logs_still_gets_its_report(tmp_path):
    result = execute(campaign(tmp_path, safety=ABORT), out=tmp_path, logs=False)
    summary, _page, text = check_report(result.run_dir)
    assert summary["calibration"] is None and "Not recorded" in text


def _start_metadata(mcap_path):
    """The run_start metadata record, read with the mcap library itself."""
    from mcap.reader import make_reader

    with open(mcap_path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == "run_start":
                return {k: json.loads(v) for k, v in record.metadata.items()}
    raise AssertionError("no run_start metadata")


@pytest.fixture(scope="module")
def recovered(default_run, tmp_path_factory):
    """A copy of the default run's files cut to 45 % (a killed run), then `vdlm-hil recover`."""
    from vdlm_hil.cli import main

    cut = tmp_path_factory.mktemp("cut") / default_run.name
    cut.mkdir()
    for name in ("run.mcap", "run.rrd"):
        shutil.copy(default_run / name, cut / name)
        os.truncate(cut / name, int(0.45 * (cut / name).stat().st_size))
    assert main(["recover", str(cut)]) == 0
    return cut


def test_recover_writes_the_summary_and_report_of_what_was_completed(recovered, capsys):
    """The steps the cut file holds whole are judged (they pass, as in the run), the step the cut fell
    in fails as stopped, the rest are not run; the files are counted against the planned 6000 periods.
    Where the cut falls varies with the machine's load (the chunks close on wall time)."""
    summary, _page, text = check_report(recovered)
    kept = summary["recovered"]["periods"]
    assert summary["status"] == "aborted" and 1500 < kept < 6000
    assert summary["recovered"]["planned_periods"] == 6000
    ends = [1500, 2500, 3500, 4500, 6000]  # the default campaign's steps end at these periods
    expected = ["pass" if end <= kept else "fail" if end - n < kept else "not run"
                for end, n in zip(ends, [1500, 1000, 1000, 1000, 1500])]
    assert [s["status"] for s in summary["steps"]] == expected
    # the commit the run recorded in its start document, not the tree's at recovery
    recorded = _start_metadata(recovered / "run.mcap")
    assert summary["software"]["commit"] == recorded["software_commit"]
    assert summary["software"]["dirty"] == recorded["software_dirty"]
    assert "RECOVERED" in text


def test_recover_counts_against_the_plan_and_says_incomplete(recovered, tmp_path, capsys):
    """Recovering again: run.mcap is whole now (it holds what was kept, 45 % of the plan: "closed but
    incomplete"), run.rrd verifies as a file but is incomplete, each with its count of the 6000."""
    from vdlm_hil.recording.recover import recover_run

    lines = recover_run(recovered).lines
    assert "closed but incomplete: holds" in lines[0] and "of 6000 planned periods" in lines[0]
    assert "verifies as a file, but incomplete: holds" in lines[1] and "of 6000 planned periods" in lines[1]
    assert not any("verifies, complete" in line for line in lines)


def test_recover_of_a_corrupt_mcap_is_one_line(default_run, tmp_path, capsys):
    """Bytes inverted inside a compressed chunk of a closed file (damage, not a cut): one line, exit
    0, the file left as it is; a start that cannot be read is one line too."""
    from vdlm_hil.cli import main

    from mcap.reader import make_reader

    with open(default_run / "run.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk = chunks[len(chunks) // 2]  # the middle chunk: invert 64 bytes in the middle of its compressed data
    middle = chunk.chunk_start_offset + chunk.chunk_length - chunk.compressed_size // 2
    data = bytearray((default_run / "run.mcap").read_bytes())
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "run.mcap").write_bytes(bytes(data))
    assert main(["recover", str(damaged)]) == 0
    out = capsys.readouterr()
    assert out.out.count("\n") == 1 and "damaged, not cut" in out.out and "Traceback" not in out.err
    assert (damaged / "run.mcap").read_bytes() == bytes(data)
    data[16:4000] = bytes(b ^ 0xFF for b in data[16:4000])
    (damaged / "run.mcap").write_bytes(bytes(data))
    assert main(["recover", str(damaged)]) == 0
    out = capsys.readouterr()
    assert out.out.count("\n") == 1 and "cannot read" in out.out and "Traceback" not in out.err


def test_recover_names_a_safe_state_long_before_the_cut_and_the_pacing(tmp_path):
    """A safe state ends step 1 (policy continue), the run goes on and is cut in step 2: recover
    says step 1 ended by that safe state (not "the run did not close"), step 2 by the cut; the
    run's tags stay (a recovered test run stays out of the listing); a run whose start document
    says real-time pacing is never called "simulated pacing"."""
    from drivers.faults import parse_fault
    from vdlm_hil.recording.mcap_log import read_run
    from vdlm_hil.recording.recover import recover_run, recovered_summary
    from vdlm_hil.run.summary import summary_markdown

    path = tmp_path / "long.toml"
    path.write_text(SHORT.format(hold=HOLD_100, safety="").replace("duration_s = 0.2", "duration_s = 2.0"))
    result = execute(load_campaign(path), out=tmp_path, faults=[parse_fault("out_of_range:actuator1_cap_pa@0.15+0.05")],
                     tags=["test"])
    assert [s["status"] for s in result.summary["steps"]] == ["fail", "pass"]
    cut = tmp_path / "cut" / result.run_dir.name
    cut.mkdir(parents=True)
    shutil.copy(result.run_dir / "run.mcap", cut / "run.mcap")
    os.truncate(cut / "run.mcap", int(0.75 * (cut / "run.mcap").stat().st_size))  # in step 2 (2 of 2.9 s)
    recover_run(cut)
    summary = loads((cut / "summary.json").read_text())
    first, second = summary["steps"]
    assert first["outcome"] == result.summary["steps"][0]["outcome"] and first["outcome"].startswith("safe state: ")
    assert first["criteria"][0]["result"] == "not judged"
    assert second["outcome"] == "stopped: the run did not close (recovered)"
    assert summary["tags"] == ["test"] and summary["operator_from"] == result.summary["operator_from"]  # kept
    samples, events, meta = read_run(cut / "run.mcap")
    assert meta["pacing"] == "simulated" and "real time: simulated pacing" in summary_markdown(summary)
    paced = recovered_summary(cut, samples, events, meta | {"pacing": "realtime", "realtime": None})
    line = next(li for li in summary_markdown(paced).splitlines() if li.startswith("- real time"))
    assert line == "- real time: paced in real time; what scheduling was granted is not recorded"


def test_a_recovery_inside_a_step_is_a_gap_in_its_plots(tmp_path):
    """Policy retry: a safe state at 0.15 s, the recovery (its periods carry step −1), step 1 again.
    Step 1's plots break there: each trace is two lines, not one joined across the 1.2 s the step's
    clock stood still, and the gap is shaded and named."""
    import re

    from drivers.faults import parse_fault

    path = tmp_path / "retry.toml"
    path.write_text(SHORT.format(hold=HOLD_100, safety='[safe_state]\npolicy = "retry"\n'))
    result = execute(load_campaign(path), out=tmp_path, faults=[parse_fault("out_of_range:actuator1_cap_pa@0.15+0.05")])
    steps = result.records["step"]
    own = np.flatnonzero(steps == 0)
    assert np.any(np.diff(own) > 1)  # step 1's records with the recovery's between them
    check_report(result.run_dir)
    text = (result.run_dir / "report.html").read_text(encoding="utf-8")
    step1 = text[text.index('id="step-1"'):text.index('id="step-2"')]
    plots = step1.split("<svg")[1:]
    assert len(plots) == 3
    for plot, traces in zip(plots, (2, 5, 1)):  # displacement and setpoint; five pressures; the force
        assert plot.count("<polyline") == 2 * traces
        assert len(re.findall(r"<title>[\d.]+ … [\d.]+ s: outside the step", plot)) == 1
