"""What each field of the sample stream means, and how the run logs group the fields into channels.

One table for both logs (MCAP channels, rerun entities): each `SAMPLE_DTYPE` field belongs to exactly
one group; its unit, description and sensor are those of `vdlm_hil.run.samples.SAMPLE_FIELDS`.
Every MCAP message of a group also carries `period` and `t_s`, the keys that join the groups back into samples.
"""

from __future__ import annotations

from dataclasses import dataclass

from vdlm_hil.run.samples import FIELDS, SAMPLE_DTYPE, SampleField

RUN_LOG_FORMAT = "vdlm-hil run log 1"
"""Name and version of the layout below; written into every file's start document."""

Field = SampleField
"""A field's unit, description and sensor: `vdlm_hil.run.samples.SAMPLE_FIELDS`, the one description."""


@dataclass(frozen=True)
class Group:
    """One MCAP channel and one rerun entity subtree `/measured<topic>/<field>`."""

    topic: str
    title: str
    fields: tuple[Field, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)


def _fields(*names: str) -> tuple[Field, ...]:
    return tuple(FIELDS[n] for n in names)


GROUPS: tuple[Group, ...] = (
    Group("/actuator/pressures", "DAM actuator pressures and the force they give",
          _fields("actuator1_cap_pa", "actuator1_rod_pa", "actuator2_cap_pa", "actuator2_rod_pa", "force_n", "force1_n",
                  "force2_n")),
    Group("/actuator/position", "DAM actuator position and motor displacement",
          _fields("actuator_stroke_m", "displacement", "setpoint")),
    Group("/motor/cylinder", "instrumented motor cylinder and shaft",
          _fields("cylinder_pa", "piston_travel_m", "shaft_angle_rad", "shaft_speed_rad_s")),
    Group("/controller", "displacement controller and safety",
          _fields("valve_command", "pi_p", "pi_i", "step", "alarm_bits", "safe_state")),
    Group("/timing", "the fixed-rate loop's timing", _fields("daq_t_s", "lateness_s", "work_s", "fresh_mask")),
)
"""The sample channels, in the order the paper's Fig 8 reads (pressures, position, cylinder) and then the loop."""

EVENTS_TOPIC = "/events"
"""Alarms, phase changes, faults and the stop, each with its cause."""

JOIN = _fields("period", "t_s")
"""Fields every group's message carries, so groups join back into samples."""
JOIN_FIELDS = tuple(f.name for f in JOIN)


def _check_cover() -> None:
    grouped = [name for g in GROUPS for name in g.names]
    missing = set(SAMPLE_DTYPE.names) - set(grouped) - set(JOIN_FIELDS)
    if missing or len(grouped) != len(set(grouped)) or not set(grouped) <= set(SAMPLE_DTYPE.names):
        raise RuntimeError(f"log channel groups do not cover SAMPLE_DTYPE exactly once (missing {sorted(missing)})")


_check_cover()
