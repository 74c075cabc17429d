"""Real-time service for the processes that keep deadlines, and a guard against a runaway.

The 100 Hz loop, the canary that judges the host beside it and the simulated exoskeleton
(standing in for motor firmware that never starves) ask the kernel for ``SCHED_FIFO`` at
``[control] rt_priority``, pin themselves to ``[control] rt_cpu`` where the machine has
more than one core, and lock their memory (``mlockall(MCL_CURRENT | MCL_FUTURE)``, so no
page of theirs is ever faulted in from disk in the middle of a tick). The adaptation
process and the server stay at normal priority: the loop never waits on them.

Why priority 80 by default: high enough that everything a clinic computer runs at normal
priority (browser, database, screen recorder, the server, adaptation) can never delay a
tick, but below the kernel's own real-time threads that must preempt the loop to keep the
machine alive - the per-CPU migration and watchdog threads run at 99, and on a PREEMPT_RT
kernel the threaded interrupt handlers run at 50 by default; a lab that wants the CAN
interface's interrupt thread to preempt the loop (it should: the loop reads what it
delivers) raises that thread above 80 with ``chrt`` (not needed on a mainline kernel,
where interrupts are not threads).

Where the kernel refuses (no ``CAP_SYS_NICE``, ``RLIMIT_RTPRIO`` 0 - a container, a user
account without an rtprio limit) :func:`apply_scheduling` takes the best that is granted:
``SCHED_FIFO`` at the rtprio limit if there is one, else ``SCHED_OTHER`` at the lowest
nice value from ``rt_fallback_nice`` (default -10) up to 0 that the kernel accepts, and
says why in :attr:`Scheduling.reason` (the controller's start line, ``/api/status``, each
trial's ``loop.scheduling``).

How a lab grants it (any one):

- ``sudo setcap cap_sys_nice,cap_ipc_lock+ep "$(readlink -f .venv/bin/python)"``;
- ``/etc/security/limits.d/hipexo.conf``: ``@hipexo - rtprio 90`` and
  ``@hipexo - memlock unlimited`` for the user's group (log in again);
- a systemd unit for ``hipexo serve`` with ``CPUSchedulingPolicy=fifo``,
  ``CPUSchedulingPriority=80``, ``LimitRTPRIO=90``, ``LimitMEMLOCK=infinity`` (the
  processes then start at the policy and set their own priority and core).

A PREEMPT_RT kernel (the Jetson Orin's RT kernel from NVIDIA's L4T, or a distribution's
``linux-image-rt``) makes almost every kernel path preemptible and interrupt handlers
threads, so the wake-up latency of a ``SCHED_FIFO`` thread is bounded (tens of µs)
instead of being at the mercy of a long non-preemptible kernel section (ms on a mainline
kernel under I/O load).

The runaway guard (:class:`RunawayGuard`): a real-time loop that never sleeps owns its
core. The kernel's RT throttling (``/proc/sys/kernel/sched_rt_runtime_us``, by default
950 000 of every 1 000 000 µs) still leaves the rest 5 %, which keeps a shell alive but
not a clinic's software; so the loop's own guard, a thread one priority above it, checks
that the loop slept at least once in every ``runaway_limit_s``. If not, it latches zero
torque, takes the loop off the real-time policy (the machine is usable again at once),
and ends the loop with the fault ``runaway``; a loop that does not end within a grace
period ends its process (the runtime then faults the trial and starts a fresh
controller; the motors' 50 ms watchdog has zeroed torque meanwhile).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import os
import resource
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

POLICIES = ("fifo", "other")
#: The adaptation process's SCHED_FIFO priority below the loop's: below the loop, which
#: always preempts it, above all normal work.
ADAPTATION_BELOW_LOOP = 10
#: GIL switch interval of the real-time processes (apply_scheduling).
GIL_SWITCH_S = 0.0002
MCL_CURRENT = 1
MCL_FUTURE = 2
#: Where the kernel's RT throttling is configured.
RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")
RT_PERIOD = Path("/proc/sys/kernel/sched_rt_period_us")


@dataclass(frozen=True)
class Scheduling:
    """What the kernel granted a thread: policy, priority, core, locked memory."""

    #: "fifo" (SCHED_FIFO), "rr", "other" (normal), ...
    policy: str
    #: Real-time priority for fifo/rr, the nice value for other.
    priority: int
    #: The one core the thread is pinned to, or None (any core).
    cpu: int | None
    #: Whether the process's memory is locked (mlockall).
    locked: bool
    #: The policy asked for (None: read back, not asked).
    requested: str | None = None
    #: Why less than asked was granted (None: all was granted).
    reason: str | None = None

    @property
    def realtime(self) -> bool:
        return self.policy in ("fifo", "rr")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def line(self) -> str:
        """One line for a start message and the page."""
        if self.realtime:
            what = f"SCHED_{self.policy.upper()} priority {self.priority}"
        else:
            what = f"normal priority (nice {self.priority})"
        where = f" on cpu {self.cpu}" if self.cpu is not None else ""
        mem = ", memory locked" if self.locked else ", memory not locked"
        why = f"; real-time refused: {self.reason}" if self.reason else ""
        return f"{what}{where}{mem}{why}"


_POLICY_NAMES = {
    os.SCHED_OTHER: "other",
    os.SCHED_FIFO: "fifo",
    os.SCHED_RR: "rr",
    getattr(os, "SCHED_BATCH", -1): "batch",
    getattr(os, "SCHED_IDLE", -2): "idle",
}


def _locked(pid: int = 0) -> bool:
    """Whether the process's memory is locked: VmLck covers its resident memory."""
    try:
        status = Path(f"/proc/{pid or 'self'}/status").read_text()
    except OSError:
        return False
    fields = {}
    for line in status.splitlines():
        name, _, value = line.partition(":")
        if name in ("VmLck", "VmRSS"):
            fields[name] = int(value.split()[0])
    return fields.get("VmLck", 0) > 0 and fields["VmLck"] >= 0.9 * fields.get("VmRSS", 1)


