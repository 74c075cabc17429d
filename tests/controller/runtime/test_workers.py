"""The worker-process helper: first message, a process that exits or ignores SIGTERM,
and the child's parent checks."""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from typing import Any

import pytest

from controller.runtime.workers import NotReady, WorkerProcess, parent_alive, watch_parent

CTX = multiprocessing.get_context("spawn")


def _ready_then_wait(q: Any, stop: Any) -> None:
    q.put("noise")
    q.put("ready")
    stop.wait(30)


def _exit_with(code: int) -> None:
    os._exit(code)


def _ignore_sigterm(q: Any) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    q.put("ready")
    time.sleep(60)


def test_wait_for_passes_over_other_messages_and_stop_ends_the_process() -> None:
    q, stop = CTX.Queue(), CTX.Event()
    w = WorkerProcess(CTX, _ready_then_wait, (q, stop), "test-worker").start()
    assert w.wait_for(q, 30.0, 0.05, accept=lambda m: m == "ready") == "ready"
    assert w.is_alive() and w.pid is not None
    assert w.stop(stop, 10.0) == 0
    assert not w.is_alive()


def test_a_worker_that_exits_while_loading_is_not_ready() -> None:
    w = WorkerProcess(CTX, _exit_with, (3,), "test-worker").start()
    with pytest.raises(NotReady) as err:
        w.wait_for(CTX.Queue(), 30.0, 0.05)
    assert err.value.cause == "exited" and err.value.exitcode == 3


def test_waiting_gives_up_when_cancelled() -> None:
    q, stop = CTX.Queue(), CTX.Event()
    w = WorkerProcess(CTX, _ready_then_wait, (CTX.Queue(), stop), "test-worker").start()
    try:
        with pytest.raises(NotReady) as err:
            w.wait_for(q, 30.0, 0.05, cancelled=lambda: True)
        assert err.value.cause == "cancelled"
    finally:
        w.stop(stop, 10.0)


def test_a_process_that_ignores_sigterm_dies_of_sigkill_after_the_grace() -> None:
    q = CTX.Queue()
    w = WorkerProcess(CTX, _ignore_sigterm, (q,), "test-worker").start()
    w.wait_for(q, 30.0, 0.05)
    t0 = time.monotonic()
    w.end(grace_s=0.2)
    assert not w.is_alive() and w.exitcode == -signal.SIGKILL
    assert time.monotonic() - t0 < 3.0


def test_parent_checks() -> None:
    assert parent_alive(None) and parent_alive(os.getppid())
    assert not parent_alive(os.getppid() + 1_000_000)
    stop = threading.Event()
    t = watch_parent(os.getppid() + 1_000_000, stop, 0.01)
    assert stop.wait(2.0)
    t.join(1.0)
    assert not t.is_alive()
