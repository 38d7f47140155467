"""Control characters in text from files and operators (a campaign's or a step's name, an
operator's note and abort reason) reach no text output raw: summary.md, report.html, the console
and `vdlm-hil runs` show them as escapes (`vdlm_hil.text.printable`); JSON keeps them exactly."""

import json
import shutil
import tempfile
import threading
import time
import unicodedata
from pathlib import Path

from vdlm_hil.text import html_text, printable

HOSTILE = "\x1b[2J\x1b[31mred\r\nforged | row\u202eevil\x7f"
"""Clear the screen, colour, return and new line (a forged line), a table's bar, a bidi override, DEL."""
TOML = HOSTILE.replace("\x1b", "\\u001b").replace("\r", "\\r").replace("\n", "\\n").replace("\u202e", "\\u202e") \
    .replace("\x7f", "\\u007f")


def raw_controls(text: str) -> list[str]:
    """Characters of `text` a terminal or browser would act on or hide (a newline between lines is fine)."""
    return sorted({repr(c) for c in text if c != "\n" and unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")})


def test_printable_escapes_controls_and_keeps_text():
    assert printable("plain text, µ, Δp 22 MPa") == "plain text, µ, Δp 22 MPa"
    assert printable(HOSTILE) == "\\x1b[2J\\x1b[31mred\\r\\nforged | row\\u202eevil\\x7f"
    assert printable("tab\there\u00a0nbsp") == "tab\\there\u00a0nbsp"  # a no-break space is a space
    assert html_text("<b>\x1b</b>") == "&lt;b&gt;\\x1b&lt;/b&gt;"


CAMPAIGN = f"""
[campaign]
name = "{TOML}"
operator = "{TOML}"
[controller]
kp_per_m = 49.29
ki_per_m_s = 1446.0
[[step]]
name = "{TOML}"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = 120.0
"""


def test_control_characters_are_escaped_in_summary_report_console_and_runs(tmp_path, capsys):
    from vdlm_hil.cli import main
    from vdlm_hil.operator.channel import send
    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.runner import execute

    path = tmp_path / "hostile.toml"
    path.write_text(CAMPAIGN)
    campaign = load_campaign(path)
    assert campaign.name == HOSTILE and campaign.steps[0].name == HOSTILE
    folder = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))
    replies = []

    def operate():  # an operator's note and abort reason with control characters in them
        deadline = time.monotonic() + 120
        while not list(folder.glob("*.sock")) and time.monotonic() < deadline:
            time.sleep(0.05)
        run = next(folder.glob("*.sock")).stem
        replies.append(send(run, "note", f"note {HOSTILE}", folder=folder))
        replies.append(send(run, "abort", f"reason {HOSTILE}", folder=folder))

    helper = threading.Thread(target=operate, daemon=True)
    helper.start()
    try:
        result = execute(campaign, out=tmp_path / "logs", logs=False, socket_folder=folder, progress=True)
    finally:
        helper.join(10)
        shutil.rmtree(folder, ignore_errors=True)
    assert all(r.ok for r in replies), replies
    console = capsys.readouterr().err
    run_dir = result.run_dir
    assert raw_controls(run_dir.name) == []  # the folder's name: letters, digits, - and _
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["campaign"] == HOSTILE  # JSON keeps the text exactly (escaped by JSON's own rules)
    kept = " ".join(HOSTILE.split())  # an operator's text is one line: its whitespace runs are one space
    assert summary["stop_reason"] == f"operator abort: reason {kept}"

    md = (run_dir / "summary.md").read_text()
    html = (run_dir / "report.html").read_text()
    capsys.readouterr()
    assert main(["runs"]) == 0
    runs = capsys.readouterr().out
    said = [line.split("\r")[-1] for line in console.splitlines() if "OPERATOR" in line]  # past the progress bar's \r
    assert len(said) == 2
    for name, text in (("summary.md", md), ("report.html", html), ("console", "\n".join(said)), ("runs", runs)):
        assert raw_controls(text) == [], (name, raw_controls(text))
    assert f"# Run {run_dir.name}: {printable(HOSTILE)} — ABORTED" in md
    assert f"| 1 | {printable(HOSTILE).replace('|', chr(92) + '|')} | fail |" in md  # the bar cannot open a column
    assert printable(f"note: note {kept}") in md and printable(f"operator abort: reason {kept}") in md
    assert html_text(HOSTILE) in html
    assert json.loads(html.split('id="summary-json">')[1].split("</script>")[0])["campaign"] == HOSTILE
    assert printable(f"OPERATOR note: note {kept}") in console
    assert printable(HOSTILE)[:20] in runs
