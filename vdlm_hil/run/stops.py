"""What stops a run from outside its steps and alarms, checked by the loop every period
(`ControlLoop.stop_flag`): a log sink that failed (the recorder's `failed` flag: disk full, the
folder gone) and the backend's `failure` (its link to the rig lost, its bus trace unwritable). The
first one seen is the run's stop reason ("log write failed: …", "link lost: …"); the loop then
ends the step after the current period, the valve's safe command follows (deactivate).
"""

from __future__ import annotations

LOG_WRITE_FAILED = "log write failed"
"""How the stop reason of a run whose logs failed begins (the recorder's, the bus trace's, the summary's)."""


class RunStop:
    """The loop's stop flag over the recorder's and the backend's (an `is_set()` and a `reason`,
    as the recorder's `StopFlag`): set once either is, its reason the first one's."""

    def __init__(self, daq, recorder=None):
        self.daq = daq
        self.recorder_failed = recorder.failed if recorder is not None else None
        self.reason = ""

    def is_set(self) -> bool:
        if not self.reason:
            failed = self.recorder_failed
            self.reason = (failed.reason if failed is not None and failed.is_set() else "") or self.daq.failure
        return bool(self.reason)

    def after_close(self, stop_reason: str) -> str:
        """The run's stop reason once its logs and its backend closed: a completed run whose logs
        failed as they closed (the files' ends, the bus trace's) stopped as "log write failed: …";
        a link lost after the last step changes nothing."""
        if stop_reason != "completed":
            return stop_reason
        failed = self.recorder_failed
        if failed is not None and failed.is_set():
            return failed.reason
        return self.daq.failure if self.daq.failure.startswith(LOG_WRITE_FAILED) else stop_reason
