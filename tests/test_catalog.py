"""The catalog of runs (`vdlm-hil runs`): runs made from two working folders reach one catalog;
reindex after deleting the database gives the same rows; a criterion's trend over three runs gives
three values. The catalog is a file in tmp_path (VDLM_HIL_CATALOG), never the user's."""

import json

import pytest

from vdlm_hil.cli import main
from vdlm_hil.strict_json import loads
from campaign_texts import HOLD_100, campaign, step

CAMPAIGN = campaign("{name}", step(criteria="hold_within = {hold}\n"), header='operator = "{operator}"\n')


def strict(text: str):
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three runs with `vdlm-hil run` (default --out: ./logs): two from working folder a (one by
    "ann", one failing by "bob"), one from working folder b; one catalog for all."""
    import os

    base = tmp_path_factory.mktemp("catalog-runs")
    catalog = base / "catalog" / "runs.sqlite"
    old_env, old_cwd = os.environ.get("VDLM_HIL_CATALOG"), os.getcwd()
    os.environ["VDLM_HIL_CATALOG"] = str(catalog)
    codes = []
    try:
        for folder, name, operator, hold in (("a", "hold-check", "ann", HOLD_100), ("a", "hold-check", "bob", 1e-6),
                                             ("b", "hold-check", "ann", HOLD_100)):
            work = base / folder
            work.mkdir(exist_ok=True)
            os.chdir(work)
            (work / "c.toml").write_text(CAMPAIGN.format(name=name, operator=operator, hold=hold))
            codes.append(main(["run", "c.toml", "--quiet", "--no-logs"]))
    finally:
        os.chdir(old_cwd)
        os.environ["VDLM_HIL_CATALOG"] = old_env
    assert codes == [0, 1, 0]
    return base, catalog


def cli(catalog, monkeypatch, capsys, *args):
    monkeypatch.setenv("VDLM_HIL_CATALOG", str(catalog))
    capsys.readouterr()
    code = main(["runs", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_runs_from_two_working_folders_are_listed(runs, monkeypatch, capsys):
    base, catalog = runs
    code, out, _ = cli(catalog, monkeypatch, capsys, "--json")
    rows = strict(out)
    assert code == 0 and len(rows) == 3
    parents = sorted({str(p) for p in (base / "a" / "logs", base / "b" / "logs")})
    assert sorted({r["folder"].rsplit("/", 1)[0] for r in rows}) == parents
    assert [r["status"] for r in rows] == ["passed", "failed", "passed"]
    for r in rows:  # each row is its folder's summary
        s = loads((base / r["folder"] / "summary.json").read_text())
        assert (r["run_id"], r["status"], r["operator"]) == (s["run_id"], s["status"], s["operator"])
    code, out, _ = cli(catalog, monkeypatch, capsys)
    assert code == 0 and len(out.splitlines()) == 2 + 3 and str(base / "b" / "logs") in out  # header, rule, 3 runs


def test_filters(runs, monkeypatch, capsys):
    _, catalog = runs
    def ids(*args):
        code, out, _ = cli(catalog, monkeypatch, capsys, *args, "--json")
        assert code == 0
        return [r["operator"] + ":" + r["status"] for r in strict(out)]
    assert ids("--result", "failed") == ["bob:failed"]
    assert ids("--operator", "ann") == ["ann:passed", "ann:passed"]
    assert ids("--campaign", "hold-check", "--result", "passed", "--operator", "bob") == []
    from datetime import date, timedelta
    today = date.today()
    assert len(ids("--since", str(today - timedelta(days=1)))) == 3
    assert ids("--until", str(today - timedelta(days=2))) == []
    code, _, err = cli(catalog, monkeypatch, capsys, "--since", "yesterday")
    assert code == 2 and err.count("\n") == 1 and "--since 'yesterday'" in err


def test_show_a_run(runs, monkeypatch, capsys):
    _, catalog = runs
    _, out, _ = cli(catalog, monkeypatch, capsys, "--result", "failed", "--json")
    failed = strict(out)[0]
    code, out, _ = cli(catalog, monkeypatch, capsys, "show", failed["folder"], "--json")
    shown = strict(out)
    assert code == 0 and shown["run_id"] == failed["run_id"] and shown["criteria"][0]["passed"] == 0
    code, out, _ = cli(catalog, monkeypatch, capsys, "show", failed["folder"])
    assert code == 0 and "FAIL" in out and "report.html" in out
    code, _, err = cli(catalog, monkeypatch, capsys, "show", "no-such-run")
    assert code == 2 and err.count("\n") == 1 and "not in the catalog" in err


def test_reindex_after_deleting_the_database_gives_the_same_rows(runs, monkeypatch, capsys, tmp_path):
    import shutil

    _, catalog = runs
    copy = tmp_path / "runs.sqlite"  # on a copy, so the other tests keep theirs
    shutil.copy(catalog, copy)
    shutil.copy(catalog.with_name("runs.sqlite.roots"), tmp_path / "runs.sqlite.roots")
    _, before, _ = cli(copy, monkeypatch, capsys, "--json")
    _, crit_before, _ = cli(copy, monkeypatch, capsys, "trend", "1", "hold", "--json")
    copy.unlink()
    code, out, _ = cli(copy, monkeypatch, capsys, "reindex")
    assert code == 0 and out.startswith("3 runs indexed from 2 folders")
    _, after, _ = cli(copy, monkeypatch, capsys, "--json")
    _, crit_after, _ = cli(copy, monkeypatch, capsys, "trend", "1", "hold", "--json")
    assert strict(after) == strict(before) and len(strict(after)) == 3
    assert strict(crit_after) == strict(crit_before)


def test_trend_over_three_runs_gives_three_values(runs, monkeypatch, capsys, tmp_path):
    base, catalog = runs
    plot = tmp_path / "trend.png"
    code, out, _ = cli(catalog, monkeypatch, capsys, "trend", "1", "hold", "--json")
    rows = strict(out)
    assert code == 0 and len(rows) == 3
    for r in rows:  # the values are the summaries' own
        s = loads((base / r["folder"] / "summary.json").read_text())
        assert r["measured"] == s["steps"][0]["criteria"][0]["measured"] and r["criterion"] == "hold within ±"
    assert [r["passed"] for r in rows] == [1, 0, 1]
    code, out, _ = cli(catalog, monkeypatch, capsys, "trend", "hold", "hold within ±", "--plot", str(plot))
    assert code == 0 and out.count(" %") >= 6 and plot.stat().st_size > 10_000
    code, _, err = cli(catalog, monkeypatch, capsys, "trend", "1", "settle")
    assert code == 2 and "no run has step '1' with a criterion 'settle'" in err


def test_a_catalog_of_the_first_schema_gains_the_parameter_columns(tmp_path):
    """A catalog written before runs recorded their parameter file (schema 1) opens: its rows stay,
    the new columns are there (empty for the old rows), and it says schema 3."""
    import sqlite3

    from vdlm_hil.catalog.store import Catalog

    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.executescript("""
        CREATE TABLE runs (folder TEXT PRIMARY KEY, run_id TEXT NOT NULL, campaign TEXT, status TEXT,
            exit_code INTEGER, stop_reason TEXT, operator TEXT, rig TEXT, backend TEXT, host TEXT, start_utc TEXT,
            software_version TEXT, software_commit TEXT, software_dirty INTEGER,
            recovered INTEGER NOT NULL DEFAULT 0, steps_passed INTEGER, steps_total INTEGER);
        INSERT INTO runs (folder, run_id, campaign, status) VALUES ('/old/run', 'run', 'default', 'passed');
        PRAGMA user_version = 1;""")
    db.close()
    with Catalog.open(path) as catalog:
        rows = catalog.runs()
        version = catalog.db.execute("PRAGMA user_version").fetchone()[0]
    assert version == 3 and len(rows) == 1
    assert rows[0]["run_id"] == "run" and rows[0]["parameters"] is None and rows[0]["parameters_sha256"] is None
    assert rows[0]["campaign_file"] is None and rows[0]["tags"] == []


ABORTING = campaign("hold-check", step(criteria=f"hold_within = {HOLD_100}\n"), step("later", 0.2),
                    tables='[safe_state]\npolicy = "abort"\n')
"""Two steps; a safe state aborts the run: the cap pressure's fault (below) ends step 1, step 2 is not run."""
CAP_FULL_SCALE = "out_of_range:actuator1_cap_pa@0.15+0.05"


