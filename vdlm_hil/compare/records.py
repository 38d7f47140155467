"""Measured records: what was measured, on its own time base, SI units (a run's samples with the
campaign that held Δp and speed, or an external CSV through `vdlm_hil.compare.csv_input`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import median_filter

from plant.analysis import rpm_to_rad_s
from plant.errors import UserError


OFFSET_WINDOW = 201
"""Fresh samples over which the offset between the DAQ's stamps and the loop's clock is a median:
0.2 s at 1 kHz, long beside a stall's few late reads, short beside a run."""


class CompareError(UserError, ValueError):
    """Input that cannot be compared: one line naming the file, column or key and what is wrong."""


@dataclass(frozen=True)
class Record:
    """Measured signals on their own (increasing) time base, SI units, pressures absolute.

    `channels` holds any of drivers.daq.CHANNELS plus displacement, setpoint, force_n; `delta_p_pa`
    and `speed_rad_s` are what the load drive held, per sample (NaN where unknown). `fresh`: per
    sample, whether every channel was measured anew (None: all were, e.g. a CSV). `incomplete`: why a
    run's record is not the whole run, one line ("" when it is; `vdlm_hil.compare.inputs`).
    """

    source: str
    t_s: np.ndarray
    channels: dict[str, np.ndarray]
    delta_p_pa: np.ndarray
    speed_rad_s: np.ndarray
    step: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    fresh: np.ndarray | None = None
    incomplete: str = ""

    def has(self, name: str) -> bool:
        x = self.channels.get(name)
        return x is not None and bool(np.any(np.isfinite(x)))



def record_from_samples(samples: np.ndarray, metadata: dict, source: str, delta_p_pa: float | None = None,
                        speed_rpm: float | None = None) -> Record:
    """A run's samples as a record; Δp and speed per sample from the campaign's steps in the metadata
    (`campaign_steps`: each with `delta_p_pa`, `speed_rpm`), or the given overrides. Each sample's time
    is when it was measured (`measured_at`). A sample in whose period a channel got no new reading
    (its `fresh_mask` bit clear, of the channels the run ever updated) holds an older measurement: it
    is marked not fresh, and not compared."""
    from drivers.daq import CHANNELS

    if samples.size < 2:
        raise CompareError(f"{source}: {samples.size} samples: nothing to compare")
    channels = {name: samples[name].astype(float) for name in (*CHANNELS, "displacement", "setpoint", "force_n")}
    step = samples["step"].astype(int)
    clockwise = bool(metadata.get("clockwise", True))
    dp = _per_step(metadata, step, "delta_p_pa", delta_p_pa)
    rpm = _per_step(metadata, step, "speed_rpm", speed_rpm)
    mask = samples["fresh_mask"].astype(np.int64)
    updated = int(np.bitwise_or.reduce(mask)) if mask.size else 0
    t_s, fresh = measured_at(samples, (mask & updated) == updated)
    return Record(source, t_s, channels, dp, rpm_to_rad_s(rpm, clockwise), step, metadata, fresh)


def measured_at(samples: np.ndarray, fresh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each sample's time on the loop's clock, and which samples are fresh (the given mask, less any
    reading placed out of order).

    A fresh sample was measured at its newest frame's stamp (`daq_t_s`), not at its period's start
    (deadline + lateness): a read that stalls takes frames sent milliseconds after the period began
    (measured across processes: up to 6 ms late, piston travel off its band by 0.4 mm when placed at
    the period's start). The stamp moves onto the loop's clock by the median of its offset over
    `OFFSET_WINDOW` fresh samples, so that a DAQ clock that steps is followed. A sample that holds an
    older reading takes a time between its fresh neighbours (by period), so time still increases;
    it is not compared. Where a fresh sample has no stamp (NaN), the periods' starts stand."""
    loop_s = samples["t_s"].astype(float) + np.nan_to_num(samples["lateness_s"].astype(float))
    daq_s = samples["daq_t_s"].astype(float)
    fresh = np.asarray(fresh, dtype=bool).copy()
    if not np.all(np.isfinite(daq_s[fresh])) or np.count_nonzero(fresh) < 2:
        return loop_s, fresh
    k = np.flatnonzero(fresh)
    offset_s = median_filter(daq_s[k] - loop_s[k], size=min(OFFSET_WINDOW, k.size), mode="nearest")
    at = daq_s[k] - offset_s
    in_order = at > np.concatenate([[-np.inf], np.maximum.accumulate(at)[:-1]])
    k, at = k[in_order], at[in_order]
    fresh[:] = False
    fresh[k] = True
    t_s = np.interp(np.arange(loop_s.size), k, at)
    t_s[:k[0]] = at[0] + loop_s[:k[0]] - loop_s[k[0]]  # before the first fresh sample, and after the last:
    t_s[k[-1] + 1:] = at[-1] + loop_s[k[-1] + 1:] - loop_s[k[-1]]  # the loop's own spacing
    return t_s, fresh


def campaign_steps(metadata: dict) -> list[dict]:
    """The campaign's steps from a run's metadata: `campaign.steps`, as the campaign loader filled
    them in (`vdlm-hil run` stores every step with its speed_rpm and delta_p_pa)."""
    return list((metadata.get("campaign") or {}).get("steps") or [])


def _per_step(metadata: dict, step: np.ndarray, key: str, override: float | None) -> np.ndarray:
    if override is not None:
        return np.full(step.size, float(override))
    steps = campaign_steps(metadata)
    out = np.full(step.size, np.nan)
    for i, st in enumerate(steps):
        if key in st:
            out[step == i] = float(st[key])
    # Periods outside a step's clock (-1: a pause, a safe state's re-approach) ran at the operating point
    # of the step that follows them (the sequencer sets it before the re-approach; a pause lies inside one
    # step); the last ones, after every step, at the last step's.
    known = np.flatnonzero(np.isfinite(out))
    if known.size:
        after = np.clip(np.searchsorted(known, np.arange(step.size)), 0, known.size - 1)
        out = out[known[after]]
    return out
