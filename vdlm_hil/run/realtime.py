"""Real-time scheduling for the 1 kHz loop and the rig node: SCHED_FIFO, CPU pinning, locked memory,
and a garbage collector that never runs inside a step.

What a `RealtimeSession` asks the OS for, on `enter()` (from the thread that will run the loop):

- SCHED_FIFO at `priority` for the calling thread (with SCHED_RESET_ON_FORK: threads and processes it
  starts later begin at normal priority, the logger process among them). A FIFO thread is not
  preempted by the machine's other work at normal priority; the kernel still throttles real-time
  tasks that never sleep (`sched_rt_runtime_us`, 95 % here), so a runaway loop cannot lock the machine.
- CPU affinity from `cpu_plan`: the loop on the last CPU, the rig node on the one before it, the
  logger process on the rest; with two CPUs the rig node and the logger share the first, with one
  everything shares it.
- `mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)` through libc: no page of the process is paged
  out; pages not touched yet are locked when first touched (the run's ring is not faulted in at once).
- `gc.freeze()` and `gc.disable()`: the objects made by the imports and the preparation move to the
  permanent generation (a collection never walks them again), and no collection starts inside a
  step; `between_steps()` runs a young-generation collection between steps (tens of µs), the
  loop itself allocates nothing per period (tests/test_loop.py). The rig node, which has no steps,
  keeps its collector on: after the freeze a collection only walks what was made since.

`adopt_threads()`, called once the run's other threads exist (recorder, progress bar, bus trace,
socketcand server, rerun's runtime), collects and freezes again what the set-up made, and moves
those threads onto the loop's CPUs at `priority - 1`: a helper that holds the
interpreter lock when the loop wakes then runs at once and hands the lock over within the switch
interval, instead of waiting behind the machine's other work for the CPU (the priority inversion
that stalls a FIFO loop whose helper threads run at normal priority).

`measure_machine` is what the machine itself gives a 1 kHz loop under this scheduling: a bare loop
(the control loop's wait and overrun policy) with a fixed job as long as the loop's work
(`MachineTiming`), the reference the real-time tests judge the control loop against and skip on.

Where the OS refuses (no CAP_SYS_NICE or rtprio limit, a memlock limit, a CPU not allowed), one line
on stderr says what was refused and why and the run goes on at normal priority, unless the request
is `required` (`--require-rt`): then the check done when the session is made raises
`RealtimeRefused` before anything runs. Only SCHED_FIFO is required; locked memory and pinning are
reported but never stop a run. `RealtimeGrant` is what was granted (the run's metadata and summary).
`leave()` restores the thread's scheduling and affinity, the helpers' scheduling, unlocks memory
and re-enables the collector.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field

from drivers.calibration import SIM_RIG, RealtimeSettings, load_rig_config
from plant.errors import OptionError, UserError

DEFAULT_PRIORITY = RealtimeSettings.priority
"""SCHED_FIFO priority of the loop and the rig node unless the rig config's [realtime] says otherwise."""
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


class RealtimeRefused(UserError, RuntimeError):
    """Real-time scheduling was required (`--require-rt`) and the OS refused it: one line saying why."""


@dataclass(frozen=True)
class RealtimeRequest:
    """What to ask for: `enabled` False (`--no-rt`) asks for nothing (normal priority, no pinning, no
    locked memory, the collector as usual); `required` (`--require-rt`) refuses to run without SCHED_FIFO."""

    enabled: bool = True
    priority: int = DEFAULT_PRIORITY
    required: bool = False

    def __post_init__(self):
        if not 1 <= self.priority <= 99:
            raise OptionError(f"--rt-priority: must lie in 1 ... 99 (SCHED_FIFO), got {self.priority!r}")
        if self.required and not self.enabled:
            raise ValueError("--require-rt and --no-rt contradict each other")


@dataclass(frozen=True)
class CpuPlan:
    """CPUs for the loop, the rig node and the logger process (see the module docstring)."""

    loop: tuple[int, ...]
    rig: tuple[int, ...]
    logger: tuple[int, ...]


def cpu_plan(available: set[int] | None = None) -> CpuPlan:
    """Which CPUs each part runs on, from the CPUs this process may use (default: its affinity)."""
    cpus = sorted(available if available is not None else os.sched_getaffinity(0))
    if len(cpus) == 1:
        return CpuPlan(tuple(cpus), tuple(cpus), tuple(cpus))
    if len(cpus) == 2:
        return CpuPlan((cpus[1],), (cpus[0],), (cpus[0],))
    return CpuPlan((cpus[-1],), (cpus[-2],), tuple(cpus[:-2]))


