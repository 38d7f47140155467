"""`vdlm-hil runs`: the catalog of runs (`vdlm_hil.catalog.store`).

    vdlm-hil runs [--campaign C] [--result passed|failed|aborted] [--operator O] [--since DATE] [--until DATE]
                  [--tag T] [--all] [--json]
    vdlm-hil runs show RUN [--json]          RUN: its id (the folder's name), a unique start of it, or its folder
    vdlm-hil runs reindex [FOLDER ...]       rebuild from the run folders (the known ones, and these)
    vdlm-hil runs trend STEP CRITERION [--campaign C] [--all] [--plot PNG] [--json]

Dates are local calendar days (YYYY-MM-DD): --since includes its day, --until too. A campaign is
its `[campaign] name` or its file's name. Runs tagged test or fault-matrix are left out unless
--all or --tag names them. A trend is of one campaign: --campaign, else the latest run's. --json
prints strict JSON (null for a missing number) for scripts.
"""

from __future__ import annotations

import sys
from datetime import date, datetime, time, timedelta, timezone
from pathlib import Path

from vdlm_hil import strict_json
from vdlm_hil.catalog.store import HIDDEN_TAGS, Catalog, CatalogError, default_path, is_hidden, local_time
from vdlm_hil.run.summary import fmt
from vdlm_hil.text import printable


def add_parser(sub) -> None:
    """Register `vdlm-hil runs`."""
    p = sub.add_parser("runs", help="the catalog of runs: list and filter, show one, reindex, a criterion's trend")
    p.add_argument("--campaign", help="only runs of this campaign (its [campaign] name or its file's name)")
    p.add_argument("--result", choices=("passed", "failed", "aborted"), help="only runs with this result")
    p.add_argument("--operator", help="only runs by this operator")
    p.add_argument("--since", help="only runs started on or after this local day (YYYY-MM-DD)")
    p.add_argument("--until", help="only runs started on or before this local day (YYYY-MM-DD)")
    p.add_argument("--tag", help="only runs with this tag (shown even if it is one of " + ", ".join(HIDDEN_TAGS) + ")")
    p.add_argument("--all", action="store_true", help="also the runs tagged " + " or ".join(HIDDEN_TAGS))
    p.add_argument("--json", action="store_true", help="strict JSON instead of a table")
    p.add_argument("--catalog", type=Path, help=f"the catalog's file (default: ${'{'}VDLM_HIL_CATALOG{'}'} or {default_path()})")
    p.set_defaults(func=_list)
    actions = p.add_subparsers(dest="action")
    show = actions.add_parser("show", help="one run: its header and every criterion")
    show.add_argument("run", help="run id (folder name), a unique start of it, or the run folder")
    show.add_argument("--json", action="store_true", help="strict JSON")
    show.set_defaults(func=_show)
    again = actions.add_parser("reindex", help="rebuild the catalog from the run folders")
    again.add_argument("folders", nargs="*", type=Path, help="more folders that hold run folders (e.g. ./logs)")
    again.set_defaults(func=_reindex)
    trend = actions.add_parser("trend", help="a criterion's measured value across runs: a table and a plot")
    trend.add_argument("step", help="step number (1, 2, ...) or name")
    trend.add_argument("criterion", help="criterion name or its start, e.g. 'hold' for 'hold within ±'")
    trend.add_argument("--campaign", dest="trend_campaign",
                       help="the runs of this campaign (default: the campaign of the latest run with the criterion)")
    trend.add_argument("--all", dest="trend_all", action="store_true", help="also the runs tagged " + " or ".join(HIDDEN_TAGS))
    trend.add_argument("--plot", type=Path, default=Path("trend.png"), help="the plot's file (default: ./trend.png)")
    trend.add_argument("--json", action="store_true", help="strict JSON instead of a table")
    trend.set_defaults(func=_trend)


def _day(text: str | None, option: str, end: bool = False) -> str | None:
    """A local calendar day as the UTC time of its start (of the next day's start for --until)."""
    if text is None:
        return None
    try:
        day = date.fromisoformat(text)
    except ValueError:
        raise CatalogError(f"{option} {text!r}: expected a date YYYY-MM-DD") from None
    start = datetime.combine(day + timedelta(days=1 if end else 0), time()).astimezone()
    return start.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _open(args) -> Catalog:
    return Catalog.open(getattr(args, "catalog", None))


