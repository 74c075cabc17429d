"""Real-time service: granted where the kernel allows it, a named fallback where it does
not, and the runaway guard that ends a loop which never sleeps with zero torque."""

from __future__ import annotations

import ctypes
import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import pytest

from controller.core.config import REPO_ROOT, ConfigError, config_from_dict
from controller.runtime.realtime import RunawayGuard, observe

PR_CAPBSET_DROP, CAP_IPC_LOCK, CAP_SYS_NICE = 24, 14, 23

_CHILD = """
import json, sys
from controller.runtime.realtime import apply_scheduling, observe
got = apply_scheduling(sys.argv[1], int(sys.argv[2]), cpu=int(sys.argv[3]))
back = observe(0)
print(json.dumps({"got": got.as_dict(), "line": got.line(), "back": back.as_dict()}))
"""


def _child(
    policy: str = "fifo", priority: int = 80, cpu: int = -1, refuse: bool = False
) -> dict[str, Any]:
    """apply_scheduling in a fresh process (so this one keeps its own policy); with
    ``refuse``, the child has RLIMIT_RTPRIO 0 and no capabilities (not root)."""

    def drop() -> None:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (65536, 65536))
        # What ``capsh --drop=cap_sys_nice,cap_ipc_lock`` does: out of the bounding set,
        # so not even root has them after exec (a non-root child has none anyway).
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in (CAP_SYS_NICE, CAP_IPC_LOCK):
            libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0)

    res = subprocess.run(
        [sys.executable, "-c", _CHILD, policy, str(priority), str(cpu)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
        preexec_fn=drop if refuse else None,
    )
    assert res.returncode == 0, res.stderr
    out: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def _rt_allowed() -> bool:
    try:
        pid = os.fork()
    except OSError:
        return False
    if pid == 0:  # pragma: no cover - the child
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os._exit(0)
        except OSError:
            os._exit(1)
    return os.waitpid(pid, 0)[1] == 0


def test_fifo_is_granted_where_allowed_and_read_back_from_the_kernel() -> None:
    r = _child("fifo", 80, -1)
    got, back = r["got"], r["back"]
    assert got["policy"] == back["policy"] and got["priority"] == back["priority"]
    if _rt_allowed():
        assert got["policy"] == "fifo" and got["priority"] == 80 and got["reason"] is None
        assert "SCHED_FIFO priority 80" in r["line"]
    else:
        assert got["policy"] == "other" and "SCHED_FIFO 80" in got["reason"]
    cores = sorted(os.sched_getaffinity(0))
    assert got["cpu"] == (cores[-1] if len(cores) > 1 else None)


def test_the_configured_core_and_priority_are_what_the_child_gets() -> None:
    cores = sorted(os.sched_getaffinity(0))
    r = _child("fifo", 42, cores[0])
    if len(cores) > 1:
        assert r["got"]["cpu"] == cores[0]
    if _rt_allowed():
        assert r["got"]["priority"] == 42


def test_refused_real_time_falls_back_to_normal_priority_and_says_why() -> None:
    r = _child("fifo", 80, -1, refuse=True)
    got = r["got"]
    assert got["policy"] == "other" and got["requested"] == "fifo"
    assert -10 <= got["priority"] <= 0  # the best nice value granted
    assert "SCHED_FIFO 80" in got["reason"] and "RLIMIT_RTPRIO 0" in got["reason"]
    assert got["locked"] is False and "mlockall" in got["reason"]
    assert "real-time refused" in r["line"] and "normal priority" in r["line"]


def test_observe_reads_another_process() -> None:
    me = observe(os.getpid())
    assert me.policy in ("other", "fifo", "rr", "batch", "idle")


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("rt_priority", 99, "1..98"),
        ("rt_policy", "deadline", "'fifo' or 'other'"),
        ("rt_cpu", -2, "core index"),
        ("runaway_limit_s", 0.01, "at least five periods"),
        ("rt_fallback_nice", 5, "-20..0"),
    ],
)
def test_bad_realtime_settings_are_named(key: str, value: object, says: str) -> None:
    with pytest.raises(ConfigError, match=f"control.{key}") as err:
        config_from_dict({"control": {key: value}})
    assert says in str(err.value)


