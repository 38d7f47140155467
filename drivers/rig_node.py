"""The rig emulator node: the simulated rig (`plant.rig.Rig`) behind a CAN bus, as the real rig's
DAQ would be.

Every period it takes the frames that arrived (valve command, operating point, the application's
heartbeat), steps the rig one period with the valve command, and publishes the four sensor frames
(the sensors' raw counts, the DAQ's speed estimate) stamped with the tick's time (`run`: its
deadline on the wall clock, the time the rig's state is of; the `virtual` backend: its simulated
clock); every `heartbeat_period_s` its RigHeartbeat.
When no good valve command has arrived for
`command_timeout_s` (or none yet) the valve is held at `safe_valve_command` and the heartbeat says
SafeValve; the next good command resumes. `run` keeps absolute deadlines: a late period is caught
up at once (counted in `late_periods`; the longest lag while an application commands the valve in
`max_lag_s`); more than `MAX_LAG_PERIODS` behind, the schedule restarts from now (counted in
`schedule_resets`), so rig time never runs ahead of the wall clock. A caught-up tick is stamped with
its deadline, not the moment it ran: the periods a stall delays go out in a burst, each with the
time its readings are of (stamped at the moment, a burst's frames shared one stamp across up to
50 ms of rig motion, and what a DAQ placed by its stamps disagreed with itself; measured: piston
travel 0.1 mm beyond compare's band). Over SocketCAN the kernel stamps receipt instead: the frames'
own stamps do not travel there.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import can
import numpy as np

from drivers.calibration import NodeSettings
from drivers.codec import RIG_STATES, FrameCodec
from plant.rig import Rig

MAX_LAG_PERIODS = 50
TRUTH_FIELDS = ("t_bus_s", "t_rig_s", "valve_command", "actuator_cap_pa", "actuator_rod_pa", "cylinder_pa",
                "actuator_stroke_m", "piston_travel_m", "shaft_angle_rad", "shaft_speed_rad_s")
"""Columns of the truth log: per period the frames' bus time, the rig's time, the valve command
applied over the period just stepped, and the true values the published readings were taken of."""
COUNT_FIELDS = ("actuator1_cap_counts", "actuator1_rod_counts", "actuator2_cap_counts", "actuator2_rod_counts",
                "cylinder_pressure_counts", "actuator_stroke_counts", "piston_travel_counts", "shaft_counts",
                "shaft_window_counts")
"""Columns of the truth log with the raw counts the published readings carried, and `shaft_window_s`
(the time the speed window spanned)."""


class RigNode:
    """One simulated rig on one python-can bus; `tick` is one period, `run` the paced loop."""

    def __init__(self, bus: can.BusABC, rig: Rig, settings: NodeSettings = NodeSettings(), keep_truth: bool = False,
                 plant_faults=None):
        """`plant_faults`: a `drivers.faults.PlantFaults` applied to the rig at each tick's time."""
        self.bus = bus
        self.rig = rig
        self.settings = settings
        self.plant_faults = plant_faults
        self.codec = FrameCodec(receives=("HilValveCommand", "HilOperatingPoint", "HilHeartbeat"))
        self._speed = self.codec.message("RigShaft").get_signal_by_name("ShaftSpeed")
        self._retracted_m = rig.proto.servo.actuator_retracted_l14_m
        self._rad_per_count = rig.suite.specs.encoder.rad_per_count
        self.valve_command = settings.safe_valve_command
        self.state = "SafeValve"
        self.ticks = 0
        self.late_periods = 0
        self.max_lag_s = 0.0  # the longest a tick woke past its deadline in `run` while Running [s]: the node's own stalls
        self.schedule_resets = 0
        self.commands = 0  # good valve commands received
        self.command_timeouts = 0  # times the valve went safe for want of a command after commands had come
        self.operating_point: tuple[float, float] | None = None
        self.hil_state: str | None = None
        self._last_command_s = -math.inf
        self._next_heartbeat_s = -math.inf
        self._truth: list[tuple] | None = [] if keep_truth else None
        self._batch: list[can.Message] | None = None  # a tick's frames, sent together where the bus can
        self._send_batch = getattr(bus, "send_batch", None)

    @property
    def bad_frames(self) -> int:
        return sum(self.codec.errors.values())

    def poll(self, now_s: float) -> None:
        """Take every frame that has arrived; bad ones are counted in `codec.errors`."""
        while True:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return
            decoded = self.codec.decode(msg)
            if decoded is None:
                continue
            name, values = decoded
            if name == "HilValveCommand" and "ValveCommand" in values:
                self.valve_command = min(max(float(values["ValveCommand"]), -1.0), 1.0)
                self._last_command_s = now_s
                self.commands += 1
            elif name == "HilOperatingPoint" and {"SpeedSetpoint", "DeltaPressureSetpoint"} <= values.keys():
                point = (float(values["SpeedSetpoint"]), float(values["DeltaPressureSetpoint"]))
                if point != self.operating_point:
                    self.rig.set_operating_point(*point)
                    self.operating_point = point
            elif name == "HilHeartbeat":
                self.hil_state = str(values.get("HilState"))

    def tick(self, now_s: float) -> None:
        """One period at time now_s: frames in, safe-state check, rig step, frames out."""
        self.poll(now_s)
        if self._send_batch is not None:
            self._batch = []
        if now_s - self._last_command_s > self.settings.command_timeout_s:
            if self.state == "Running":
                self.command_timeouts += 1
            self.valve_command = self.settings.safe_valve_command
            self.state = "SafeValve"
        else:
            self.state = "Running"
        if self.plant_faults:
            self.plant_faults.apply(self.rig, now_s)
        self.rig.step(self.valve_command, self.settings.period_s)
        readings = self.rig.sensors()
        self._publish(readings, now_s)
        if self._truth is not None:
            self._record(readings, now_s)
        if now_s >= self._next_heartbeat_s:
            self.send_heartbeat(now_s)
        if self._batch is not None:
            batch, self._batch = self._batch, None
            try:
                self._send_batch(batch)
            except can.CanError:
                self.codec.errors["bus_error"] += len(batch)
        self.ticks += 1

    def send_heartbeat(self, now_s: float, state: str | None = None) -> None:
        self._send("RigHeartbeat", {"RigState": RIG_STATES[state or self.state], "RigBadFrames": self.bad_frames % 256},
                   now_s)
        self._next_heartbeat_s = now_s + self.settings.heartbeat_period_s

    def _publish(self, r, now_s: float) -> None:
        if r.shaft_window_s > 0:
            speed = r.shaft_window_counts * self._rad_per_count / r.shaft_window_s
            speed_raw = min(max(round(self._speed.conversion.numeric_scaled_to_raw(speed)), -32767), 32767)
        else:
            speed_raw = -32768  # NotAvailable: the window spans no time yet
        raw = self._raw_send
        raw("RigActuator1", {"Actuator1CapPressure": r.actuator1_cap_counts, "Actuator1RodPressure": r.actuator1_rod_counts,
                             "ActuatorStroke": r.actuator_stroke_counts}, now_s)
        raw("RigActuator2", {"Actuator2CapPressure": r.actuator2_cap_counts, "Actuator2RodPressure": r.actuator2_rod_counts},
            now_s)
        raw("RigMotorCylinder", {"CylinderPressure": r.cylinder_pressure_counts, "PistonTravel": r.piston_travel_counts},
            now_s)
        raw("RigShaft", {"ShaftAngle": r.shaft_counts, "ShaftSpeed": speed_raw}, now_s)

    def _raw_send(self, name: str, counts: dict, now_s: float) -> None:
        self._transmit(self.codec.encode(name, counts, timestamp=now_s, scaling=False))

    def _send(self, name: str, values: dict, now_s: float) -> None:
        self._transmit(self.codec.encode(name, values, timestamp=now_s))

    def _transmit(self, msg: can.Message) -> None:
        if self._batch is not None:
            self._batch.append(msg)
            return
        try:
            self.bus.send(msg)
        except can.CanError:
            self.codec.errors["bus_error"] += 1  # a full transmit queue: the frame is lost, as on a real bus

    def _record(self, r, now_s: float) -> None:
        t = self.rig.truth()
        self._truth.append((now_s, t.t_s, self.valve_command, t.cap_pressure_pa, t.rod_pressure_pa,
                            float(t.cylinder_pressure_pa[0]), t.l14_m - self._retracted_m, float(t.piston_s_m[0]),
                            t.cam_angle_rad, self.rig.omega, *(getattr(r, f) for f in COUNT_FIELDS), r.shaft_window_s))

    def save_truth(self, path: str | Path) -> Path:
        """The truth log (`keep_truth=True`) as .npz: one array per name of `TRUTH_FIELDS`, `COUNT_FIELDS`
        and shaft_window_s."""
        rows = np.array(self._truth or np.zeros((0, len(TRUTH_FIELDS) + len(COUNT_FIELDS) + 1)), dtype=float)
        columns = {name: rows[:, k] for k, name in enumerate(TRUTH_FIELDS)}
        columns.update({name: rows[:, len(TRUTH_FIELDS) + k].astype(np.int64) for k, name in enumerate(COUNT_FIELDS)})
        columns["shaft_window_s"] = rows[:, -1]
        path = Path(path)
        np.savez(path, **columns)
        return path

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Tick at the fixed period on the wall clock until `stop` is set (or duration_s has passed),
        then send a last heartbeat saying Stopping."""
        period = self.settings.period_s
        self.tick(time.time())  # the first step may load compiled code: the schedule starts after it
        start = next_t = time.perf_counter()
        wall_s = time.time() - start  # the wall clock at perf_counter 0: each deadline's stamp
        while not stop.is_set() and (duration_s is None or next_t - start < duration_s):
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            now = time.perf_counter()
            if self.state == "Running":  # an application is there to see the frames come late
                self.max_lag_s = max(self.max_lag_s, now - next_t)
            if now - next_t > MAX_LAG_PERIODS * period:
                next_t = now
                self.schedule_resets += 1
            elif now - next_t > period:
                self.late_periods += 1
            self.tick(wall_s + next_t)
        self.send_heartbeat(time.time(), "Stopping")