@dataclass
class RealtimeGrant:
    """What the OS granted: the run's metadata and summary carry it (`to_dict`)."""

    requested: bool
    role: str  # "loop" or "rig"
    scheduler: str = "SCHED_OTHER"
    priority: int = 0
    cpus: list[int] | None = None  # the calling thread's affinity, None if not pinned
    memory_locked: bool = False
    gc_frozen_objects: int | None = None  # None: the collector left as it was
    helper_threads: int = 0  # other threads moved onto the loop's CPUs at priority - 1
    gc_between_steps_max_us: float = 0.0
    refused: list[str] = field(default_factory=list)
    shared_with: list[str] = field(default_factory=list)  # other processes' real-time tasks on these CPUs

    @property
    def fifo(self) -> bool:
        return self.scheduler == "SCHED_FIFO"

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        """One line for the console and summary.md."""
        if not self.requested:
            return "real time: not asked for (normal priority, not pinned)"
        parts = [f"{self.scheduler}" + (f" priority {self.priority}" if self.fifo else ""),
                 f"CPU {','.join(map(str, self.cpus))}" if self.cpus else "not pinned",
                 "memory locked" if self.memory_locked else "memory not locked",
                 "collector frozen" if self.gc_frozen_objects is not None else "collector as usual"]
        return ("real time: " + ", ".join(parts) + (f"; refused: {'; '.join(self.refused)}" if self.refused else "")
                + (f"; CPU shared with {', '.join(self.shared_with)}" if self.shared_with else ""))


def _errno_text(exc: OSError) -> str:
    hint = {1: " (needs root, CAP_SYS_NICE or an rtprio limit in /etc/security/limits.conf)",
            12: " (the memlock limit, ulimit -l, is too small)"}.get(exc.errno or 0, "")
    return f"{exc.strerror or exc}{hint}"


def probe_fifo(priority: int) -> str | None:
    """Whether the calling thread may run SCHED_FIFO at `priority`: None, or the OS's reason. Sets it
    and restores the thread's scheduling at once."""
    if not hasattr(os, "sched_setscheduler"):
        return f"SCHED_FIFO: not available on {sys.platform}"
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return f"SCHED_FIFO priority {priority}: {_errno_text(exc)}"
    os.sched_setscheduler(0, policy, param)
    return None


