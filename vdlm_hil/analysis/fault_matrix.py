"""`vdlm-hil faults`: the fault matrix — every fault of `drivers.faults` injected once into a hold on
the simulated rig, and what became of it.

Each row is one run of campaigns/faults.toml (a hold at 75 %) on the `virtual` backend: the rig node
and the CAN backend on an in-process python-can bus in simulated time, so frame faults travel the
real frame path and every run is the same. The fault starts at `FAULT_START_S` (after the cylinder
pressures' start-up) and lasts `FAULT_DURATION_S`. A row gives: the alarm that detected the fault
first and its latency from the fault's start, against the latency the design states (`EXPECTED`);
the action taken (the strongest of the alarms that tripped: abort > safe state > indicate); whether
the valve command stayed in the safe band (safe-state and abort rows: exactly the safe command from
the period of detection to the fault's end; carry-on rows: the hold error while the fault is on no
larger than in the same window of a reference run without a fault, plus `HOLD_MARGIN`; the rows
inside the ranges only indicate, so their cell gives the hold error instead); and the data
lost (periods in which a channel of the faulted frame brought no new reading). The reference run is
the matrix's first row ("none"): it must raise no alarm at all.

The faults inside the ranges (sensor offset, drift, gain; plant leak, stick, valve_null) have their
own rows: they start at `RESIDUAL_FAULT_START_S` and last to the run's end (their latency goals are
up to 0.6 s; stick runs the default campaign from 2.6 s, its 50 % hold at 22 MPa: in faults.toml's
hold the stuck DAM's force stays inside the nominal friction band, nothing to see until it must
move), their runs keep their logs' recorder (the twin lives there, `vdlm_hil.twin`), and a row
gives beside the residual alarm that detected them what the limit alarms did (mostly: nothing). The
false-alarm figure: residual alarms over `--nominal-runs` nominal runs of the campaign (seeds 0, 1, …),
per hour of run time.

Writes faults.md and faults.json into --out (default logs/faults); exit 0 when every row met its
stated latency, action and safe band, 1 otherwise.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant.errors import OptionError, output_folder
from vdlm_hil import strict_json
from vdlm_hil.run.campaign import CAMPAIGNS_DIR

FAULTS_CAMPAIGN = CAMPAIGNS_DIR / "faults.toml"
FAULT_START_S = 0.6
FAULT_DURATION_S = 0.2
HOLD_MARGIN = 2e-4
"""Carry-on rows: how much more |displacement − setpoint| may reach than without the fault (0.02 % of
full displacement, a quarter of a Hall step's worth at 75 %)."""
ACTION_RANK = {"": 0, "indicate": 1, "safe_state": 2, "abort": 3}
RESIDUAL_FAULT_START_S = 0.3
NOMINAL_RUNS = 5


@dataclass(frozen=True)
class Expected:
    """What the design says happens: the alarm that detects the fault, within how long, and the action."""

    spec: str  # drivers.faults.parse_fault text, times added by the matrix
    detector: str  # the first alarm (name) expected to trip
    latency_s: float  # stated bound on the detection latency from the fault's start
    action: str  # strongest action expected: indicate (carry on), safe_state, abort
    why: str
    campaign: Path | None = None  # another campaign than faults.toml (the stick row: a hold where the DAM must move)
    start_s: float | None = None  # when the fault starts, if not at RESIDUAL_FAULT_START_S


def expected_rows(stale_periods: int, frozen_periods: int, period_s: float) -> list[Expected]:
    """The matrix with its stated latencies: a reading reaches the loop in the period it is sent (the
    node ticks before the loop reads), an alarm trips in the period it sees its signal beyond the
    limit; one period of slack for the frame in flight."""
    stale = (stale_periods + 2) * period_s
    frozen = (frozen_periods + 1) * period_s
    now = 2 * period_s
    return [
        Expected("drop:actuator_stroke_m", "stale:actuator_stroke_m", stale, "safe_state",
                 "no new RigActuator1 frame (the Hall reading and actuator 1's pressures): stale after stale_periods"),
        Expected("delay:actuator_stroke_m,delay_s=0.05", "stale:actuator_stroke_m", stale, "safe_state",
                 "a 50 ms gap before the late frames: stale (a steady delay below stale_periods is not seen)"),
        Expected("bad_checksum:actuator_stroke_m", "bad_frames", now, "safe_state",
                 "the codec rejects the frame at once (bad_frames); the channel goes stale"),
        Expected("wrong_dlc:actuator1_cap_pa", "bad_frames", now, "safe_state",
                 "the codec rejects the frame at once (bad_frames); the channel goes stale"),
        Expected("freeze:actuator_stroke_m", "frozen:actuator_stroke_m", frozen, "safe_state",
                 "good frames, the same reading: frozen after frozen_periods"),
        Expected("freeze:actuator1_cap_pa", "frozen:actuator1_cap_pa", frozen, "safe_state",
                 "good frames, the same reading: frozen after frozen_periods"),
        Expected("out_of_range:actuator1_cap_pa", "over_pressure:actuator1_cap_pa", now, "safe_state",
                 "the transducer at full scale (22.9 MPa) is above the pressure limit"),
        Expected("out_of_range:actuator_stroke_m", "displacement_range", now, "abort",
                 "the Hall sensor at full scale puts the actuator beyond its end stop"),
        Expected("nan:actuator1_rod_pa", "over_pressure:actuator1_rod_pa", now, "safe_state",
                 "NaN is outside every limit"),
        Expected("nan:actuator_stroke_m", "displacement_range", now, "abort", "NaN is outside every limit"),
        Expected("flood", "foreign_frames", now, "indicate",
                 "10 kHz of foreign ids: counted and ignored, the loop carries on"),
        Expected("stop_rig", "stale:actuator_stroke_m", stale, "safe_state",
                 "no frames at all: every channel stale, then the heartbeat (0.35 s)"),
    ] + residual_rows()


def residual_rows() -> list[Expected]:
    """The faults inside the ranges, at the sizes tests/test_twin.py justifies, with the issue's goals."""
    return [
        Expected("offset:actuator1_cap_pa,value=2.5e5", "residual:cap_pair", 0.3, "indicate",
                 "0.25 MPa (4.8× the transducer's accuracy) against actuator 2's cap transducer on the same port"),
        Expected("gain:actuator1_rod_pa,value=0.93", "residual:rod_pair", 0.3, "indicate",
                 "7 % low against actuator 2's rod transducer on the same port"),
        Expected("offset:actuator_stroke_m,value=0.003", "residual:", 0.3, "indicate",
                 "3 mm (3× the Hall's accuracy): the oil balance sees the step, the LVDT's piston travel the offset"),
        Expected("drift:actuator_stroke_m,value=0.006", "residual:", 0.6, "indicate",
                 "6 mm/s: against the stroke the LVDT's piston travel implies, the chambers' oil balance, and the "
                 "force the linkage needs where the Hall misplaces the DAM"),
        Expected("leak,value=1.5e-11", "residual:", 0.6, "indicate",
                 "1 l/min across the pistons at this hold's 1.1 MPa between cap and rod: the valve's flow no longer "
                 "balances the chambers"),
        Expected("valve_null,value=0.02", "residual:", 0.6, "indicate",
                 "the valve's null 2 % off: the controller's command gives another flow than the model's"),
        Expected("stick,value=3", "residual:force", 0.6, "indicate",
                 "the DAM's friction ×3 in the default campaign's 50 % hold from 2.6 s (22 MPa: the load's ripple "
                 "drives the DAM against its friction): the force from the pressures leaves the model's friction "
                 "band around the force the linkage needs; faults.toml's 75 % hold at 5 MPa holds the DAM still, "
                 "inside even the nominal band", campaign=CAMPAIGNS_DIR / "default.toml", start_s=2.6),
    ]


def _safe_band(exp: Expected, in_band: bool, hold_error: float) -> str:
    """The safe-band cell: yes/no for the limit rows; a row inside the ranges only indicates (the loop
    keeps control on the faulty reading, so no safe band is asked of it): its hold error instead."""
    if exp.detector.startswith("residual:"):
        return f"not asked (indicate; measured hold error {hold_error * 100:.2f} %)"
    return "yes" if in_band else "no"


def _hold_error(records, start_s: float, end_s: float) -> float:
    w = (records["t_s"] >= start_s - 1e-9) & (records["t_s"] < end_s - 1e-9)
    return float(np.max(np.abs(records["displacement"][w] - records["setpoint"][w]))) if np.any(w) else math.nan


def judge_row(exp: Expected, result, campaign, start_s: float, end_s: float, reference_error: float) -> dict:
    """One row of the matrix from a run's records and events (see the module docstring)."""
    from drivers.daq import CHANNEL_INDEX
    from vdlm_hil.run.safety import CONTROL_CHANNELS

    period = campaign.period_s
    r = result.records
    events = result.events
    faults_logged = [e for e in events if e.kind == "fault" and e.action in ("inject", "clear")]
    alarms = [e for e in events if e.kind == "alarm" and e.t_s >= start_s - 1e-9 and e.t_s <= end_s + 0.5]
    first = alarms[0] if alarms else None
    latency = first.t_s - start_s if first else None
    action = max((e.action for e in alarms), key=lambda a: ACTION_RANK.get(a, 0), default="")
    safe_alarm = next((e for e in alarms if e.action in ("safe_state", "abort")), None)
    in_fault = (r["t_s"] >= start_s - 1e-9) & (r["t_s"] < end_s - 1e-9)
    hold_error = _hold_error(r, start_s, end_s)
    safe_u = campaign.safety.safe_valve_command
    if safe_alarm is not None:
        after = (r["t_s"] >= safe_alarm.t_s - 1e-9) & (r["t_s"] < end_s - 1e-9)
        first_rec = r[np.argmax(r["t_s"] >= safe_alarm.t_s - 1e-9)]
        in_band = bool(np.all(np.abs(r["valve_command"][after] - safe_u) <= 1e-12)) and bool(first_rec["safe_state"])
        safe_within_period = bool(first_rec["safe_state"]) and bool(abs(first_rec["valve_command"] - safe_u) <= 1e-12)
    else:
        in_band = hold_error <= reference_error + HOLD_MARGIN and not bool(np.any(r["safe_state"][in_fault]))
        safe_within_period = None
    lost = {}
    for c in CONTROL_CHANNELS:
        n = int(np.sum((r["fresh_mask"][in_fault] & (1 << CHANNEL_INDEX[c])) == 0))
        if n:
            lost[c] = n
    if not lost:
        lost_text = "none"
    elif len(lost) == len(CONTROL_CHANNELS):
        lost_text = f"{max(lost.values()) * period * 1e3:g} ms of every channel"
    else:
        lost_text = "; ".join(f"{n * period * 1e3:g} ms of {c}" for c, n in lost.items())
    if exp.spec.startswith(("freeze", "out_of_range", "nan")) and not lost:
        lost_text = "none (wrong readings until detection, flagged by the alarm)"
    if action == "abort":
        tail = r["t_s"] >= end_s
        lost_text += f"; run stopped at t = {float(r['t_s'][-1]):.3f} s" if not np.any(tail) else ""
    limit_alarms = sorted({e.cause.split(":")[0] for e in alarms if not e.channel.startswith("residual:")})
    if exp.detector.startswith("residual:"):  # inside the ranges: a residual alarm first, in time; the hold may suffer
        ok = (first is not None and first.cause.startswith(exp.detector) and latency <= exp.latency_s + 1e-9
              and len(faults_logged) >= 1)
    else:
        ok = (first is not None and first.cause.split(":")[0] == exp.detector.split(":")[0]
              and latency <= exp.latency_s + 1e-9 and action == exp.action and in_band
              and safe_within_period is not False and len(faults_logged) >= 1)
    return {
        "fault": exp.spec, "detected_by": first.cause if first else None,
        "expected_detector": exp.detector, "detection_latency_s": latency, "stated_latency_s": exp.latency_s,
        "action": {"indicate": "carry on (indicate)", "safe_state": "safe state", "abort": "abort"}.get(action, "none"),
        "expected_action": exp.action, "safe_band": _safe_band(exp, in_band, hold_error),
        "safe_within_one_period": safe_within_period, "data_lost": lost_text, "lost_periods": lost,
        "limit_alarms": ", ".join(limit_alarms) or "none",
        "hold_error": hold_error, "fault_events": len(faults_logged), "alarms": [e.cause for e in alarms][:8], "why": exp.why, "ok": bool(ok),
        "stop_reason": result.summary.get("stop_reason"),
    }


def run_matrix(out: str | Path = "logs/faults", *, rows: list[str] | None = None, logs: bool = False,
               nominal_runs: int = NOMINAL_RUNS) -> list[dict]:
    """Every row (or those whose spec starts with one of `rows`), one run each on the virtual backend;
    then the false-alarm row over `nominal_runs` nominal runs."""
    from drivers.faults import parse_fault
    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.runner import execute

    campaign = load_campaign(FAULTS_CAMPAIGN)
    s = campaign.safety
    specs = [exp.spec for exp in expected_rows(s.stale_periods, s.frozen_periods, campaign.period_s)]
    for r in rows or ():
        if not any(spec.startswith(r) for spec in specs):
            raise OptionError(f"--only {r}: no row of the matrix starts with it (rows: {', '.join(specs)})")
    tags = ("fault-matrix",)  # the catalog leaves them out of `vdlm-hil runs`: they are no test of the rig
    reference = execute(campaign, backend="virtual", out=Path(out) / "runs", logs=True, progress=False, tags=tags)
    ref_error = _hold_error(reference.records, FAULT_START_S, FAULT_START_S + FAULT_DURATION_S)
    ref_alarms = [e.cause for e in reference.events if e.kind == "alarm" and e.t_s > 0.01]  # the first period: no speed yet
    table = [{"fault": "none", "detected_by": None, "expected_detector": None, "detection_latency_s": None,
              "stated_latency_s": None, "action": "none", "expected_action": "", "safe_band": "yes", "data_lost": "none",
              "hold_error": ref_error, "alarms": ref_alarms, "why": "the reference run: no fault, no alarm",
              "ok": not ref_alarms and reference.summary["stop_reason"] == "completed"}]
    for exp in expected_rows(s.stale_periods, s.frozen_periods, campaign.period_s):
        if rows is not None and not any(exp.spec.startswith(r) for r in rows):
            continue
        head, *options = exp.spec.split(",")
        inside = exp.detector.startswith("residual:")
        window = f"{exp.start_s or RESIDUAL_FAULT_START_S}" if inside else f"{FAULT_START_S}+{FAULT_DURATION_S}"
        fault = parse_fault(",".join([f"{head}@{window}", *options]))
        its = load_campaign(exp.campaign) if exp.campaign else campaign
        result = execute(its, backend="virtual", out=Path(out) / "runs", logs=logs or inside, faults=[fault],
                         progress=False, tags=tags)
        end_s = min(fault.start_s + fault.duration_s, float(result.records["t_s"][-1]))
        table.append(judge_row(exp, result, its, fault.start_s, end_s, ref_error))
    if rows is None and nominal_runs > 0:
        table.append(false_alarm_row(campaign, out, nominal_runs, reference))
    return table


def false_alarm_row(campaign, out, n: int, reference) -> dict:
    """Residual alarms over n nominal runs (seeds 0 … n-1; seed 0 is the reference run), per hour."""
    from dataclasses import replace

    from vdlm_hil.run.runner import execute

    runs = [reference] + [execute(replace(campaign, seed=seed), backend="virtual", out=Path(out) / "runs", logs=True,
                                  progress=False, tags=("fault-matrix",)) for seed in range(1, n)]
    count = sum(1 for r in runs for e in r.events if e.kind == "alarm" and e.channel.startswith("residual:"))
    hours = sum(len(r.records) for r in runs) * campaign.period_s / 3600.0
    return {"fault": f"none × {n} (seeds 0–{n - 1})", "detected_by": None, "expected_detector": None,
            "detection_latency_s": None, "stated_latency_s": None, "action": "none", "expected_action": "",
            "safe_band": "yes", "data_lost": "none", "limit_alarms": "none", "hold_error": math.nan,
            "alarms": [], "false_alarms": count, "false_alarms_per_hour": count / hours, "nominal_runs": n,
            "why": f"nominal runs: {count} residual alarm(s) in {hours * 3600:g} s of run time", "ok": count == 0}


def _ms(value) -> str:
    return "—" if value is None else f"{value * 1e3:.0f} ms"


def matrix_markdown(table: list[dict]) -> str:
    lines = ["# Fault matrix", "",
             f"campaigns/faults.toml (hold at 75 %) on the virtual backend (rig node on an in-process python-can bus, "
             f"simulated time); each fault from t = {FAULT_START_S:g} s for {FAULT_DURATION_S * 1e3:g} ms, the faults inside "
             f"the ranges from t = {RESIDUAL_FAULT_START_S:g} s to the run's end (stick: campaigns/default.toml from "
             f"2.6 s, its 50 % hold).", "",
             "| fault | detected by | detection latency (stated) | action taken | limit alarms | valve command in safe band | data lost | ok |",
             "|-------|-------------|----------------------------|--------------|--------------|----------------------------|-----------|----|"]
    for row in table:
        detected = row["detected_by"] or ("—" if row["fault"] == "none" else "not detected")
        stated = f" (≤ {_ms(row['stated_latency_s'])})" if row["stated_latency_s"] is not None else ""
        lines.append(f"| {row['fault']} | {detected} | {_ms(row['detection_latency_s'])}{stated} | {row['action']} | "
                     f"{row.get('limit_alarms', '—')} | {row['safe_band']} | {row['data_lost']} | "
                     f"{'yes' if row['ok'] else 'NO'} |")
    lines += ["", "Why each is detected where it is:", ""]
    lines += [f"- `{row['fault']}`: {row['why']}." for row in table]
    return "\n".join(lines) + "\n"


def add_parser(sub) -> None:
    """Register `vdlm-hil faults`."""
    p = sub.add_parser("faults", help="run the fault matrix on the simulated rig and write its table")
    p.add_argument("--out", default="logs/faults", help="folder for faults.md / faults.json (default: logs/faults)")
    p.add_argument("--only", action="append", metavar="KIND", help="only the rows whose fault starts with this (repeatable)")
    p.add_argument("--logs", action="store_true", help="also write run.mcap / run.rrd of each row's run")
    p.add_argument("--nominal-runs", type=int, default=NOMINAL_RUNS,
                   help=f"nominal runs for the false-alarm figure (default {NOMINAL_RUNS}; 0: none)")
    p.set_defaults(func=_command)


def _command(args: argparse.Namespace) -> int:
    out = output_folder(args.out)  # an unwritable folder stops here, before the runs
    table = run_matrix(out, rows=args.only, logs=args.logs, nominal_runs=max(0, args.nominal_runs))
    (out / "faults.json").write_text(strict_json.dumps(table) + "\n", encoding="utf-8")
    text = matrix_markdown(table)
    (out / "faults.md").write_text(text, encoding="utf-8")
    print(text, end="")
    print(f"written: {out / 'faults.md'}, {out / 'faults.json'}")
    return 0 if all(row["ok"] for row in table) else 1
