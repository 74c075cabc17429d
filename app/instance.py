"""One server per data dir and per bus, its descriptors, and an E-STOP no flood can reach.

- :func:`hold_data_dir` - an exclusive ``flock`` on ``DIR/hipexo.lock``, held for the
  server's life (and for a ``restore`` or a ``db upgrade`` while it writes). A second
  ``serve``, a ``restore`` into the dir or a ``db upgrade`` is refused with a sentence
  naming the holder's pid before it reads or writes anything of the dir; the kernel lets
  go when the holder ends, however it ends, so a crash leaves nothing to clean up.
- :func:`hold_bus` - the same on the CAN device's channel, for the server's life. Two
  servers of different data dirs must not drive one bus either, so the lock is not in a
  data dir but in ``/run/lock`` (tmpfs, world-writable with the sticky bit on Debian and
  Ubuntu: the FHS place for device locks, emptied at boot), else the temporary folder;
  named for the interface, the channel and the socketcand host and port. The ``virtual``
  interface is in-process (no other process can reach it): not locked.
- :func:`raise_descriptor_limit` - RLIMIT_NOFILE soft to hard at start (a soft limit of
  1,024, the usual default, is what a connection flood exhausted).
- :class:`ControlSocket` / :func:`send_estop` - E-STOP on a local datagram socket
  (``DIR/hipexo.control``, owner-only 0600, its own thread). A datagram socket takes no
  descriptor per request (no accept), so not even a process out of descriptors stops it,
  and no TCP connection reaches it; ``hipexo estop --data-dir DIR`` sends to it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import resource
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from controller.core.config import CanConfig, ConfigError
from controller.core.locks import ExclusiveLock, LockHeld

log = logging.getLogger(__name__)

LOCK_FILE = "hipexo.lock"
CONTROL_SOCKET = "hipexo.control"
#: Where bus locks live (see the module docstring); the temporary folder if not writable.
BUS_LOCK_DIR = Path("/run/lock")


class InUse(ConfigError):
    """The data dir or the bus is held by another process; the message names its pid.

    A :class:`ConfigError`, so the command prints it as one sentence and exits 2."""


def _holder(exc: LockHeld) -> str:
    who = exc.holder or "another process"
    return f"{who} (pid {exc.pid})" if exc.pid is not None else who


def hold_data_dir(data_dir: Path, what: str, refused: str) -> ExclusiveLock:
    """Lock ``data_dir`` (created owner-only if new) for ``what``; :class:`InUse` with
    ``refused`` (what the caller does not do) if another process holds it."""
    if not data_dir.exists():
        data_dir.mkdir(parents=True, mode=0o700)
        data_dir.chmod(0o700)
    try:
        return ExclusiveLock(data_dir / LOCK_FILE, what)
    except LockHeld as exc:
        raise InUse(
            f"the data dir {data_dir} is in use by {_holder(exc)}; {refused}: one server "
            "per data dir (stop that one first, or give another --data-dir)"
        ) from None


def bus_lock_path(can: CanConfig, lock_dir: Path | None = None) -> Path | None:
    """The lock file for the configured bus; None for the in-process ``virtual`` bus."""
    if can.interface == "virtual":
        return None
    parts = [can.interface, can.channel]
    parts += [str(can.options[k]) for k in ("host", "port") if k in can.options]
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", "-".join(parts))
    where = lock_dir or BUS_LOCK_DIR
    if not (where.is_dir() and os.access(where, os.W_OK | os.X_OK)):
        where = Path(tempfile.gettempdir())
    return where / f"hipexo-can-{name}.lock"


def hold_bus(can: CanConfig, what: str, lock_dir: Path | None = None) -> ExclusiveLock | None:
    """Lock the configured CAN channel for ``what``; :class:`InUse` if another holds it."""
    path = bus_lock_path(can, lock_dir)
    if path is None:
        return None
    try:
        return ExclusiveLock(path, what)
    except LockHeld as exc:
        raise InUse(
            f"the CAN bus {can.interface} channel {can.channel} is driven by {_holder(exc)} "
            f"(lock {path}); this server does not start: one server per exoskeleton"
        ) from None


def raise_descriptor_limit() -> str:
    """Raise RLIMIT_NOFILE's soft limit to the hard limit; what was got, in words."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == hard:
        return f"descriptor limit {soft} (already the hard limit)"
    for want in (hard, 1 << 20):  # an unlimited hard limit is capped by fs.nr_open
        if want == resource.RLIM_INFINITY or (hard != resource.RLIM_INFINITY and want > hard):
            continue
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
        except (ValueError, OSError):
            continue
        return f"descriptor limit raised from {soft} to {want} (the hard limit is {hard})"
    return f"descriptor limit {soft}: it could not be raised (hard limit {hard})"


