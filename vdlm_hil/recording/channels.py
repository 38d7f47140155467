"""What each field of the sample stream means, and how the run logs group the fields into channels.

One table for both logs (MCAP channels, rerun entities): each `SAMPLE_DTYPE` field belongs to exactly
one group, with its unit and, for measured channels, the sensor that produced it. Every MCAP message
of a group also carries `period` and `t_s`, the keys that join the groups back into samples.
"""

from __future__ import annotations

from dataclasses import dataclass

from vdlm_hil.run.samples import SAMPLE_DTYPE

RUN_LOG_FORMAT = "vdlm-hil run log 1"
"""Name and version of the layout below; written into every file's start document."""

@dataclass(frozen=True)
class Field:
    name: str
    unit: str  # SI unit, "1" for a fraction, "count"/"bits"/"bool" for the rest
    description: str
    sensor: str = ""  # sensor identity for measured channels; "" for derived or loop values


@dataclass(frozen=True)
class Group:
    """One MCAP channel and one rerun entity subtree `/measured<topic>/<field>`."""

    topic: str
    title: str
    fields: tuple[Field, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)


_PX4201 = "Omega PX4201-3KGV strain-gauge transducer, 0-3000 psi gauge, ±0.25 % FS, 16-bit DAQ channel"

GROUPS: tuple[Group, ...] = (
    Group("/actuator/pressures", "DAM actuator pressures and the force they give", (
        Field("actuator1_cap_pa", "Pa", "actuator 1 cap-side pressure, absolute", _PX4201),
        Field("actuator1_rod_pa", "Pa", "actuator 1 rod-side pressure, absolute", _PX4201),
        Field("actuator2_cap_pa", "Pa", "actuator 2 cap-side pressure, absolute", _PX4201),
        Field("actuator2_rod_pa", "Pa", "actuator 2 rod-side pressure, absolute", _PX4201),
        Field("force_n", "N", "actuator force of both actuators, sum of p_cap·A_cap - p_rod·A_rod (derived)"),
        Field("force1_n", "N", "actuator 1 force (derived from its cap and rod pressures)"),
        Field("force2_n", "N", "actuator 2 force (derived from its cap and rod pressures)"),
    )),
    Group("/actuator/position", "DAM actuator position and motor displacement", (
        Field("actuator_stroke_m", "m", "actuator stroke from fully retracted",
              "Active Sensors MHL1122 Hall-effect position sensor, 100 mm, 0.025 mm steps, ±1 mm"),
        Field("displacement", "1", "fractional displacement from the stroke through the kinematic map (derived)"),
        Field("setpoint", "1", "fractional displacement setpoint"),
    )),
    Group("/motor/cylinder", "instrumented motor cylinder and shaft", (
        Field("cylinder_pa", "Pa", "instrumented cylinder pressure, absolute",
              "pressure transducer 0-10000 psi gauge, ±0.25 % FS, 16-bit DAQ channel"),
        Field("piston_travel_m", "m", "instrumented piston travel s from the 100 % top dead centre",
              "LVDT ±10 mm with signal conditioner, ±0.25 % FS, 16-bit DAQ channel"),
        Field("shaft_angle_rad", "rad", "shaft (cam) angle, unwrapped",
              "incremental encoder, 3600 counts/rev (900 lines, 4x quadrature), homed to its index"),
        Field("shaft_speed_rad_s", "rad/s", "shaft speed from the encoder count over its speed window (null until "
              "the window spans time)", "incremental encoder, speed from its count window"),
    )),
    Group("/controller", "displacement controller and safety", (
        Field("valve_command", "1", "servo valve command sent this period, -1 (retract) … 1 (extend)"),
        Field("pi_p", "1", "proportional part of the controller output"),
        Field("pi_i", "1", "integral part of the controller output"),
        Field("step", "count", "campaign step index, -1 outside steps"),
        Field("alarm_bits", "bits", "one bit per active alarm"),
        Field("safe_state", "bool", "the valve is held at its safe value"),
    )),
    Group("/timing", "the fixed-rate loop's timing", (
        Field("daq_t_s", "s", "time of the measurement on the DAQ's clock"),
        Field("lateness_s", "s", "wake-up time minus the period's deadline"),
        Field("work_s", "s", "read → write duration of the period"),
        Field("fresh_mask", "bits", "bit k: measured channel k updated this period"),
    )),
)
"""The sample channels, in the order the paper's Fig 8 reads (pressures, position, cylinder) and then the loop."""

EVENTS_TOPIC = "/events"
"""Alarms, phase changes, faults and the stop, each with its cause."""

JOIN = (Field("period", "count", "period number from 0"),
        Field("t_s", "s", "loop time at the period's deadline (simulated, or monotonic since the start)"))
"""Fields every group's message carries, so groups join back into samples."""
JOIN_FIELDS = tuple(f.name for f in JOIN)

FIELDS: dict[str, Field] = {f.name: f for g in GROUPS for f in (*JOIN, *g.fields)}


def _check_cover() -> None:
    grouped = [name for g in GROUPS for name in g.names]
    missing = set(SAMPLE_DTYPE.names) - set(grouped) - set(JOIN_FIELDS)
    if missing or len(grouped) != len(set(grouped)) or not set(grouped) <= set(SAMPLE_DTYPE.names):
        raise RuntimeError(f"log channel groups do not cover SAMPLE_DTYPE exactly once (missing {sorted(missing)})")


_check_cover()
