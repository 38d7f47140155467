"""A run's summary files (summary.json, summary.md, report.html) on disk, also when the disk is full.

The three are written together into the run's folder, each whole or not at all (a temporary file
renamed into place). When one of them cannot be written there (disk full, the folder gone), the
run has lost part of its record: the summary says so (a run that had completed stops as "log write
failed: summary.json: …", status aborted, exit code 3), what was written there is removed, and the
three go together into a fallback folder, a fresh private one (`tempfile.mkdtemp`) in the
temporary folder, else the home folder, else the current one; the console names it, and
summary.json's `fallback` says where the run's own folder is. With nowhere to write, the console
says so and the verdict is only on the console.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from vdlm_hil import strict_json
from vdlm_hil.run.stops import LOG_WRITE_FAILED

FILES = ("summary.json", "summary.md", "report.html")


def write_files(folder: Path, summary: dict, records: np.ndarray | None) -> None:
    """The three files into `folder`, each whole (renamed into place) or not at all; OSError names
    the file that could not be written, and none of the three is left behind then."""
    from vdlm_hil.report.html import write_report
    from vdlm_hil.run.summary import summary_markdown

    writers = {"summary.json": lambda path: path.write_text(strict_json.dumps(summary) + "\n", encoding="utf-8"),
               "summary.md": lambda path: path.write_text(summary_markdown(summary), encoding="utf-8"),
               "report.html": lambda path: write_report(path, summary, records)}
    written = []
    try:
        for name in FILES:
            part = folder / f".{name}.part"
            try:
                writers[name](part)
                os.replace(part, folder / name)
            except OSError as exc:
                part.unlink(missing_ok=True)
                raise OSError(exc.errno, f"{name}: {exc.strerror or exc}") from None
            written.append(folder / name)
    except OSError:
        for path in written:
            path.unlink(missing_ok=True)
        raise


def fallback_bases() -> list[Path]:
    """Where a fallback folder may go, in order."""
    return [Path(tempfile.gettempdir()), Path.home(), Path.cwd()]


def save_summary(run_dir: Path, summary: dict, records: np.ndarray | None = None) -> Path | None:
    """Write the summary files (module docstring); the folder that holds them, None if none could."""
    from vdlm_hil.run.summary import EXIT_ABORTED

    try:
        write_files(run_dir, summary, records)
        return run_dir
    except OSError as exc:
        why = exc.strerror or str(exc)
    if summary.get("stop_reason") == "completed":  # the run's record is not whole: not a passed or failed run
        summary.update(status="aborted", exit_code=EXIT_ABORTED, stop_reason=f"{LOG_WRITE_FAILED}: {why}")
    tried = []
    for base in fallback_bases():
        try:
            folder = Path(tempfile.mkdtemp(prefix=f"vdlm-hil-{run_dir.name}-", dir=base))
        except OSError as exc:
            tried.append(f"{base}: {exc.strerror or exc}")
            continue
        summary["fallback"] = {"run_folder": str(run_dir), "folder": str(folder), "why": why}
        try:
            write_files(folder, summary, records)
        except OSError as exc:
            tried.append(f"{folder}: {exc.strerror or exc}")
            folder.rmdir()
            continue
        print(f"vdlm-hil: the run folder {run_dir} cannot take its summary ({why}): {', '.join(FILES)} are in "
              f"{folder}", file=sys.stderr)
        return folder
    summary.pop("fallback", None)
    print(f"vdlm-hil: the run folder {run_dir} cannot take its summary ({why}), nor can a fallback folder "
          f"({'; '.join(tried)}): the summary is lost", file=sys.stderr)
    return None
