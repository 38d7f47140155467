"""Sample streams for the logging tests: synthetic records with every field set, and a run of the
simulated rig through SimDaq (read → fill the ring slot → write, as the loop does)."""

from __future__ import annotations

import numpy as np

from drivers.daq import CHANNELS
from drivers.sim import SimDaq
from vdlm_hil.run.samples import SAMPLE_DTYPE, Event, EventLog, SampleRing


def synthetic_samples(n: int, start: int = 0, period_s: float = 1e-3) -> np.ndarray:
    """n records from period `start`: each float field a distinct smooth signal with values that do
    not round-trip through short decimals, a NaN speed at period 0, bools and ints that alternate."""
    s = np.zeros(n, SAMPLE_DTYPE)
    k = np.arange(start, start + n)
    s["period"] = k
    s["t_s"] = k * period_s
    for j, name in enumerate(SAMPLE_DTYPE.names):
        kind = SAMPLE_DTYPE[name].kind
        if name in ("period", "t_s"):
            continue
        if kind == "f":
            s[name] = np.sin(k * period_s * (j + 1) + j / 7) * 10.0 ** (j % 7 - 2) / 3
        elif kind in "iu":
            s[name] = (k // (j + 1)) % 17
        else:
            s[name] = (k // 3) % 2 == 0
    s["shaft_speed_rad_s"][k == 0] = np.nan
    s["shaft_angle_rad"] = -4.19 * k * period_s
    s["actuator_stroke_m"] = 0.03 + 0.01 * np.sin(k * period_s)
    return s


def run_sim(rig, periods: int, ring: SampleRing, events: EventLog, setpoint_stroke_m: float, period_s: float = 1e-3):
    """Drive `rig` for `periods` as the loop would (proportional command towards a stroke), filling
    `ring`; a phase event at the start and an alarm when the stroke error first exceeds 5 mm."""
    daq = SimDaq(rig, period_s)
    events.append(Event(0.0, "phase", "step 0: 100 % -> 50 %", step=0))
    alarmed = False
    for k in range(periods):
        m = daq.read(k * period_s, period_s)
        slot = ring.slot()
        slot["period"], slot["t_s"], slot["daq_t_s"], slot["step"] = k, k * period_s, m.t_s, 0
        for i, name in enumerate(CHANNELS):
            slot[name] = m.values[i]
        error = setpoint_stroke_m - m["actuator_stroke_m"]
        command = float(np.clip(150.0 * error, -1.0, 1.0))
        slot["valve_command"] = slot["pi_p"] = command
        slot["setpoint"] = 0.5
        if abs(error) > 5e-3 and not alarmed:
            alarmed = True
            slot["alarm_bits"] = 1
            events.append(Event(k * period_s, "alarm", "stroke error above 5 mm", channel="actuator_stroke_m",
                                value=float(m["actuator_stroke_m"]), action="indicate", step=0))
        daq.write(k * period_s, period_s, command)
        ring.commit()
