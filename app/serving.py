"""How uvicorn serves the clinic server: a flood is shed, a service manager can stop it.

- :class:`ShedH11Protocol` - uvicorn's HTTP protocol with a cap on the connections of each
  port (:data:`MAX_CONNECTIONS`, WebSockets included; one over the cap is closed at once)
  and a header timeout (:data:`HEADER_TIMEOUT_S`: a connection that has not sent a whole
  request head by then is closed). uvicorn itself times out only idle keep-alive
  connections after a response (``timeout_keep_alive``), so 1,100 connections that never
  send a byte held 1,100 descriptors for good and starved the E-STOP of a server at a
  soft limit of 1,024. The listen backlog (:data:`ACCEPT_BACKLOG`) bounds each accept
  burst. ``limit_concurrency`` is not used: it answers 503 to requests but
  still accepts (and holds) every connection, and counts both ports together.
- :class:`ManagedServer` - stopped the way systemd and ``timeout`` stop a service:
  SIGTERM or SIGINT (to the server alone or to its whole process group) starts the
  graceful stop (a running trial fades, its recording is finished, its outcome stored);
  a second signal, or :data:`STOP_DEADLINE_S` passing, forces it (E-STOP latched, every
  child killed, exit status 1). uvicorn's own handler forces only on a second SIGINT and
  re-raises the signal after its stop, which killed the process before its last
  clean-up; here the process exits 0 after a graceful stop.
- :class:`RepeatFilter` - the same error is logged once per :data:`REPEAT_INTERVAL_S`
  with a count of those left out, never in a loop (a descriptor flood once wrote 169,973
  lines of ``OSError: [Errno 24]`` in 40 s).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import signal
import threading
import time
from collections.abc import Callable, Generator, Iterable
from types import FrameType
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("hipexo.serving")

#: Connections at once per port (API, dashboard), WebSockets included. The page holds 1
#: WebSocket per tab; 50 tabs were served well within it. At a soft limit of 1,024 both
#: ports full (a dashboard WebSocket costs 3 descriptors: the client's, the gate's to
#: viser and viser's) leave ~300 descriptors for the runtime, the database and files.
MAX_CONNECTIONS = 128
#: The listen backlog, which is also how many connections asyncio accepts in one burst
#: before any of them is seen by :class:`ShedH11Protocol` (uvicorn's default, 2,048,
#: accepted a flood into EMFILE before the cap could close one).
ACCEPT_BACKLOG = 64
#: A connection must have sent a whole request head within this many seconds.
HEADER_TIMEOUT_S = 5.0
#: After the first signal, the stop is forced if it has not ended by then (< 10 s).
STOP_DEADLINE_S = 8.5
#: The same error is logged at most once per interval.
REPEAT_INTERVAL_S = 10.0


class RepeatFilter(logging.Filter):
    """Let a record through unless one like it (same logger, level, message shape and
    exception) went through less than ``interval_s`` ago; the next one through says how
    many were left out."""

    def __init__(self, interval_s: float = REPEAT_INTERVAL_S) -> None:
        super().__init__()
        self.interval_s = interval_s
        self._seen: dict[tuple[Any, ...], tuple[float, int]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _key(record: logging.LogRecord) -> tuple[Any, ...]:
        # The message as written (arguments in): two warnings of one template with other
        # words are two shapes; numbers (descriptors, ports, counts) do not make a new one.
        try:
            text = record.getMessage()
        except Exception:  # a record whose arguments do not fit its template
            text = str(record.msg)
        first = text.split("\n", 1)[0]
        exc = record.exc_info[1] if record.exc_info else None
        return (
            record.name,
            record.levelno,
            re.sub(r"\d+", "#", first)[:120],
            type(exc).__name__ if exc is not None else None,
            getattr(exc, "errno", None),
        )

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True  # access lines and info are not errors in a loop
        key, now = self._key(record), time.monotonic()
        with self._lock:
            last, left_out = self._seen.get(key, (-float("inf"), 0))
            if now - last < self.interval_s:
                self._seen[key] = (last, left_out + 1)
                return False
            self._seen[key] = (now, 0)
            if len(self._seen) > 1000:  # bounded: forget the oldest shapes
                for old in sorted(self._seen, key=lambda k: self._seen[k][0])[:500]:
                    del self._seen[old]
        if left_out:
            record.msg = f"{record.msg} ({left_out} more like this in the last {now - last:.0f} s)"
        return True


def limit_repeats(
    loggers: Iterable[str] = ("", "uvicorn", "uvicorn.error", "uvicorn.access"),
) -> None:
    """One :class:`RepeatFilter` on every handler of ``loggers`` and on the last-resort
    handler (where the warnings of loggers without a handler, asyncio's among them, go)."""
    rate = RepeatFilter()
    handlers = {h for name in loggers for h in logging.getLogger(name).handlers}
    if logging.lastResort is not None:
        handlers.add(logging.lastResort)
    for handler in handlers:
        if not any(isinstance(f, RepeatFilter) for f in handler.filters):
            handler.addFilter(rate)


class ShedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a per-port connection cap and a header timeout."""

    max_connections = MAX_CONNECTIONS
    header_timeout_s = HEADER_TIMEOUT_S
    _shed = logging.getLogger("hipexo.serving.shed")

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        port = self.server[1] if self.server else None
        same = sum(1 for c in self.connections if getattr(c, "server", None) == self.server)
        if same > self.max_connections:
            self._shed.warning(
                "port %s: over %d connections at once; new ones are closed until some end",
                port,
                self.max_connections,
            )
            transport.abort()
            return
        self._header_timer: asyncio.TimerHandle | None = self.loop.call_later(
            self.header_timeout_s, self._no_header
        )

    def _no_header(self) -> None:
        # A WebSocket upgrade hands the transport to another protocol before any cycle.
        upgraded = self.transport.get_protocol() is not self
        if self.cycle is None and not upgraded and not self.transport.is_closing():
            self._shed.warning(
                "connections that sent no request within %.0f s are closed", self.header_timeout_s
            )
            self.transport.abort()

    def connection_lost(self, exc: Exception | None) -> None:
        timer = getattr(self, "_header_timer", None)
        if timer is not None:
            timer.cancel()
        super().connection_lost(exc)


class ManagedServer(uvicorn.Server):
    """uvicorn's server, stopped by signals as a service manager sends them (see the
    module docstring). ``force(reason)`` ends the process (it does not return)."""

    def __init__(
        self,
        config: uvicorn.Config,
        force: Callable[[str], None],
        deadline_s: float = STOP_DEADLINE_S,
    ) -> None:
        super().__init__(config)
        self._force = force
        self._deadline_s = deadline_s
        self._stopping = threading.Event()
        self._forced = threading.Event()
        self._why = ""
        # Started now, not in a signal handler: a handler only sets events.
        threading.Thread(target=self._watch, name="stop-deadline", daemon=True).start()

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        name = signal.Signals(sig).name
        if self.should_exit:
            self._why = f"a second {name} during the stop"
            self._forced.set()
            return
        self.should_exit = True
        self._why = f"{name}: the stop took over {self._deadline_s:.1f} s"
        self._stopping.set()

    def _watch(self) -> None:
        self._stopping.wait()
        print(
            "hipexo serve: stopping (a running trial is faded and recorded); "
            "a second signal forces it",
            flush=True,
        )
        self._forced.wait(self._deadline_s)
        self._force(self._why)

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        handled = (signal.SIGINT, signal.SIGTERM)
        original = {sig: signal.signal(sig, self.handle_exit) for sig in handled}
        try:
            yield
        finally:
            # Kept until the process ends: a signal during the last clean-up still forces.
            del original