def test_guard_trips_on_a_loop_that_never_sleeps() -> None:
    tripped: list[str] = []
    stuck = threading.Event()
    guard = RunawayGuard(0.05, tripped.append, grace_s=0.2, on_stuck=stuck.set).start()
    for _ in range(3):  # a loop that sleeps each tick is left alone
        time.sleep(0.02)
        guard.slept()
    assert not tripped
    t0 = time.monotonic()
    while not stuck.is_set() and time.monotonic() - t0 < 5.0:
        pass  # spins (at normal priority in this test) until the guard gives up on it
    report = guard.stop()
    assert tripped and tripped[0].startswith("runaway")
    assert stuck.is_set()  # it did not end within the grace period: the process would end
    assert report["tripped"] == tripped[0]
    assert report["cpu_share"] is not None and 0 < report["cpu_share"] <= 1.05


def test_a_loop_that_is_stopped_not_spinning_is_never_a_runaway() -> None:
    """The loop's thread blocked (as a SIGSTOPped process is: no CPU used) for six times
    the limit: no trip; then spinning for as long, a trip."""
    tripped: list[str] = []
    stuck = threading.Event()
    done = threading.Event()
    out: dict[str, Any] = {}

    def loop() -> None:
        guard = RunawayGuard(0.05, tripped.append, grace_s=0.2, on_stuck=stuck.set).start()
        guard.slept()
        time.sleep(0.3)  # blocked, not running
        out["after_block"] = list(tripped)
        out["spells"] = guard.stopped_spells
        guard.slept()
        t0 = time.monotonic()
        while not tripped and time.monotonic() - t0 < 5.0:
            pass  # spinning
        out["report"] = guard.stop()
        done.set()

    threading.Thread(target=loop, daemon=True).start()
    assert done.wait(10.0)
    assert out["after_block"] == [] and out["spells"] >= 1, out
    assert tripped and tripped[0].startswith("runaway"), out
    assert out["report"]["stopped_spells"] >= 1


_SPIN = """
import json, math, sys, threading, time
from controller.runtime import realtime
from controller.core.config import load_config
from controller.runtime.controller_process import load_estimators, run_guarded
from controller.control.loop import ControlLoop, LoopSpec
from controller.core.messages import Reading
from controller.core.tables import HeelStrikeSource
from controller.core.spec import TrialSpec
from controller.core.tasks import Task
from controller.control.torque import TorqueProfiles

cfg = load_config()
sched = realtime.apply_for(cfg.control)

class SpinningExo:
    # Walks a sine; at tick 200 a read busy-waits (a spinning bug) on the RT core.
    def __init__(self):
        self.k, self.sent, self.estopped, self.tripped_at = 0, [], False, None
    def read(self):
        self.k += 1
        if self.k == 100:
            print("ticking", flush=True)  # a test may stop the process from here on
        if self.k == 200:
            t0 = time.monotonic()
            while time.monotonic() - t0 < float(sys.argv[2]):
                pass
        a = 20.0 * math.sin(self.k / 16.0)
        return Reading((a, -a), (0.0, 0.0), (self.k % 110 == 0, self.k % 110 == 55))
    def send(self, torque):
        self.sent.append((self.k, torque, self.estopped))
    def estop(self):
        self.estopped, self.tripped_at = True, self.k
    def exit(self):
        pass

exo = SpinningExo()
profiles = TorqueProfiles.load(
    cfg.resolve(cfg.paths.torque_profiles_dir), cfg.control.torque_limit_nm
)
trial = TrialSpec(
    Task.LG, 1.0, adapt=False, heel_strikes=HeelStrikeSource.FORCE_PLATE, assist_gating=False
)
spec = LoopSpec(trial, 5.0, task_label="LG 1.0")
loop = ControlLoop(cfg, spec, exo, load_estimators(cfg), profiles)
summary = run_guarded(
    loop, threading.Event(), float(sys.argv[1]), estop_exo=exo.estop, after_stop=exo.exit
)
after = [t for k, t, est in exo.sent if est]
print(json.dumps({
    "scheduling": sched.as_dict(),
    "fault": summary["fault"],
    "guard": summary["loop"]["runaway_guard"],
    "ticks": summary["loop"]["ticks"],
    "max_sent_before": max(max(abs(a), abs(b)) for k, (a, b), est in exo.sent if not est),
    "after_trip": after,
    "policy_after": realtime.observe(0).policy,
}))
"""


def _spin(limit_s: float, spin_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _SPIN, str(limit_s), str(spin_s)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
    )