def policy_of(pid: int = 0) -> int:
    """``pid``'s scheduling policy (0: the calling thread), without the
    ``SCHED_RESET_ON_FORK`` flag the kernel ORs into it."""
    return os.sched_getscheduler(pid) & ~os.SCHED_RESET_ON_FORK


#: The SCHED_FIFO priority this process's loop was granted (None: not real-time), for the
#: helper threads that must run above it (they do not inherit it: see apply_scheduling).
_granted: dict[str, int] = {}


def loop_priority() -> int | None:
    """The real-time priority :func:`apply_scheduling` granted in this process, if any."""
    return _granted.get("fifo")


def observe(pid: int = 0) -> Scheduling:
    """What ``pid`` (0: the calling thread) runs at now, read back from the kernel."""
    policy = policy_of(pid)
    name = _POLICY_NAMES.get(policy, str(policy))
    if name in ("fifo", "rr"):
        prio = int(os.sched_getparam(pid).sched_priority)
    else:
        prio = int(os.getpriority(os.PRIO_PROCESS, pid))
    cpus = os.sched_getaffinity(pid)
    cpu = next(iter(cpus)) if len(cpus) == 1 and (os.cpu_count() or 1) > 1 else None
    return Scheduling(name, prio, cpu, _locked(pid))


def rt_throttling() -> dict[str, Any]:
    """The kernel's RT throttling: runtime per period (µs); -1 runtime means none."""
    try:
        runtime = int(RT_RUNTIME.read_text())
        period = int(RT_PERIOD.read_text())
    except (OSError, ValueError):
        return {"runtime_us": None, "period_us": None, "share": None}
    share = None if runtime < 0 else round(runtime / period, 4)
    return {"runtime_us": runtime, "period_us": period, "share": share}