@contextlib.contextmanager
def _address(path: Path) -> Iterator[str]:
    """``path`` as an AF_UNIX address: those are limited to 107 bytes, so a longer one is
    reached through an ``O_PATH`` descriptor of its folder (``/proc/self/fd/N/name``)."""
    if len(os.fsencode(path)) < 100:
        yield str(path)
        return
    fd = os.open(path.parent, os.O_PATH | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        yield f"/proc/self/fd/{fd}/{path.name}"
    finally:
        os.close(fd)


class ControlSocket:
    """``DIR/hipexo.control``: a datagram socket that answers ``estop`` on its own thread.

    ``on_estop()`` (returns the aborted trial's id or None) must not block: it is the
    runtime's E-STOP, which waits for no lock. Each request gets a JSON reply."""

    def __init__(self, data_dir: Path, on_estop: Callable[[str], int | None]) -> None:
        self.path = data_dir / CONTROL_SOCKET
        self.on_estop = on_estop
        # The data dir is ours (its lock is held): a socket file left by a crash is stale.
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        with _address(self.path) as address:
            self._sock.bind(address)
        self.path.chmod(0o600)
        self._sock.settimeout(0.2)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="control-socket", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._closing.is_set():
            try:
                data, peer = self._sock.recvfrom(256)
            except TimeoutError:
                continue
            except OSError:
                if self._closing.is_set():
                    return
                time.sleep(0.05)  # never a busy loop, whatever the error
                continue
            reply = self._answer(data)
            if peer:
                with contextlib.suppress(OSError):
                    self._sock.sendto(json.dumps(reply).encode(), peer)

    def _answer(self, data: bytes) -> dict[str, Any]:
        command, _, who = data.decode(errors="replace").partition(" ")
        if command != "estop":
            return {"ok": False, "error": f"unknown command {command[:20]!r}; accepted: estop"}
        try:
            trial = self.on_estop(who[:64] or "a local process")
        except Exception as exc:  # the latch is set first; say what failed after it
            log.exception("E-STOP from the control socket")
            return {"ok": False, "error": str(exc)}
        log.warning("E-STOP from the control socket (%s); trial %s", who[:64], trial)
        return {"ok": True, "latched": True, "trial": trial}

    def close(self) -> None:
        self._closing.set()
        self._thread.join(2.0)
        self._sock.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


class NoServer(RuntimeError):
    """No server answers on the data dir's control socket; the message says why."""


def send_estop(data_dir: Path, timeout_s: float = 2.0) -> tuple[dict[str, Any], float]:
    """Press E-STOP through ``data_dir``'s control socket: the reply and its round trip
    (ms). Raises :class:`NoServer` if none answers within ``timeout_s``."""
    path = data_dir / CONTROL_SOCKET
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(f"\0hipexo-estop-{os.getpid()}-{time.monotonic_ns()}")  # abstract: no file
        sock.settimeout(timeout_s)
        t0 = time.perf_counter()
        try:
            with _address(path) as address:
                sock.sendto(f"estop pid {os.getpid()}".encode(), address)
            data = sock.recv(4096)
        except FileNotFoundError:
            raise NoServer(f"no hipexo server runs on {data_dir} (no {path})") from None
        except ConnectionRefusedError:
            raise NoServer(
                f"no hipexo server answers on {path} (a server that ended without closing it)"
            ) from None
        except PermissionError:
            raise NoServer(
                f"{path} belongs to another user: run hipexo estop as the server's user"
            ) from None
        except TimeoutError:
            raise NoServer(
                f"the server on {data_dir} did not answer within {timeout_s} s"
            ) from None
        took_ms = (time.perf_counter() - t0) * 1e3
    reply: dict[str, Any] = json.loads(data)
    return reply, took_ms