def realtime_neighbours(cpus, priority: int) -> list[str]:
    """Other processes' tasks under SCHED_FIFO or SCHED_RR at `priority` or above that may run on
    one of `cpus`, one line per process at its highest priority ("pid 1234 (python) SCHED_FIFO 80").
    Each takes the CPU from a loop there (one at the loop's own priority until it sleeps), and one at
    or above the loop's helpers preempts a helper holding the interpreter lock the loop then waits
    for. Kernel threads are left out. On this 2-core machine other sessions' real-time runs and
    tests put their loops on the same last CPU, where two loops overrun each other by the hundred."""
    cpus, own, top = set(cpus), os.getpid(), {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == own:
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if not f.read(1):  # a kernel thread
                    continue
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                prio, policy = int(fields[37]), int(fields[38])  # rt_priority, policy: proc(5)
                if policy not in (os.SCHED_FIFO, os.SCHED_RR) or prio < priority:
                    continue
                if os.sched_getaffinity(int(tid)) & cpus and prio > top.get(int(pid), (-1,))[0]:
                    with open(f"/proc/{pid}/comm") as f:
                        top[int(pid)] = (prio, f.read().strip(), "FIFO" if policy == os.SCHED_FIFO else "RR")
        except (OSError, ValueError, IndexError):  # ended meanwhile
            continue
    return [f"pid {pid} ({comm}) SCHED_{policy} {prio}" for pid, (prio, comm, policy) in sorted(top.items())]


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def lock_memory() -> str | None:
    """mlockall (current and future pages, locked on first touch where the kernel knows MCL_ONFAULT);
    None, or the OS's reason."""
    try:
        libc = _libc()
    except OSError as exc:
        return f"mlockall: no libc ({exc})"
    for flags in (MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT, MCL_CURRENT | MCL_FUTURE):
        if libc.mlockall(flags) == 0:
            return None
        err = ctypes.get_errno()
        if err != 22:  # EINVAL: a kernel without MCL_ONFAULT, try without it
            break
    return f"mlockall: {_errno_text(OSError(err, os.strerror(err)))}"


def unlock_memory() -> None:
    try:
        _libc().munlockall()
    except OSError:
        pass


def _say(line: str) -> None:
    print(f"vdlm-hil: real time: {line}", file=sys.stderr, flush=True)


class RealtimeSession:
    """Real-time scheduling of one loop (`role="loop"`) or rig node (`role="rig"`); see the module
    docstring. Made before the run (checks a required request), entered from the loop's thread."""

    def __init__(self, request: RealtimeRequest, role: str = "loop", plan: CpuPlan | None = None,
                 say=_say):
        if role not in ("loop", "rig"):
            raise ValueError(f"role must be 'loop' or 'rig', got {role!r}")
        self.request, self.role, self.say = request, role, say
        self.plan = plan or cpu_plan()
        self.grant = RealtimeGrant(requested=request.enabled, role=role)
        self._fifo_refusal = probe_fifo(request.priority) if request.enabled else None
        if self._fifo_refusal and request.required:
            raise RealtimeRefused(f"--require-rt: {self._fifo_refusal}")
        self._saved: tuple | None = None
        self._helpers: dict[int, tuple] = {}

    @property
    def cpus(self) -> tuple[int, ...]:
        """The CPUs of this session's thread."""
        return self.plan.loop if self.role == "loop" else self.plan.rig

    @property
    def logger_cpus(self) -> tuple[int, ...] | None:
        """Where the logger process should run: None when nothing is pinned."""
        return self.plan.logger if self.request.enabled else None

    def _refused(self, what: str) -> None:
        self.grant.refused.append(what)
        self.say(f"{what}; the run goes on without it")

    def enter(self) -> RealtimeGrant:
        """Ask for everything the request names, for the calling thread and process; the grant."""
        g = self.grant
        if not self.request.enabled or self._saved is not None:
            return g
        self._saved = (os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0))
        if self._fifo_refusal:
            self._refused(self._fifo_refusal)
        else:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(self.request.priority))
                g.scheduler, g.priority = "SCHED_FIFO", self.request.priority
            except OSError as exc:
                self._refused(f"SCHED_FIFO priority {self.request.priority}: {_errno_text(exc)}")
        try:
            os.sched_setaffinity(0, set(self.cpus))
            g.cpus = sorted(os.sched_getaffinity(0))
        except OSError as exc:
            self._refused(f"CPU affinity {sorted(self.cpus)}: {_errno_text(exc)}")
        refusal = lock_memory()
        if refusal:
            self._refused(refusal)
        else:
            g.memory_locked = True
        self._note_neighbours()
        gc.collect()
        gc.freeze()
        if self.role == "loop":  # the rig node runs without steps: its collector stays on, over young objects only
            gc.disable()
        g.gc_frozen_objects = gc.get_freeze_count()
        return g

    def adopt_threads(self) -> int:
        """Move the process's other threads onto this session's CPUs at priority - 1 (FIFO granted)
        or just onto its CPUs; how many were moved. Threads that ended meanwhile are skipped."""
        if self._saved is None:
            return 0
        me = threading.get_native_id()
        for name in os.listdir("/proc/self/task"):
            tid = int(name)
            if tid == me or tid in self._helpers:
                continue
            try:
                saved = (os.sched_getscheduler(tid), os.sched_getparam(tid), os.sched_getaffinity(tid))
                if self.grant.cpus:
                    os.sched_setaffinity(tid, set(self.grant.cpus))
                if self.grant.fifo:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, self.grant.priority - 1)))
            except OSError:  # ended meanwhile
                continue
            self._helpers[tid] = saved
        self.grant.helper_threads = len(self._helpers)
        if self.grant.gc_frozen_objects is not None:  # what the set-up made since `enter` (the recorder's start) too
            gc.collect()
            gc.freeze()
            self.grant.gc_frozen_objects = gc.get_freeze_count()
        return self.grant.helper_threads

    def between_steps(self) -> None:
        """A young-generation collection while the loop is between two steps (the collector is off
        inside them); its longest duration goes into the grant."""
        if self.grant.gc_frozen_objects is None:
            return
        t0 = time.perf_counter()
        gc.collect(1)
        self.grant.gc_between_steps_max_us = max(self.grant.gc_between_steps_max_us, (time.perf_counter() - t0) * 1e6)

    def _note_neighbours(self) -> None:
        """Other processes' real-time tasks on this session's CPUs now (`realtime_neighbours`), into
        the grant: at `enter` and again at `leave`, so that one started during the run is named too."""
        if self.grant.fifo:
            seen = realtime_neighbours(self.grant.cpus or self.cpus, self.grant.priority - 1)
            self.grant.shared_with = sorted(set(self.grant.shared_with) | set(seen))

    def leave(self) -> None:
        """Undo what `enter` and `adopt_threads` did (idempotent)."""
        if self._saved is None:
            return
        self._note_neighbours()
        policy, param, cpus = self._saved
        self._saved = None
        for tid, (p, prm, c) in self._helpers.items():
            try:
                os.sched_setscheduler(tid, p, prm)
                os.sched_setaffinity(tid, c)
            except OSError:
                pass
        self._helpers.clear()
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:
            pass
        os.sched_setaffinity(0, cpus)
        if self.grant.memory_locked:
            unlock_memory()
        if self.grant.gc_frozen_objects is not None:
            gc.enable()
            gc.unfreeze()

    def __enter__(self) -> RealtimeGrant:
        return self.enter()

    def __exit__(self, *exc) -> None:
        self.leave()



