"""A 10 kHz foreign-id flood against the real-time loop over the cross-process bus.

    python bench/bench_flood.py [--seconds 6] [--blocks 3]

The rig node runs in its own process (`vdlm-hil rig`, socketcand on 127.0.0.1) with
`--fault flood@0+0.5,every_s=1.0`: 10 kHz of foreign ids half of every second. One real-time run of
the shipped faults campaign (held for --seconds) goes against it, --blocks times; per run the periods the
`foreign_frames` alarm saw (±20 ms) are the flooded ones, the rest the quiet ones of the same run.
Printed: per run and as the median over runs, lateness p50/p99, work p50/p99 and periods skipped,
flooded beside quiet, and their ratio.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vdlm_hil.run.campaign import load_campaign  # noqa: E402
from vdlm_hil.analysis.fault_matrix import FAULTS_CAMPAIGN  # noqa: E402
from vdlm_hil.run.rig_command import start_rig_process  # noqa: E402
from vdlm_hil.run.runner import execute  # noqa: E402

NODE_NICE = 10
"""The rig node at nice +10: the emulator stands in for separate hardware, whose CPU the loop would
not share (on 2 cores it otherwise delays the loop's wake-ups, flood or not)."""


def one_run(folder: Path, seconds: float) -> dict:
    text = (FAULTS_CAMPAIGN.read_text().replace("duration_s = 1.0", f"duration_s = {seconds}")
            .replace("overrun_budget = 10", "overrun_budget = 1000000"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "flood.toml"
    path.write_text(text)
    campaign = load_campaign(path)
    with start_rig_process("--fault", "flood@0+0.5,every_s=1.0", nice=NODE_NICE) as node:
        result = execute(campaign, backend="can", out=folder / "logs", logs=False, bus_options=node.daq_options)
    r = result.records
    names = [a.name for a in campaign.safety.alarms((0.12, 0.15))]
    flooded = (r["alarm_bits"] & (1 << names.index("foreign_frames"))) != 0
    flooded = np.convolve(flooded.astype(float), np.ones(41), mode="same") > 0
    jumps = np.diff(r["period"], prepend=r["period"][0] - 1) - 1  # periods skipped before each one
    out = {}
    for name, mask in (("flooded", flooded), ("quiet", ~flooded)):
        late, work = r["lateness_s"][mask] * 1e6, r["work_s"][mask] * 1e6
        out[name] = {"periods": int(mask.sum()), "late_p50": float(np.median(late)), "late_p99": float(np.percentile(late, 99)),
                     "work_p50": float(np.median(work)), "work_p99": float(np.percentile(work, 99)),
                     "skipped_per_1000": float(1000 * jumps[mask].sum() / max(mask.sum(), 1))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--blocks", type=int, default=3)
    args = parser.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as folder:
        for k in range(args.blocks):
            runs.append(one_run(Path(folder) / str(k), args.seconds))
            f, q = runs[-1]["flooded"], runs[-1]["quiet"]
            print(f"run {k + 1}: lateness p99 flooded {f['late_p99']:.0f} µs / quiet {q['late_p99']:.0f} µs; "
                  f"work p50 {f['work_p50']:.0f} / {q['work_p50']:.0f} µs; skipped per 1000 periods "
                  f"{f['skipped_per_1000']:.1f} / {q['skipped_per_1000']:.1f}")
    print(f"median of {args.blocks} runs ({args.seconds:g} s each, flood 10 kHz half of every second):")
    print(f"{'':10} {'flooded':>10} {'quiet':>10} {'ratio':>7}")
    for key in ("late_p50", "late_p99", "work_p50", "work_p99", "skipped_per_1000"):
        f = float(np.median([r["flooded"][key] for r in runs]))
        q = float(np.median([r["quiet"][key] for r in runs]))
        print(f"{key:10} {f:10.1f} {q:10.1f} {f / q if q else float('nan'):7.2f}")


if __name__ == "__main__":
    main()
