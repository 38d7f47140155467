"""Comparing a 60 s, 1 kHz run with the model (goal: a few seconds of wall time).

The run comes from the simulated rig (40 rpm, Δp 5 MPa, 100 % then 75 %, 30 s each). Timed:
building the model (cam synthesis, load tables; once per command, timed once), then the comparison
(model re-run, alignment, scores) and writing the outputs (md, json, png, rrd), each the median of 3.
"""

import tempfile

from plant.parameters import load_prototype
from vdlm_hil.compare.records import record_from_samples
from vdlm_hil.compare.scoring import compare
from vdlm_hil.compare.model import CompareModel, SimStep, simulated_record
from timing import timed
from vdlm_hil.compare.report import write_outputs


def main():
    proto = load_prototype()
    build_s, model = timed(lambda: CompareModel(proto), 1)
    samples, _, metadata = simulated_record(model, [SimStep(40.0, 5e6, 1.0, 30.0), SimStep(40.0, 5e6, 0.75, 30.0)])
    record = record_from_samples(samples, metadata, "bench")
    compare_s, result = timed(lambda: compare(record, model), 3, warmup=True)  # the warm-up compiles and fills caches
    with tempfile.TemporaryDirectory() as out:
        write_s, _ = timed(lambda: write_outputs(result, out), 3)
    print(f"run: {samples.size} samples ({samples.size / 1000:.0f} s at 1 kHz), {result.passed=}")
    print(f"model build (once per command): {build_s:6.2f} s")
    print(f"compare (median of 3):          {compare_s:6.2f} s")
    print(f"write outputs (median of 3):    {write_s:6.2f} s")
    print(f"total for the command:          {build_s + compare_s + write_s:6.2f} s  (goal: a few seconds)")


if __name__ == "__main__":
    main()
