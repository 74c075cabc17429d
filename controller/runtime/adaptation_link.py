"""The adaptation link: the loop's jobs straight to the adaptation process, its head
updates straight back - never through the runtime.

Each update used to cross the runtime (the server's process) twice, through its relay
threads and two more queue feeders, each hop waiting for that process's interpreter: 2 ms
idle, tens of ms beside CPU hogs, 3.2 s under 200 parallel status requests (README's
bench). Now the controller process listens on a Unix socket of its own
(:class:`ControllerLink`, at an address the runtime names per controller process) and
the current adaptation process connects to it (:class:`AdaptationLink`; the address comes
at its start and with every :class:`~controller.core.messages.ResetAdaptation`):

- the loop puts jobs into an in-process queue (``put_nowait``, no pickling in the tick;
  a full queue drops the job, counted by the loop) and takes head updates from another
  (``get_nowait``); threads of the controller process send and receive, at normal
  priority, lifted just below the loop by its heartbeat (``realtime.lift_workers``);
- the connection that connected last is the current one: a replaced adaptation process
  connects afresh, and the old connection is hung up (a send blocked on a stopped
  process ends then). A socket ends with its process: a receiver reading a message that
  its dying sender never finished gets end-of-file, never waits for ever (a pipe the
  runtime also held open would not end);
- jobs and updates carry the trial's id: a job of an earlier trial still in flight when
  a new one starts is skipped by the adaptation process, and its update by the loop.

The runtime keeps the control, snapshot and readiness queues (nothing of them is on an
update's way).
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import socket
import threading
import time
from dataclasses import replace
from multiprocessing import AuthenticationError, current_process
from multiprocessing.connection import Client, Connection, Listener
from typing import Any

from controller.core.messages import AdaptationJob, HeadUpdate

log = logging.getLogger(__name__)
#: The loop's queues: jobs out (an update every ~1.5 s per side), updates in.
JOBS_MAX = 8
RESULTS_MAX = 64
#: How often an adaptation process without a connection tries to connect.
RECONNECT_S = 0.2


def _hang_up(conn: Connection) -> None:
    """Close ``conn`` so that a thread blocked sending or receiving on it returns (a
    shutdown through a duplicate of its socket: closing alone does not wake it)."""
    with contextlib.suppress(OSError, ValueError):
        s = socket.socket(fileno=os.dup(conn.fileno()))
        with contextlib.suppress(OSError):
            s.shutdown(socket.SHUT_RDWR)
        s.close()
    with contextlib.suppress(OSError):
        conn.close()


class ControllerLink:
    """The controller process's end (module doc): ``jobs`` and ``results`` are the
    loop's queues."""

    def __init__(self, address: str, authkey: bytes | None = None) -> None:
        self.address = address
        self.jobs: queue.Queue[AdaptationJob] = queue.Queue(maxsize=JOBS_MAX)
        self.results: queue.Queue[HeadUpdate] = queue.Queue(maxsize=RESULTS_MAX)
        key = authkey if authkey is not None else bytes(current_process().authkey)
        self._listener = Listener(address, family="AF_UNIX", authkey=key)
        self._lock = threading.Lock()
        self._conn: Connection | None = None
        self._closed = threading.Event()
        #: Jobs no adaptation process was connected for, or whose send failed.
        self.unsent = 0
        for target, name in ((self._accept, "adapt-accept"), (self._send, "adapt-send")):
            threading.Thread(target=target, name=name, daemon=True).start()

    @property
    def connected(self) -> bool:
        with self._lock:
            return self._conn is not None

    def drain(self) -> None:
        """Forget the jobs not sent and the updates not taken (a new trial starts)."""
        for q in (self.jobs, self.results):
            with contextlib.suppress(queue.Empty):
                while True:
                    q.get_nowait()

    def close(self) -> None:
        self._closed.set()
        with contextlib.suppress(queue.Full):
            self.jobs.put_nowait(None)  # type: ignore[arg-type]  # wakes the sender
        with contextlib.suppress(OSError):
            self._listener.close()
        with self._lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            _hang_up(conn)

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                conn = self._listener.accept()
            except AuthenticationError:
                continue
            except OSError:
                if self._closed.is_set():
                    return
                time.sleep(RECONNECT_S)
                continue
            with self._lock:
                old, self._conn = self._conn, conn
            if old is not None:
                _hang_up(old)
            threading.Thread(
                target=self._receive, args=(conn,), name="adapt-receive", daemon=True
            ).start()

    def _receive(self, conn: Connection) -> None:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError, ValueError, TypeError, AttributeError):
                break
            except Exception:  # a message that does not unpickle: the link is broken
                log.exception("adaptation link: a message that could not be read")
                break
            if isinstance(msg, HeadUpdate):
                if msg.stages is not None:
                    stamped = replace(msg.stages, result_link_s=time.monotonic())
                    msg = replace(msg, stages=stamped)
                with contextlib.suppress(queue.Full):
                    self.results.put_nowait(msg)
        with self._lock:
            if self._conn is conn:
                self._conn = None
        _hang_up(conn)

    def _send(self) -> None:
        while not self._closed.is_set():
            job = self.jobs.get()
            if not isinstance(job, AdaptationJob):
                continue
            with self._lock:
                conn = self._conn
            if conn is None:
                self.unsent += 1
                continue
            try:
                conn.send(replace(job, t_link_s=time.monotonic()))
            except (OSError, ValueError):
                self.unsent += 1
                with self._lock:
                    if self._conn is conn:
                        self._conn = None
                _hang_up(conn)


class AdaptationLink:
    """The adaptation process's end (module doc): jobs in, head updates out."""

    def __init__(self, address: str | None = None, authkey: bytes | None = None) -> None:
        self._key = authkey if authkey is not None else bytes(current_process().authkey)
        self.address = address
        self.conn: Connection | None = None
        self._tried_at = -float("inf")

    def connect(self, address: str | None) -> None:
        """Use ``address`` from now on (a new controller process); None: keep the one."""
        if address is None or address == self.address:
            return
        self.address = address
        self._drop()

    def _drop(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
        self.conn = None

    def _ensure(self) -> bool:
        if self.conn is not None:
            return True
        now = time.monotonic()
        if self.address is None or now - self._tried_at < RECONNECT_S:
            return False
        self._tried_at = now
        try:
            self.conn = Client(self.address, family="AF_UNIX", authkey=self._key)
        except (OSError, EOFError, AuthenticationError):
            self.conn = None
        return self.conn is not None

    def get(self, block: bool = True, timeout: float | None = None) -> Any:
        """The next job within ``timeout`` s; :class:`queue.Empty` if none came (or no
        controller process is connected): a queue's ``get`` (never longer than
        :data:`RECONNECT_S` without a timeout)."""
        wait = (timeout if timeout is not None else RECONNECT_S) if block else 0.0
        if not self._ensure():
            time.sleep(wait)
            raise queue.Empty
        assert self.conn is not None
        try:
            if self.conn.poll(wait):
                return self.conn.recv()
        except (EOFError, OSError):
            self._drop()  # the controller process is gone: connect again (a new address)
        raise queue.Empty

    def get_nowait(self) -> Any:
        return self.get(block=False)

    def put(self, obj: Any, block: bool = True, timeout: float | None = None) -> None:
        """Send an update (dropped where no controller process listens)."""
        if self.conn is None:
            return
        try:
            self.conn.send(obj)
        except (OSError, ValueError):
            self._drop()

    def put_nowait(self, obj: Any) -> None:
        self.put(obj, block=False)
