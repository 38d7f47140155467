"""What a run's end costs beyond the loop: summary.json/.md, report.html and the catalog's row,
for the default campaign (6 s at 1 kHz, five steps) on the sim backend; medians of 5.

Run: python bench/bench_report.py (the catalog goes to a temporary folder, never the user's).
"""

import os
import tempfile
from pathlib import Path

from timing import timed


def main():
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["VDLM_HIL_CATALOG"] = str(Path(tmp) / "runs.sqlite")
        from vdlm_hil.report.html import render
        from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign
        from vdlm_hil.run.runner import execute
        from vdlm_hil.run.summary import write_summary

        result = execute(load_campaign(DEFAULT_CAMPAIGN), out=Path(tmp) / "logs")
        records = result.records
        render_s, _ = timed(lambda: render(result.summary, records), 5)
        all_s, _ = timed(lambda: write_summary(result.run_dir, result.summary, records), 5)
        size = (result.run_dir / "report.html").stat().st_size
    print(f"default campaign: {records.size} samples, report.html {size / 1e3:.0f} kB")
    print(f"report.html render (median of 5):                        {render_s * 1e3:6.0f} ms")
    print(f"summary.json + .md + report.html + catalog (median of 5): {all_s * 1e3:6.0f} ms")


if __name__ == "__main__":
    main()