def _mlockall() -> str | None:
    """Lock current and future memory; None, or why it failed."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        return None
    err = ctypes.get_errno()
    limit = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    return f"mlockall: {os.strerror(err)} (RLIMIT_MEMLOCK {limit} bytes, no CAP_IPC_LOCK?)"


def _pick_cpu(cpu: int) -> int | None:
    """The core to pin to: ``cpu`` (-1: the last allowed one); None where only one exists."""
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2:
        return None
    if cpu == -1:
        return allowed[-1]
    if cpu not in allowed:
        raise ValueError(f"control.rt_cpu = {cpu} is not a core this process may use {allowed}")
    return cpu


def apply_scheduling(
    policy: str = "fifo",
    priority: int = 80,
    cpu: int | None = -1,
    lock_memory: bool = True,
    fallback_nice: int = -10,
    inherit: bool = True,
) -> Scheduling:
    """Ask for ``policy`` at ``priority`` for the calling thread, pin it to ``cpu`` (-1:
    the last core; None: no pinning) and lock the process's memory. Never raises for a
    refusal: the result says what was granted and why not more.

    ``inherit``: whether threads the caller starts later run at its real-time policy too.
    The control loop passes False (``SCHED_RESET_ON_FORK``): its recorder, queue feeders
    and bus keeper then start at normal priority, so none of them can hold the loop's core
    at the loop's own priority (at equal SCHED_FIFO priority a thread runs until it
    blocks: a recorder chunk or a queue's pickling delayed the loop's ticks past the
    motors' 50 ms watchdog). The threads that must preempt the loop are raised above it
    explicitly (:func:`promote_above` with :func:`loop_priority`)."""
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    if policy == "fifo":
        # The kernel wakes the loop on time, but a Python thread then waits for the GIL:
        # another thread of the process (the recorder's writer, a queue's feeder) keeps
        # it up to the switch interval, 5 ms by default - a whole half-period.
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_S))
    reasons: list[str] = []
    pinned = _pick_cpu(cpu) if cpu is not None else None
    if pinned is not None:
        try:
            os.sched_setaffinity(0, {pinned})
        except OSError as exc:
            reasons.append(f"sched_setaffinity({pinned}): {exc.strerror}")
    if lock_memory:
        why = _mlockall()
        if why:
            reasons.append(why)
    granted = False
    if policy == "fifo":
        granted, why_not = _set_fifo(priority, inherit)
        if not granted:
            reasons.append(why_not)
        else:
            _granted["fifo"] = int(os.sched_getparam(0).sched_priority)
    if not granted:
        _set_best_nice(fallback_nice if policy == "fifo" else 0)
    got = observe(0)
    return Scheduling(
        got.policy,
        got.priority,
        got.cpu,
        got.locked,
        requested=policy,
        reason="; ".join(reasons) or None,
    )


def _set_fifo(priority: int, inherit: bool = True) -> tuple[bool, str]:
    fifo = os.SCHED_FIFO if inherit else os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    try:
        os.sched_setscheduler(0, fifo, os.sched_param(priority))
        return True, ""
    except OSError as exc:
        first = f"SCHED_FIFO {priority}: {exc.strerror}"
    limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    if 0 < limit < priority:
        try:
            os.sched_setscheduler(0, fifo, os.sched_param(int(limit)))
            return True, f"{first}; granted RLIMIT_RTPRIO {limit}"
        except OSError:
            pass
    return False, f"{first} (no CAP_SYS_NICE, RLIMIT_RTPRIO {limit})"


def _set_best_nice(nice: int) -> int:
    """The lowest nice value from ``nice`` up to 0 the kernel grants (per thread on Linux)."""
    for value in range(min(nice, 0), 1):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, value)
            return value
        except OSError:
            continue
    return int(os.getpriority(os.PRIO_PROCESS, 0))


def apply_for(control: Any) -> Scheduling:
    """:func:`apply_scheduling` for the control loop's thread, with a
    :class:`~controller.core.config.ControlConfig`'s keys; threads it starts later run at
    normal priority (``inherit=False``)."""
    return apply_scheduling(
        policy=control.rt_policy,
        priority=control.rt_priority,
        cpu=control.rt_cpu,
        lock_memory=control.rt_lock_memory,
        fallback_nice=control.rt_fallback_nice,
        inherit=False,
    )


def adaptation_priority(control: Any) -> int | None:
    """The adaptation process's SCHED_FIFO priority (None: the loop is not asked real-time)."""
    if control.rt_policy != "fifo":
        return None
    return max(1, int(control.rt_priority) - ADAPTATION_BELOW_LOOP)


def promote_above(priority: int, tid: int = 0) -> bool:
    """Run thread ``tid`` (0: the calling one) at ``SCHED_FIFO`` one above ``priority``,
    on every core: the threads a real-time loop relies on (the E-STOP relay, the
    heartbeat) must preempt the loop, never wait for it to give up its core. Unpinned, so
    they run on whichever core is free. False where the kernel refuses (they then run at
    the policy they have; the loop sleeps every tick, so they wait at most one tick)."""
    top = os.sched_get_priority_max(os.SCHED_FIFO)
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(min(priority + 1, top)))
    except OSError:
        return False
    with contextlib.suppress(OSError):
        os.sched_setaffinity(tid, range(os.cpu_count() or 1))
    return True


#: Threads taken off the real-time policy on purpose (a runaway loop): never lifted again.
_demoted: set[int] = set()


def demote(tid: int) -> None:
    """Take thread ``tid`` off the real-time policy (normal priority, nice 0)."""
    _demoted.add(tid)
    with contextlib.suppress(OSError):
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def lift_workers(priority: int) -> int:
    """Run every normal-priority thread of this process at SCHED_FIFO ``priority - 1``:
    below the loop (which preempts them at once), above all normal work. Returns how many
    were lifted.

    The loop's threads start at normal priority (``inherit=False``), so none can keep the
    loop off its core; but one that holds the GIL must not wait behind the machine's
    normal work either, or the loop waits for the GIL as long (priority inversion: the
    recorder's writer, preempted by a CPU hog while holding it). The controller's
    heartbeat calls this twice a second; threads a runaway guard demoted stay demoted."""
    lifted = 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return 0
    below = os.sched_param(max(1, priority - 1))
    for tid in tids:
        if tid in _demoted:
            continue
        try:
            if policy_of(tid) == os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_FIFO, below)
                lifted += 1
        except OSError:
            continue
    return lifted