@pytest.fixture(scope="module")
def traced(tmp_path_factory):
    """Runs for tracing, in their own catalog: the campaign of file paper_experiment.toml named
    "paper-experiment" (as the shipped one is); a hold-check run a safe state aborts in step 1 (its
    hold error inside the limit over what ran), then one that passes; a run tagged test."""
    import os

    base = tmp_path_factory.mktemp("traced")
    catalog = base / "runs.sqlite"
    old_env, old_cwd = os.environ.get("VDLM_HIL_CATALOG"), os.getcwd()
    os.environ["VDLM_HIL_CATALOG"] = str(catalog)
    os.chdir(base)
    try:
        (base / "paper_experiment.toml").write_text(CAMPAIGN.format(name="paper-experiment", operator="ann", hold=HOLD_100))
        (base / "aborting.toml").write_text(ABORTING)
        (base / "c.toml").write_text(CAMPAIGN.format(name="hold-check", operator="ann", hold=HOLD_100))
        codes = [main(["run", "paper_experiment.toml", "--quiet", "--no-logs"]),
                 main(["run", "aborting.toml", "--quiet", "--no-logs", "--operator", "bob", "--fault", CAP_FULL_SCALE]),
                 main(["run", "c.toml", "--quiet", "--no-logs"]),
                 main(["run", "c.toml", "--quiet", "--no-logs", "--tag", "test"])]
    finally:
        os.chdir(old_cwd)
        if old_env is None:
            os.environ.pop("VDLM_HIL_CATALOG", None)
        else:
            os.environ["VDLM_HIL_CATALOG"] = old_env
    assert codes == [0, 3, 0, 0]
    return catalog