MACHINE_JOB_ITERATIONS = 4000
"""The bare loop's job per period (`machine_job`): as much interpreted Python as the control loop's
period on the can backend (~200 µs on this project's 2-core machine at its best, where the loop's
work is 208 µs); a fixed amount of work, so that a slow machine makes it slow as it does the loop."""


def machine_job(iterations: int = MACHINE_JOB_ITERATIONS) -> int:
    """A fixed amount of interpreted arithmetic (the bare loop's work per period)."""
    total = 0
    for i in range(iterations):
        total += i * i
    return total


@dataclass(frozen=True)
class MachineTiming:
    """What a bare 1 kHz loop got from this machine (`measure_machine`): the same wait (sleep, then
    spin) and overrun policy as the control loop, a fixed job instead of its period, under the
    loop's real-time scheduling. The figure a real-time run is judged against, and the reason given
    where the machine itself cannot keep time."""

    seconds: float
    periods: int
    overruns: int
    max_per_window: int  # the most overruns within any `window_s`
    window_s: float
    lateness_p99_us: float
    lateness_max_us: float
    job_p50_us: float  # the fixed job's median duration: the machine's speed while it was measured
    scheduler: str  # what the bare loop ran under (SCHED_FIFO where granted)
    shared_with: tuple[str, ...] = ()  # other processes' real-time tasks on the loop's CPU meanwhile

    @property
    def overruns_per_s(self) -> float:
        return self.overruns / self.seconds

    def describe(self) -> str:
        """One line: the bare loop's figures."""
        return (f"a bare {self.scheduler} 1 kHz loop with a {self.job_p50_us:.0f} µs job (median) overran "
                f"{self.overruns} times in {self.seconds:g} s (at most {self.max_per_window} within "
                f"{self.window_s:g} s), lateness p99 {self.lateness_p99_us:.0f} µs, max {self.lateness_max_us:.0f} µs"
                + (f", its CPU shared with {', '.join(self.shared_with)}" if self.shared_with else ""))


def max_per_window(times_s, window_s: float) -> int:
    """The most of `times_s` (sorted) within any window of `window_s`."""
    import numpy as np

    times_s = np.asarray(times_s, dtype=float)
    if len(times_s) == 0:
        return 0
    return int(np.max(np.searchsorted(times_s, times_s + window_s, side="left") - np.arange(len(times_s))))


def measure_machine(seconds: float = 3.0, request: RealtimeRequest = RealtimeRequest(), period_s: float = 1e-3,
                    spin_s: float = 200e-6, window_s: float = 1.0, job=machine_job) -> MachineTiming:
    """Run the bare loop (`vdlm_hil.run.loop.bare_loop_ns`, `job` each period) for `seconds` in a
    `RealtimeSession` of `request` entered from the calling thread (SCHED_FIFO on the loop's CPU
    where granted, as a real-time run's loop), and return what it got."""
    import numpy as np

    from vdlm_hil.run.loop import bare_loop_ns

    period_ns = int(round(period_s * 1e9))
    with RealtimeSession(request, say=lambda line: None) as grant:
        rows = bare_loop_ns(int(round(seconds / period_s)), period_ns, int(round(spin_s * 1e9)), job)
    k, late, work = rows.T
    overran = late + work > period_ns
    late_us = late / 1e3
    return MachineTiming(seconds=seconds, periods=len(rows), overruns=int(overran.sum()),
                         max_per_window=max_per_window(k[overran] * period_s, window_s), window_s=window_s,
                         lateness_p99_us=float(np.percentile(late_us, 99)), lateness_max_us=float(late_us.max()),
                         job_p50_us=float(np.median(work) / 1e3), scheduler=grant.scheduler,
                         shared_with=tuple(grant.shared_with))



def add_arguments(parser) -> None:
    """--rt-priority, --no-rt, --require-rt (`vdlm-hil run` and `vdlm-hil rig`)."""
    parser.add_argument("--rt-priority", type=int,
                        help="SCHED_FIFO priority 1-99 (default: the rig config's [realtime] priority, 80)")
    parser.add_argument("--no-rt", action="store_true", help="no real-time scheduling, CPU pinning or locked memory")
    parser.add_argument("--require-rt", action="store_true", help="refuse to run unless SCHED_FIFO is granted")


def request_from_args(args, rig_config_path=None) -> RealtimeRequest:
    """The request of the command line; the priority from the rig config unless --rt-priority gives it."""
    priority = args.rt_priority
    if priority is None:
        priority = load_rig_config(rig_config_path or SIM_RIG).realtime.priority
    return RealtimeRequest(enabled=not args.no_rt, priority=priority, required=args.require_rt)