def _print_json(value) -> None:
    print(strict_json.dumps(value))


def _table(header: list[str], rows: list[list[str]]) -> str:
    rows = [[printable(c) for c in r] for r in rows]  # names and folders from files: no raw control characters
    widths = [max(len(h), *(len(r[k]) for r in rows)) if rows else len(h) for k, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(line.rstrip() for line in lines)


def _list(args) -> int:
    try:
        with _open(args) as catalog:
            rows = catalog.runs(args.campaign, args.result, args.operator, _day(args.since, "--since"),
                                _day(args.until, "--until", end=True), args.tag)
    except CatalogError as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return 2
    hidden = 0 if args.all or args.tag else sum(1 for r in rows if is_hidden(r))
    rows = rows if args.all or args.tag else [r for r in rows if not is_hidden(r)]
    if args.json:
        _print_json(rows)
        return 0
    if not rows:
        print("no runs" + (" match" if any((args.campaign, args.result, args.operator, args.since, args.until, args.tag))
                           else " in the catalog yet (`vdlm-hil runs reindex ./logs` adds a folder's runs)")
              + _hidden_note(hidden))
        return 0
    print(_table(["run", "started (local)", "campaign", "result", "steps", "operator", "tags", "commit", "folder"],
                 [[r["run_id"], local_time(r["start_utc"]), r["campaign"] or "—",
                   r["status"] + (" (recovered)" if r["recovered"] else ""), f"{r['steps_passed']}/{r['steps_total']}",
                   r["operator"] or "—", ",".join(r["tags"]) or "—",
                   (r["software_commit"] or "—")[:10] + ("+" if r["software_dirty"] else ""), r["folder"]] for r in rows]))
    if hidden:
        print(_hidden_note(hidden).strip())
    return 0


def _hidden_note(count: int) -> str:
    """What the listing left out (runs tagged `HIDDEN_TAGS`), and how to see them."""
    return (f" ({count} run{'s' if count != 1 else ''} tagged {' or '.join(HIDDEN_TAGS)} not shown: --all lists them)"
            if count else "")


def _verdict(row: dict) -> str:
    """A criterion's result in a table: pass, FAIL, or "not judged (the step ended by …)"."""
    return "pass" if row["passed"] == 1 else "FAIL" if row["passed"] == 0 else row.get("note") or "not judged"


def _show(args) -> int:
    try:
        with _open(args) as catalog:
            row = catalog.find(args.run)
            criteria = catalog.criteria(row["folder"])
            steps = catalog.steps(row["folder"])
    except CatalogError as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return 2
    if args.json:
        _print_json(row | {"steps": steps, "criteria": criteria})
        return 0
    folder = Path(row["folder"])
    lines = [f"run {row['run_id']}: {row['campaign']} — {row['status'].upper()}{' (recovered)' if row['recovered'] else ''}",
             *(f"  {key.replace('_', ' ')}: {row[key] or '—'}" for key in ("operator", "rig", "backend", "host", "stop_reason")),
             f"  tags: {', '.join(row['tags']) or '—'}",
             f"  started: {local_time(row['start_utc'])} (local)",
             f"  software: {row['software_version'] or '—'}, commit {row['software_commit'] or '—'}"
             f"{' (dirty)' if row['software_dirty'] else ''}",
             f"  parameters: {row['parameters'] or '—'} (SHA-256 {row['parameters_sha256'] or '—'})",
             f"  folder: {folder}  (report: {folder / 'report.html'})"]
    print("\n".join(printable(line) for line in lines))
    # every planned step, those without criteria or not run too; a run indexed before the steps
    # table (schema 3) has its criteria's steps until `runs reindex`
    steps = steps or [{"step_index": c["step_index"], "step_name": c["step_name"], "status": c["step_status"],
                       "cause": None} for c in {c["step_index"]: c for c in criteria}.values()]
    rows = []
    for st in steps:
        mine = [c for c in criteria if c["step_index"] == st["step_index"]]
        head = [str(st["step_index"]), st["step_name"], st["status"] or "—"]
        rows += [(head if j == 0 else ["", "", ""]) + [c["criterion"], fmt(c["measured"], c["unit"]),
                                                       fmt(c["limit_value"], c["unit"]), _verdict(c)]
                 for j, c in enumerate(mine)] or [head + ["—", "", "", ""]]
    if rows:
        print(_table(["step", "name", "result", "criterion", "measured", "limit", "criterion result"], rows))
    for st in steps:  # how each step that did not pass ended, or what failed it
        if st["cause"] and st["status"] != "pass":
            print(printable(f"  step {st['step_index']} ({st['step_name']}): {st['cause']}"))
    return 0


def _reindex(args) -> int:
    try:
        with _open(args) as catalog:
            count, problems = catalog.reindex(args.folders)
            roots = catalog.roots()
    except CatalogError as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return 2
    for line in problems:
        print(printable(f"skipped: {line}"))
    print(printable(f"{count} runs indexed from {len(roots)} folder{'s' if len(roots) != 1 else ''}: "
          + (", ".join(str(r) for r in roots) or "none known (give one: vdlm-hil runs reindex ./logs)")))
    return 0


def _trend(args) -> int:
    try:
        with _open(args) as catalog:
            rows = catalog.trend(args.step, args.criterion, args.trend_campaign, args.trend_all)
            others = [c for c in catalog.campaigns() if rows and c != rows[0]["campaign"]]
    except CatalogError as exc:
        print(f"vdlm-hil: {exc}", file=sys.stderr)
        return 2
    if not rows:
        print(f"vdlm-hil: no run has step {args.step!r} with a criterion {args.criterion!r}", file=sys.stderr)
        return 2
    if args.json:
        _print_json(rows)
        return 0
    print(printable(f"campaign {rows[0]['campaign']}, step {rows[0]['step_index']} ({rows[0]['step_name']}), "
                    f"{rows[0]['criterion']}: {len(rows)} runs"
                    + ("" if args.trend_campaign or not others else
                       f" (the latest run's campaign; --campaign for another: {', '.join(others)})")))
    print(_table(["run", "started (local)", "measured", "limit", "result"],
                 [[r["run_id"], local_time(r["start_utc"]), fmt(r["measured"], r["unit"]), fmt(r["limit_value"], r["unit"]),
                   _verdict(r)] for r in rows]))
    print(f"plot: {trend_plot(rows, args.plot)}")
    return 0


def trend_plot(rows: list[dict], path: Path) -> Path:
    """The measured values against the runs' start times, the limit dashed, failures in red, the
    values of steps that did not run to their end hollow and grey (not judged)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scale, unit = {"fraction": (100.0, "%"), "fraction of model": (100.0, "% of the model"), "s": (1e3, "ms")}.get(
        rows[0]["unit"], (1.0, rows[0]["unit"] or ""))
    when = [datetime.fromisoformat(r["start_utc"].replace("Z", "+00:00")).astimezone() if r["start_utc"] else None
            for r in rows]
    x = list(range(len(rows))) if None in when else when
    y = [r["measured"] * scale if r["measured"] is not None else float("nan") for r in rows]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.plot(x, y, "-o", ms=4, label="measured")
    bad = [k for k, r in enumerate(rows) if r["passed"] == 0]
    ax.plot([x[k] for k in bad], [y[k] for k in bad], "o", color="red", ms=6, label="failed")
    unjudged = [k for k, r in enumerate(rows) if r["passed"] is None]
    if unjudged:
        ax.plot([x[k] for k in unjudged], [y[k] for k in unjudged], "o", mfc="white", mec="0.5", ms=7,
                label="not judged (step ended early)")
    limits = [r["limit_value"] * scale if r["limit_value"] is not None else float("nan") for r in rows]
    ax.plot(x, limits, "--", color="0.4", label="limit")
    ax.set_ylabel(f"{rows[0]['criterion']} [{unit}]")
    ax.set_xlabel("run start (local time)" if x is when else "run")
    ax.set_title(f"step {rows[0]['step_index']} ({rows[0]['step_name']}): {rows[0]['criterion']}, {len(rows)} runs",
                 fontsize=10, loc="left")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.autofmt_xdate()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