def test_a_campaign_is_found_by_its_file_name_or_its_name(traced, monkeypatch, capsys):
    for name in ("paper_experiment", "paper-experiment", "paper_experiment.toml"):
        code, out, _ = cli(traced, monkeypatch, capsys, "--campaign", name, "--json")
        rows = strict(out)
        assert code == 0 and [(r["campaign"], r["campaign_file"]) for r in rows] == [("paper-experiment",
                                                                                     "paper_experiment")], name
    code, out, _ = cli(traced, monkeypatch, capsys, "--campaign", "paper")
    assert code == 0 and out.startswith("no runs match")


def test_test_and_fault_matrix_runs_are_left_out_unless_asked(traced, monkeypatch, capsys):
    code, out, _ = cli(traced, monkeypatch, capsys, "--json")
    assert code == 0 and [r["tags"] for r in strict(out)] == [[], [], []]
    code, out, _ = cli(traced, monkeypatch, capsys)
    assert out.splitlines()[-1] == "(1 run tagged test or fault-matrix not shown: --all lists them)"
    code, out, _ = cli(traced, monkeypatch, capsys, "--all", "--json")
    assert [r["tags"] for r in strict(out)] == [[], [], [], ["test"]]
    code, out, _ = cli(traced, monkeypatch, capsys, "--tag", "test", "--json")
    assert [r["tags"] for r in strict(out)] == [["test"]]


def test_show_lists_every_planned_step_and_a_step_ended_early_as_not_judged(traced, monkeypatch, capsys):
    _, out, _ = cli(traced, monkeypatch, capsys, "--result", "aborted", "--json")
    aborted = strict(out)[0]
    code, out, _ = cli(traced, monkeypatch, capsys, "show", aborted["folder"], "--json")
    shown = strict(out)
    assert code == 0 and [(s["step_name"], s["status"]) for s in shown["steps"]] == [("hold", "fail"),
                                                                                       ("later", "not run")]
    row = shown["criteria"][0]
    assert row["passed"] is None and row["measured"] < row["limit_value"]
    assert row["note"] == "not judged (the step ended by a safe state: over_pressure:actuator1_cap_pa)"
    code, out, _ = cli(traced, monkeypatch, capsys, "show", aborted["folder"])
    table = {line.split()[0]: line.split(None, 3) for line in out.splitlines() if line[:1].isdigit()}
    assert code == 0 and "FAIL" not in out.replace("ABORTED", "")
    assert table["1"][1:3] == ["hold", "fail"] and table["1"][3].endswith(row["note"])
    assert table["2"][1:] == ["later", "not", "run  —"]
    assert ("  step 1 (hold): a safe state: over_pressure:actuator1_cap_pa: 22.85 MPa, above its limit of 16.00 MPa"
            in out.splitlines())


def test_trend_is_of_one_campaign_and_a_step_ended_early_is_not_a_failure(traced, monkeypatch, capsys, tmp_path):
    code, out, _ = cli(traced, monkeypatch, capsys, "trend", "1", "hold", "--json")
    rows = strict(out)
    assert code == 0 and [(r["campaign"], r["passed"]) for r in rows] == [("hold-check", None), ("hold-check", 1)]
    code, out, _ = cli(traced, monkeypatch, capsys, "trend", "1", "hold", "--plot", str(tmp_path / "t.png"))
    assert out.splitlines()[0] == ("campaign hold-check, step 1 (hold), hold within ±: 2 runs (the latest run's "
                                   "campaign; --campaign for another: paper-experiment)")
    assert "FAIL" not in out and "not judged (the step ended by a safe state" in out
    code, out, _ = cli(traced, monkeypatch, capsys, "trend", "1", "hold", "--campaign", "paper_experiment", "--json")
    assert [r["campaign"] for r in strict(out)] == ["paper-experiment"]
    code, out, _ = cli(traced, monkeypatch, capsys, "trend", "1", "hold", "--all", "--json")
    assert len(strict(out)) == 3  # and the run tagged test
