"""Worker processes: spawned, waited for, watched, ended - one way for every process here.

The runtime's controller and adaptation processes, the simulated exoskeleton's device
processes and the canary are all the same kind of child: spawned (nothing inherited),
ready once a first message (or event) says so, ended with a polite request first and
signals after. This module is that life cycle, written once:

- :class:`WorkerProcess` - a spawned daemon process with :meth:`~WorkerProcess.wait_for`
  (its first message, while watching that it lives), :meth:`~WorkerProcess.stop` (ask,
  wait, then end) and :meth:`~WorkerProcess.end` (SIGTERM, then SIGKILL after a grace: a
  process stopped with SIGSTOP only dies of SIGKILL).
- :func:`parent_alive` / :func:`watch_parent` - the child's side: a process whose parent
  died is adopted (``os.getppid()`` changes), so a child compares it with the pid its
  parent passed (the parent's own pid, taken before the spawn: a parent that died while
  the child was still starting leaves ``getppid()`` already pointing at the adopter).
- :class:`Heartbeat` - the parent's view of a child's heartbeat (a shared double the
  child writes ``time.monotonic()`` into; see ``controller_process.start_heartbeat``).

Scheduling (SCHED_FIFO priorities, pinning) stays with each process's own code and
``controller/runtime/realtime.py``; nothing here changes a process's scheduling or timing.
Every child starts with :data:`CHILD_ENV` in its environment (BLAS and OpenMP at one
thread): read once when NumPy loads OpenBLAS, before any code of the child runs, so it
must be in the environment the child is started with. OpenBLAS starts its thread pool,
a stack and a buffer per thread, as it loads; with the child's memory locked
(``mlockall``) all of it is resident, for 2x80 matrix products that one thread does
faster.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from multiprocessing.context import BaseContext
from typing import Any

#: The environment every worker starts with (module doc); a value the parent already
#: set is kept.
CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_env_lock = threading.Lock()

#: Between SIGTERM and SIGKILL.
KILL_GRACE_S = 0.5
#: How long :meth:`WorkerProcess.end` waits for a SIGKILLed process to be reaped.
REAP_S = 2.0


class NotReady(Exception):
    """A worker gave no first message: ``cause`` is ``exited`` (see ``exitcode``),
    ``timeout`` or ``cancelled``. Callers turn it into a sentence of their own."""

    def __init__(self, cause: str, exitcode: int | None = None) -> None:
        super().__init__(cause if exitcode is None else f"{cause} ({exitcode})")
        self.cause, self.exitcode = cause, exitcode


def ignore_stop_signals() -> None:
    """A worker ignores SIGINT and SIGTERM: its owner ends it (a message, a flag, then
    :meth:`WorkerProcess.end`), and it ends by itself when its owner is gone.

    Ctrl-C in a terminal, ``kill -TERM -- -PGID`` and a systemd stop signal the whole
    process group. A worker that died of that signal at once took the motors' answers
    from a stop that fades the torque, and killed the canary inside a lock the server's
    stop then waited on for good."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def parent_alive(parent_pid: int | None) -> bool:
    """Whether ``parent_pid`` is still this process's parent (None: no parent watched)."""
    return parent_pid is None or os.getppid() == parent_pid


def watch_parent(
    parent_pid: int, stop: Any, period_s: float, name: str = "parent-watch"
) -> threading.Thread:
    """A daemon thread that sets ``stop`` once the parent is gone (even one that was
    killed), looking every ``period_s``; it ends when ``stop`` is set."""

    def run() -> None:
        while not stop.wait(period_s):
            if not parent_alive(parent_pid):
                stop.set()

    t = threading.Thread(target=run, name=name, daemon=True)
    t.start()
    return t


def end_process(proc: Any, grace_s: float = KILL_GRACE_S, reap_s: float = REAP_S) -> None:
    """SIGTERM, then SIGKILL after ``grace_s`` (a stopped process only dies of SIGKILL)."""
    if proc.pid is None or not proc.is_alive():
        return
    with contextlib.suppress(ProcessLookupError):
        os.kill(proc.pid, signal.SIGTERM)
    proc.join(grace_s)
    if proc.is_alive():
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGKILL)
        proc.join(reap_s)


