"""The catalog of runs: one SQLite database per user (stdlib sqlite3) listing every run folder
this user's runs left, from whichever working folder they were started.

Where: the file `VDLM_HIL_CATALOG` names if set, else `runs.sqlite` in the user's data folder
($XDG_DATA_HOME/vdlm-hil, ~/.local/share/vdlm-hil on Linux; ~/Library/Application Support/vdlm-hil
on macOS; %LOCALAPPDATA%\\vdlm-hil on Windows). Beside it, `<name>.roots` lists the folders that hold
run folders (one absolute path a line), so that `reindex` finds them again after the database is
deleted.

The folders stay the source of truth: a row is what the run folder's summary.json says, written
when the run ends (`vdlm_hil.run.summary.write_summary`) or is recovered; `reindex` rebuilds every
row from the folders and forgets the runs whose folder is gone. A run is named by its folder's
name (its run id, `<UTC time>-<campaign>`); two folders of the same name in two places are two
rows, told apart by their path.

A campaign is found by its `[campaign] name` or by its file's name (`paper_experiment` finds the
runs of paper_experiment.toml, named "paper-experiment"). Runs tagged with one of `HIDDEN_TAGS`
(`vdlm-hil faults` tags its runs "fault-matrix"; `vdlm-hil run --tag test`) are left out of the
listing and the trends unless asked for (`--all`, `--tag`): they are not the rig's record. A
criterion of a step that did not run to its end is stored as neither passed nor failed (`passed`
NULL, its `note` "not judged (the step ended by …)"); each planned step has its row in `steps`,
the steps that did not run too.
"""

from __future__ import annotations

import os
import sqlite3
import sys
from datetime import datetime, timezone
from pathlib import Path

from vdlm_hil import strict_json

ENV = "VDLM_HIL_CATALOG"
SCHEMA_VERSION = 3
ADDED_COLUMNS = {"runs": ("parameters TEXT", "parameters_sha256 TEXT", "campaign_file TEXT", "tags TEXT"),
                 "criteria": ("note TEXT",)}
"""Columns added since schema 1, which an older catalog gains when it is opened (2: the parameter
file each run used; 3: the campaign's file name, the tags, a criterion's note; the steps table is
new in 3: a run indexed before it shows its steps from its criteria until `runs reindex`)."""
HIDDEN_TAGS = ("test", "fault-matrix")
"""Tags of runs that `vdlm-hil runs` and `runs trend` leave out unless asked for."""
SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    folder TEXT PRIMARY KEY,          -- absolute path of the run folder
    run_id TEXT NOT NULL,
    campaign TEXT, status TEXT, exit_code INTEGER, stop_reason TEXT,
    operator TEXT, rig TEXT, backend TEXT, host TEXT,
    start_utc TEXT,                   -- ISO 8601, UTC, microseconds: sorts as text
    software_version TEXT, software_commit TEXT, software_dirty INTEGER,
    recovered INTEGER NOT NULL DEFAULT 0,
    steps_passed INTEGER, steps_total INTEGER,
    parameters TEXT, parameters_sha256 TEXT, -- the motor's parameter file and the SHA-256 of its bytes
    campaign_file TEXT,               -- the campaign file's name without .toml
    tags TEXT                         -- comma-separated, sorted
);
CREATE INDEX IF NOT EXISTS runs_by_start ON runs (start_utc);
CREATE TABLE IF NOT EXISTS criteria (
    folder TEXT NOT NULL REFERENCES runs (folder) ON DELETE CASCADE,
    step_index INTEGER NOT NULL, step_name TEXT NOT NULL, step_status TEXT,
    criterion TEXT NOT NULL, measured REAL, limit_value REAL, unit TEXT,
    passed INTEGER,                   -- 1, 0, NULL: not judged (the step did not run to its end)
    note TEXT
);
CREATE INDEX IF NOT EXISTS criteria_by_run ON criteria (folder);
CREATE TABLE IF NOT EXISTS steps (
    folder TEXT NOT NULL REFERENCES runs (folder) ON DELETE CASCADE,
    step_index INTEGER NOT NULL, step_name TEXT NOT NULL, status TEXT,
    cause TEXT                        -- how it ended or what failed it; why it was not run
);
CREATE INDEX IF NOT EXISTS steps_by_run ON steps (folder);
"""
COLUMNS = ("folder", "run_id", "campaign", "status", "exit_code", "stop_reason", "operator", "rig", "backend", "host",
           "start_utc", "software_version", "software_commit", "software_dirty", "recovered", "steps_passed",
           "steps_total", "parameters", "parameters_sha256", "campaign_file", "tags")


class CatalogError(ValueError):
    """A catalog that cannot be used, or a run it does not know: one line."""


def default_path() -> Path:
    """The catalog's file (see the module docstring)."""
    given = os.environ.get(ENV)
    if given:
        return Path(given).expanduser()
    home = Path.home()
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA") or home / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = home / "Library" / "Application Support"
    else:
        base = Path(os.environ.get("XDG_DATA_HOME") or home / ".local" / "share")
    return base / "vdlm-hil" / "runs.sqlite"