def test_a_spinning_loop_is_ended_by_the_guard_with_zero_torque() -> None:
    """The real loop, at the configured real-time policy where granted, under
    ``run_guarded``: a tick that spins past the limit latches zero torque, takes the loop
    off the real-time policy and ends the trial with the fault ``runaway``."""
    res = _spin(limit_s=0.1, spin_s=0.5)
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["fault"].startswith("runaway: the loop did not sleep")
    assert r["guard"]["tripped"] == r["fault"]
    assert 195 <= r["ticks"] < 260  # ended right after the spinning tick, not at 5 s
    assert r["max_sent_before"] > 0.5  # it was assisting before the trip
    assert r["after_trip"] and all(t == [0.0, 0.0] for t in r["after_trip"])
    assert r["policy_after"] == "other"  # demoted: the machine is not starved
    assert r["guard"]["rt_throttling"]["runtime_us"] is not None


def test_a_sigstopped_loop_is_a_stall_never_a_runaway() -> None:
    """The real guarded loop's process stopped (SIGSTOP) for five times the runaway
    limit: its thread used no CPU meanwhile, so the guard names no runaway (the loop's
    own stall check ends the trial instead)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _SPIN, "0.1", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO_ROOT,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ticking"
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGCONT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    r = json.loads(out.strip().splitlines()[-1])
    assert r["guard"]["tripped"] is None, r
    assert not (r["fault"] or "").startswith("runaway"), r["fault"]
    # Whether the guard woke before the loop's first sleep after SIGCONT is a race (it
    # named the stop a runaway 1 time in 3 before): the thread-level test above is the
    # deterministic one.


def test_a_loop_that_spins_on_ends_its_process() -> None:
    """A spin that outlasts the guard's grace period (1 s): the process ends (exit 70),
    as the runtime's dead-controller path expects; the motors' watchdog zeroes torque."""
    t0 = time.monotonic()
    res = _spin(limit_s=0.1, spin_s=60.0)
    assert res.returncode == 70
    assert time.monotonic() - t0 < 50.0  # long before the spin would have ended


_HELPERS = """
import json, os, threading, time
from multiprocessing import Value
from controller.runtime import controller_process as cp
from controller.runtime.realtime import apply_scheduling


def sched(tid):
    return {
        "fifo": (os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK) == os.SCHED_FIFO,
        "priority": os.sched_getparam(tid).sched_priority,
        "cpus": sorted(os.sched_getaffinity(tid)),
    }


beat = Value("d", 0.0, lock=False)
heartbeat = cp.start_heartbeat(beat)
got = apply_scheduling("fifo", 80, cpu=-1, inherit=False)  # as the controller's loop
cp._promote_helpers(got)
plain = threading.Thread(target=time.sleep, args=(3.0,))  # a recorder, a queue feeder
plain.start()
started = sched(plain.native_id)


class Exo:
    def estop(self) -> None: ...


done, estop = threading.Event(), threading.Event()
relay = threading.Thread(target=cp._relay_estop, args=(estop, Exo(), done))
relay.start()
time.sleep(1.0)  # the heartbeat lifts normal threads twice a second
print(json.dumps({"loop": sched(0), "heartbeat": sched(heartbeat.native_id),
                  "relay": sched(relay.native_id), "plain_at_start": started,
                  "plain": sched(plain.native_id)}))
done.set()
relay.join()
"""


def test_the_estop_relay_and_heartbeat_preempt_a_real_time_loop() -> None:
    """At SCHED_FIFO the loop's helpers run one priority above it on any core: a long tick
    neither delays an E-STOP nor makes a healthy controller look hung."""
    res = subprocess.run(
        [sys.executable, "-c", _HELPERS],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
    )
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    if not _rt_allowed():
        pytest.skip("real-time scheduling is refused on this machine")
    cores = sorted(os.sched_getaffinity(0))
    assert got["loop"]["fifo"] and got["loop"]["priority"] == 80
    for helper in ("heartbeat", "relay"):
        assert got[helper]["fifo"] and got[helper]["priority"] == 81, (helper, got)
        assert got[helper]["cpus"] == cores, (helper, got)
    # Any other thread the loop's thread starts runs below it: never at the loop's own
    # SCHED_FIFO priority (it would hold the loop's core until it blocked), and soon above
    # normal work (it may hold the GIL the loop needs).
    assert not got["plain_at_start"]["fifo"], got
    assert got["plain"]["fifo"] and got["plain"]["priority"] == 79, got