class WorkerProcess:
    """One spawned daemon process (``ctx.Process(target, args, name, daemon=True)``)."""

    def __init__(
        self, ctx: BaseContext, target: Callable[..., Any], args: tuple[Any, ...], name: str
    ) -> None:
        self.name = name
        self.process: Any = ctx.Process(  # type: ignore[attr-defined]
            target=target, args=args, name=name, daemon=True
        )

    def start(self) -> WorkerProcess:
        with _env_lock:
            added = {k: v for k, v in CHILD_ENV.items() if k not in os.environ}
            os.environ.update(added)
            try:
                self.process.start()
            finally:
                for k in added:
                    os.environ.pop(k, None)
        return self

    @property
    def pid(self) -> int | None:
        pid = self.process.pid
        return None if pid is None else int(pid)

    @property
    def exitcode(self) -> int | None:
        code = self.process.exitcode
        return None if code is None else int(code)

    def is_alive(self) -> bool:
        return bool(self.process.is_alive())

    def join(self, timeout: float | None = None) -> None:
        self.process.join(timeout)

    def wait_for(
        self,
        q: Any,
        timeout_s: float,
        poll_s: float,
        *,
        accept: Callable[[Any], bool] = lambda _msg: True,
        cancelled: Callable[[], bool] | None = None,
    ) -> Any:
        """The first message on ``q`` that ``accept`` takes (others are passed over),
        within ``timeout_s``; raises :class:`NotReady` if the process exits first, the
        time is up, or ``cancelled()`` (asked every ``poll_s``) says so."""
        deadline = time.monotonic() + timeout_s
        while True:
            if cancelled is not None and cancelled():
                raise NotReady("cancelled")
            try:
                msg = q.get(timeout=poll_s)
            except queue.Empty:
                if not self.is_alive():
                    raise NotReady("exited", self.exitcode) from None
                if time.monotonic() > deadline:
                    raise NotReady("timeout") from None
                continue
            if accept(msg):
                return msg
            if time.monotonic() > deadline:
                raise NotReady("timeout")

    def end(self, grace_s: float = KILL_GRACE_S, reap_s: float = REAP_S) -> None:
        """SIGTERM, then SIGKILL after ``grace_s``."""
        end_process(self.process, grace_s, reap_s)

    def stop(
        self, shutdown: Any | None, timeout_s: float, grace_s: float = KILL_GRACE_S
    ) -> int | None:
        """Ask it to end (``shutdown.set()``; None: it was asked already), wait up to
        ``timeout_s``, then :meth:`end` it; its exit code."""
        if shutdown is not None:
            shutdown.set()
        self.join(timeout_s)
        self.end(grace_s)
        return self.exitcode


class SharedFlag:
    """A flag shared with child processes that takes no lock.

    A ``multiprocessing.Event`` takes a lock in every ``is_set()``; a process stopped
    (SIGSTOP) or killed while holding it blocks every other process's ``set()`` - the
    E-STOP among them. One shared byte cannot be held. ``wait`` polls every 2 ms.
    """

    def __init__(self, ctx: BaseContext) -> None:
        self._value = ctx.RawValue("b", 0)

    def is_set(self) -> bool:
        return bool(self._value.value)

    def set(self) -> None:
        self._value.value = 1

    def clear(self) -> None:
        self._value.value = 0

    def wait(self, timeout: float | None = None, /) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._value.value:
            left = 0.002 if deadline is None else min(0.002, deadline - time.monotonic())
            if left <= 0:
                return False
            time.sleep(left)
        return True


class Heartbeat:
    """The parent's side of a child's heartbeat: a shared double holding the time
    (``time.monotonic()``) of the child's latest beat."""

    def __init__(self, ctx: BaseContext) -> None:
        self.value: Any = ctx.RawValue("d", 0.0)

    def silent_s(self, now: float | None = None) -> float:
        """Seconds since the latest beat."""
        return (time.monotonic() if now is None else now) - float(self.value.value)