#: A quiet loop whose thread ran at least this share of the quiet time is spinning (a
#: stopped one ran microseconds; a spinning one at normal priority on a shared core
#: still gets far more than a tenth).
RUNAWAY_CPU_SHARE = 0.1


class RunawayGuard:
    """Ends a loop that has not slept for longer than ``limit_s`` (module doc).

    The loop calls :meth:`slept` each time it gives up its core (the deadline waiter's
    sleep). The guard thread runs one real-time priority above the thread that started
    it (so a spinning loop on the same core cannot keep it out) and looks every
    ``limit_s / 4``. On a trip it calls ``on_trip(reason)`` (latch zero torque, fault the
    loop), demotes the loop's thread, and if :meth:`stop` is not called within
    ``grace_s``, calls ``on_stuck`` (default: end the process, exit status 70).
    It also measures the loop thread's share of its core (``cpu_share``).

    A loop that has not slept is a runaway only if it *ran*: the loop thread's CPU time
    since its last sleep (its own thread clock, read from the guard's thread) must be at
    least :data:`RUNAWAY_CPU_SHARE` of the quiet time. A process stopped with SIGSTOP
    (or a thread blocked in a call) used none; it is the stall checks' business, never
    named ``runaway`` (a 2 s SIGSTOP once was).
    """

    def __init__(
        self,
        limit_s: float,
        on_trip: Callable[[str], None],
        *,
        grace_s: float = 1.0,
        on_stuck: Callable[[], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(limit_s) and limit_s > 0):
            raise ValueError(f"runaway limit must be > 0 s, got {limit_s!r}")
        self.limit_s, self.grace_s = limit_s, grace_s
        self.on_trip = on_trip
        self.on_stuck = on_stuck or (lambda: os._exit(70))
        self.clock = clock
        self.tripped: str | None = None
        self._last_sleep = clock()
        self._done = threading.Event()
        self._tid = threading.get_native_id()
        # The loop's real-time priority, read in its own thread (the guard's thread does
        # not inherit it: apply_for's threads start at normal priority).
        self._above = os.sched_getparam(0).sched_priority if policy_of(0) == os.SCHED_FIFO else None
        self._cpu0 = time.thread_time()
        self._cpu_clock = time.pthread_getcpuclockid(threading.get_ident())
        self._cpu_at_sleep = self._cpu0
        #: Quiet spells past the limit in which the loop did not run (stopped, blocked).
        self.stopped_spells = 0
        self._t0 = clock()
        self._cpu_s: float | None = None
        self._thread: threading.Thread | None = None

    def slept(self) -> None:
        """Called by the loop's thread each time it gave up its core."""
        self._last_sleep = self.clock()
        self._cpu_at_sleep = time.thread_time()

    def _loop_ran_s(self) -> float:
        """CPU seconds the loop thread has used since its last sleep."""
        try:
            return time.clock_gettime(self._cpu_clock) - self._cpu_at_sleep
        except OSError:  # the thread is gone: it is not spinning
            return 0.0

    def start(self) -> RunawayGuard:
        self._thread = threading.Thread(target=self._watch, name="runaway-guard", daemon=True)
        self._thread.start()
        return self

    def _watch(self) -> None:
        if self._above is not None:
            promote_above(self._above)  # else the loop is not real-time: it cannot keep us out
        while not self._done.wait(self.limit_s / 4):
            quiet = self.clock() - self._last_sleep
            if quiet <= self.limit_s:
                continue
            if self._loop_ran_s() < RUNAWAY_CPU_SHARE * quiet:
                self.stopped_spells += 1  # stopped or blocked, not spinning
                self._last_sleep = self.clock()  # judged again a whole limit from now
                self._cpu_at_sleep = time.clock_gettime(self._cpu_clock)
                continue
            self.tripped = f"runaway: the loop did not sleep for {quiet:.2f} s"
            demote(self._tid)
            self.on_trip(self.tripped)
            if not self._done.wait(self.grace_s):
                self.on_stuck()
            return

    def stop(self) -> dict[str, Any]:
        """End the guard; the loop thread's share of its core while guarded."""
        wall = max(self.clock() - self._t0, 1e-9)
        cpu = time.thread_time() - self._cpu0 if threading.get_native_id() == self._tid else None
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        return {
            "cpu_share": round(cpu / wall, 4) if cpu is not None else None,
            "limit_s": self.limit_s,
            "tripped": self.tripped,
            "stopped_spells": self.stopped_spells,
            "rt_throttling": rt_throttling(),
        }


def observed_scheduling(pid: int | None) -> dict[str, Any] | None:
    """:func:`observe` of another process as a dict (None: no such process)."""
    if not pid:
        return None
    try:
        got = observe(pid)
        return got.as_dict() | {"line": got.line()}
    except OSError:
        return None