def _utc(text: str | None) -> str | None:
    if not text:
        return None
    try:
        when = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return when.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def local_time(start_utc: str | None) -> str:
    """A catalog time as local date and time, for people."""
    if not start_utc:
        return "—"
    return datetime.fromisoformat(start_utc.replace("Z", "+00:00")).astimezone().strftime("%Y-%m-%d %H:%M:%S")


def read_summary(folder: Path) -> dict:
    """A run folder's summary.json (strict JSON); CatalogError naming the file if it is not one."""
    path = folder / "summary.json"
    try:
        return strict_json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CatalogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise CatalogError(f"{path}: not a run summary: {exc}") from None


class Catalog:
    """The database (see the module docstring); use as a context manager."""

    def __init__(self, path: Path, connection: sqlite3.Connection):
        self.path = path
        self.db = connection

    @classmethod
    def open(cls, path: str | Path | None = None) -> "Catalog":
        path = Path(path) if path is not None else default_path()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(path, timeout=10.0)
            db.execute("PRAGMA foreign_keys = ON")
            version = db.execute("PRAGMA user_version").fetchone()[0]
            if not 0 <= version <= SCHEMA_VERSION:
                raise CatalogError(f"{path}: catalog schema {version}, this software knows {SCHEMA_VERSION}: "
                                   f"move it away and run `vdlm-hil runs reindex`")
            if 0 < version < SCHEMA_VERSION:
                db.execute("BEGIN IMMEDIATE")  # one process migrates; another waits, then finds it done
                for table, columns in ADDED_COLUMNS.items():
                    have = {r[1] for r in db.execute(f"PRAGMA table_info({table})")}
                    for column in columns:
                        if have and column.split()[0] not in have:  # a table not there yet is created below
                            db.execute(f"ALTER TABLE {table} ADD COLUMN {column}")
                db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                db.commit()
            db.executescript(SCHEMA)
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except sqlite3.DatabaseError as exc:
            raise CatalogError(f"{path}: not a usable catalog: {exc}") from None
        return cls(path, db)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.db.close()

    # ------------------------------------------------------------------ roots
    @property
    def roots_path(self) -> Path:
        return self.path.with_name(self.path.name + ".roots")

    def roots(self) -> list[Path]:
        """The folders that hold run folders, as recorded beside the database."""
        try:
            lines = self.roots_path.read_text(encoding="utf-8").splitlines()
        except FileNotFoundError:
            return []
        return [Path(line) for line in dict.fromkeys(line.strip() for line in lines) if line]

    def _remember_root(self, root: Path) -> None:
        if root not in self.roots():
            with open(self.roots_path, "a", encoding="utf-8") as f:
                f.write(f"{root}\n")

    # ------------------------------------------------------------------ writing
    def add_run(self, folder: str | Path) -> str:
        """Insert or replace the row of a run folder from its summary.json; its run id."""
        from vdlm_hil.run.summary import criterion_result, criterion_verdict

        folder = Path(folder).resolve()
        s = read_summary(folder)
        soft = s.get("software") or {}
        steps = s.get("steps") or []
        row = {
            "folder": str(folder), "run_id": s.get("run_id") or folder.name, "campaign": s.get("campaign"),
            "status": s.get("status"), "exit_code": s.get("exit_code"), "stop_reason": s.get("stop_reason"),
            "operator": s.get("operator"), "rig": s.get("rig"), "backend": s.get("backend"), "host": s.get("host"),
            "start_utc": _utc(s.get("start_time_utc")), "software_version": soft.get("version"),
            "software_commit": soft.get("commit"),
            "software_dirty": None if soft.get("dirty") is None else int(bool(soft.get("dirty"))),
            "recovered": int(bool(s.get("recovered"))),
            "steps_passed": sum(1 for st in steps if st.get("status") == "pass"), "steps_total": len(steps),
            "parameters": s.get("parameters"), "parameters_sha256": s.get("parameters_sha256"),
            "campaign_file": Path(s["campaign_file"]).stem if s.get("campaign_file") else None,
            "tags": ",".join(sorted(str(t) for t in s.get("tags") or [])) or None,
        }
        passed = {"pass": 1, "fail": 0}
        with self.db:
            self.db.execute("DELETE FROM runs WHERE folder = ?", (row["folder"],))
            self.db.execute(f"INSERT INTO runs ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})",
                            [row[c] for c in COLUMNS])
            self.db.executemany(
                "INSERT INTO criteria VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [(row["folder"], st.get("index"), st.get("name"), st.get("status"), c["criterion"], c.get("measured"),
                  c.get("limit"), c.get("unit"), passed.get(criterion_result(c, st)),
                  None if criterion_result(c, st) in passed else criterion_verdict(c, st))
                 for st in steps for c in st.get("criteria") or []])
            self.db.executemany(
                "INSERT INTO steps VALUES (?, ?, ?, ?, ?)",
                [(row["folder"], st.get("index"), st.get("name") or "", st.get("status"),
                  st.get("ended_by") or st.get("failed_by") or st.get("note")) for st in steps])
        self._remember_root(folder.parent)
        return row["run_id"]

    def reindex(self, extra_roots: list[Path] = ()) -> tuple[int, list[str]]:
        """Rebuild every row from the run folders under the known roots (and `extra_roots`): the
        number of runs indexed and one line per folder that could not be read."""
        roots = list(dict.fromkeys([*self.roots(), *(Path(r).resolve() for r in extra_roots)]))
        with self.db:
            self.db.execute("DELETE FROM criteria")
            self.db.execute("DELETE FROM steps")
            self.db.execute("DELETE FROM runs")
        count, problems = 0, []
        for root in roots:
            if not root.is_dir():
                problems.append(f"{root}: gone; its runs are no longer listed")
                continue
            self._remember_root(root)
            for folder in sorted(p for p in root.iterdir() if (p / "summary.json").is_file()):
                try:
                    self.add_run(folder)
                    count += 1
                except CatalogError as exc:
                    problems.append(str(exc))
        return count, problems

    # ------------------------------------------------------------------ reading
    def runs(self, campaign: str | None = None, result: str | None = None, operator: str | None = None,
             since_utc: str | None = None, until_utc: str | None = None, tag: str | None = None,
             hidden: bool = True) -> list[dict]:
        """Rows, oldest first, filtered by campaign (its name or its file's), result (status),
        operator, start time and tag; `hidden`: also the runs tagged with one of `HIDDEN_TAGS`
        (a `tag` asked for is always shown). Each row's "tags" is a list."""
        where, args = [], []
        for column, value in (("status", result), ("operator", operator)):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        if campaign is not None:
            where.append("(campaign = ? OR campaign_file = ?)")
            args += [campaign, Path(campaign).stem if campaign.endswith(".toml") else campaign]
        if since_utc:
            where.append("start_utc >= ?")
            args.append(since_utc)
        if until_utc:
            where.append("start_utc < ?")
            args.append(until_utc)
        sql = f"SELECT {', '.join(COLUMNS)} FROM runs" + (f" WHERE {' AND '.join(where)}" if where else "")
        rows = [dict(zip(COLUMNS, r)) for r in self.db.execute(sql + " ORDER BY start_utc, folder", args)]
        for r in rows:
            r["tags"] = r["tags"].split(",") if r["tags"] else []
        return [r for r in rows if (tag is None or tag in r["tags"]) and (hidden or tag or not is_hidden(r))]

    def find(self, name: str) -> dict:
        """The run named by its run id, a unique prefix of it, or its folder's path."""
        path = Path(name).expanduser()
        if path.is_dir():
            rows = [r for r in self.runs() if r["folder"] == str(path.resolve())]
        else:
            rows = [r for r in self.runs() if r["run_id"] == name] or [r for r in self.runs() if r["run_id"].startswith(name)]
        if not rows:
            raise CatalogError(f"run {name!r}: not in the catalog {self.path} (`vdlm-hil runs` lists them; "
                               f"`vdlm-hil runs reindex` rebuilds it from the folders)")
        if len(rows) > 1:
            raise CatalogError(f"run {name!r}: {len(rows)} runs match ({', '.join(r['folder'] for r in rows[:4])}): "
                               f"give the folder's path")
        return rows[0]

    def criteria(self, folder: str) -> list[dict]:
        cols = ("step_index", "step_name", "step_status", "criterion", "measured", "limit_value", "unit", "passed",
                "note")
        return [dict(zip(cols, r)) for r in self.db.execute(
            f"SELECT {', '.join(cols)} FROM criteria WHERE folder = ? ORDER BY rowid", (folder,))]

    def steps(self, folder: str) -> list[dict]:
        """Every planned step of a run, in order (empty for a run indexed before schema 3)."""
        cols = ("step_index", "step_name", "status", "cause")
        return [dict(zip(cols, r)) for r in self.db.execute(
            f"SELECT {', '.join(cols)} FROM steps WHERE folder = ? ORDER BY step_index, rowid", (folder,))]

    def trend(self, step: str, criterion: str, campaign: str | None = None, hidden: bool = False) -> list[dict]:
        """One criterion of one step across the runs of one campaign (found as in `runs`), oldest
        first: step by its number (1, 2, …) or name, criterion by its name or the start of it
        ("hold" for "hold within ±"); `hidden` as in `runs`. Without a campaign: that of the
        latest run that has the criterion (a trend across campaigns compares unlike steps)."""
        by_index = step.isdigit()
        known = {r["folder"]: r for r in self.runs(campaign, hidden=hidden)}
        sql = ("SELECT c.folder, c.step_index, c.step_name, c.criterion, c.measured, c.limit_value, c.unit, c.passed, "
               "c.note FROM criteria c JOIN runs r ON r.folder = c.folder WHERE "
               + ("c.step_index = ?" if by_index else "c.step_name = ?") + " AND (c.criterion = ? OR c.criterion LIKE ?)"
               + " ORDER BY r.start_utc, r.folder")
        args = [int(step) if by_index else step, criterion, criterion.replace("%", "") + "%"]
        cols = ("folder", "step_index", "step_name", "criterion", "measured", "limit_value", "unit", "passed", "note")
        rows = [dict(zip(cols, r)) for r in self.db.execute(sql, args) if r[0] in known]
        rows = [{k: known[r["folder"]][k] for k in ("run_id", "start_utc", "campaign")} | r for r in rows]
        if campaign is None and rows:
            latest = rows[-1]["campaign"]
            rows = [r for r in rows if r["campaign"] == latest]
        return rows

    def campaigns(self) -> list[str]:
        """The campaigns' names the catalog knows, sorted."""
        return [r[0] for r in self.db.execute("SELECT DISTINCT campaign FROM runs WHERE campaign IS NOT NULL "
                                              "ORDER BY campaign")]


def is_hidden(row: dict) -> bool:
    """Whether a run (a catalog row, its tags a list) is one the listing leaves out by default."""
    return any(t in HIDDEN_TAGS for t in row["tags"])
