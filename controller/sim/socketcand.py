"""A small socketcand-protocol server that bridges TCP clients to a python-can virtual bus.

Where this sits in the data flow: the simulated exoskeleton runs in its own OS process
(:mod:`controller.sim.device`). Inside it, the simulated motors and the simulated force
plate sit on an in-process python-can ``virtual`` channel. This server publishes that
channel on a TCP port of ``127.0.0.1`` in the socketcand ASCII protocol, so the
controller process reaches the simulated exoskeleton with python-can's stock client::

    can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0",
            tcp_tune=True)

exactly as it would reach a socketcand daemon in front of a real CAN adapter. The
controller's driver code therefore talks to a real python-can interface across a
process boundary, not to an in-process shortcut. Nothing is sent off the loopback: the
server binds ``127.0.0.1`` by default and, unlike the socketcand daemon, sends no UDP
discovery beacon.

Bridging: every TCP connection gets its own python-can virtual bus object on the
channel it opens. python-can's virtual bus delivers a frame to every *other* bus
object on the channel, so a frame a client sends reaches the simulated motors and every
other client, and a frame a motor sends reaches every client, but nobody hears its own
frames back: the semantics of nodes on one CAN bus (and of socketcand with
``CAN_RAW_RECV_OWN_MSGS`` off, python-can's ``receive_own_messages=False``).

Protocol subset (what python-can 4.x's ``socketcand`` client uses; elements are
``< ... >``, tokens separated by spaces, numbers in hex):

* server greets ``< hi >`` on connect;
* ``< open CHANNEL >`` -> ``< ok >``, or ``< error ... >`` for a channel not served;
* ``< rawmode >`` -> ``< ok >``; from then on every frame on the bus is sent to the
  client as ``< frame ID SECONDS.MICROS DATA >``: the id has 3 hex digits (standard) or
  8 (extended), DATA is the payload in hex without spaces (empty for DLC 0, which
  leaves two spaces before ``>``, as the socketcand daemon writes it). Except at first:
  the client reads the ``< ok >`` with one ``recv`` and fails unless that is all it
  got, so frames are held back (dropped for this client) until it sends its first
  element or :data:`RAWMODE_GRACE_S` has passed;
* ``< send ID DLC B0 B1 ... >`` puts a frame on the bus (an id of more than 3 digits
  is extended, as the client writes it);
* ``< echo >`` -> ``< echo >`` (a cheap keep-alive the daemon also answers).

BCM mode, control mode, ISO-TP and the statistics commands are not implemented. An
unsupported command during the handshake gets ``< error ... >`` (the client then fails
with a clear message); one after ``rawmode`` is only logged and counted, because the
python-can client would read an ``< error ... >`` element as a CAN error frame and
raise out of ``recv``. Error frames, remote frames and CAN FD frames on the virtual bus
are not forwarded: the client's ASCII format cannot carry them faithfully.

Latency: sockets use ``TCP_NODELAY``, and the server re-arms ``TCP_QUICKACK`` after each
read so a client that keeps Nagle on (python-can's default, ``tcp_tune=False``) does not
wait a delayed-ACK period before its next small write. The forwarding path never polls:
the reading thread blocks on the socket and the writing thread on the bus queue; their
timeouts only bound how long :meth:`SocketcandServer.stop` waits.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Final, Self

import can

logger = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_CHANNEL: Final = "can0"
#: How long after acknowledging ``rawmode`` the server holds frames back from a client.
#: python-can's client reads that acknowledgement with one ``recv`` and compares it to
#: ``< ok >`` exactly, so a frame arriving right behind the ``< ok >`` would be read in
#: the same call and break its handshake. Frames on the bus during this window are
#: dropped for that client (a node joining a CAN bus misses what was sent before it).
#: The window ends early when the client sends its first element after rawmode (it has
#: read the ok by then), so replies to its own first frames are never lost.
RAWMODE_GRACE_S: Final = 0.1
#: Bound on a blocking bus read of a connection's writing thread: how late it notices
#: a stop. Frames wake it at once; this is not a polling period.
STOP_POLL_S: Final = 0.05
#: Bound on putting a client's frame on the virtual bus (only a bounded receive queue
#: of some other bus object can make it wait).
BUS_SEND_TIMEOUT_S: Final = 0.01
#: Frames written to a client in one ``sendall`` when several are already queued.
MAX_BATCH_FRAMES: Final = 64
#: A partial element longer than this is garbage, not a frame still in transit.
MAX_ELEMENT_CHARS: Final = 256
_RECV_BYTES: Final = 4096
_MAX_CLASSIC_DLC: Final = 8
_MAX_STANDARD_ID: Final = 0x7FF
_MAX_EXTENDED_ID: Final = 0x1FFFFFFF
_STANDARD_ID_DIGITS: Final = 3
_JOIN_TIMEOUT_S: Final = 5.0
_HANDSHAKE_ONLY: Final = frozenset(
    {"bcmmode", "controlmode", "isotpmode", "statistics", "add", "update", "delete"}
)


class SocketcandProtocolError(ValueError):
    """An element of the socketcand protocol that cannot be parsed."""


@dataclass(frozen=True)
class SocketcandStats:
    """Counters of one server since :meth:`SocketcandServer.start` (a snapshot)."""

    connections_accepted: int
    connections_open: int
    frames_from_clients: int
    frames_to_clients: int
    #: Frames a client did not get: queued during its rawmode grace period, or of a
    #: kind the ASCII format cannot carry (error, remote, CAN FD).
    frames_not_forwarded: int
    #: Elements that could not be parsed or were not understood.
    bad_elements: int
    #: Client frames the virtual bus refused (a full bounded queue of another node).
    frames_refused_by_bus: int


def frame_element(msg: can.Message) -> str | None:
    """The ``< frame ... >`` element for ``msg``, or None if rawmode cannot carry it."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_fd or len(msg.data) > _MAX_CLASSIC_DLC:
        return None
    if msg.is_extended_id:
        can_id = f"{msg.arbitration_id & _MAX_EXTENDED_ID:08X}"
    else:
        can_id = f"{msg.arbitration_id & _MAX_STANDARD_ID:03X}"
    return f"< frame {can_id} {msg.timestamp:.6f} {bytes(msg.data).hex().upper()} >"


def parse_send(tokens: list[str]) -> can.Message:
    """The frame of a ``send`` element split into tokens (``["send", ID, DLC, B0, ...]``).

    Raises :class:`SocketcandProtocolError` for anything that is not a classic CAN data
    frame whose DLC matches its data bytes.
    """
    if len(tokens) < 3 or tokens[0] != "send":
        raise SocketcandProtocolError(f"not a send element: {tokens!r}")
    id_text, dlc_text, byte_texts = tokens[1], tokens[2], tokens[3:]
    try:
        can_id = int(id_text, 16)
        dlc = int(dlc_text, 16)
        data = bytes(int(text, 16) for text in byte_texts)
    except ValueError as error:  # also a byte value over 0xFF
        raise SocketcandProtocolError(f"bad number in {tokens!r}: {error}") from error
    # The client writes standard ids with 3 digits and extended ones with 8.
    extended = len(id_text) > _STANDARD_ID_DIGITS
    if can_id < 0 or can_id > (_MAX_EXTENDED_ID if extended else _MAX_STANDARD_ID):
        raise SocketcandProtocolError(f"id {id_text} out of range")
    if not 0 <= dlc <= _MAX_CLASSIC_DLC or dlc != len(data):
        raise SocketcandProtocolError(f"dlc {dlc_text} does not match {len(data)} data bytes")
    return can.Message(arbitration_id=can_id, is_extended_id=extended, dlc=dlc, data=data)


class SocketcandServer:
    """Serve virtual-bus channels to socketcand clients on a TCP port.

    ``channels`` maps the name a client opens (``< open can0 >``) to the python-can
    virtual channel it bridges to (virtual channels are per process).
    ``port=0`` lets the OS pick a free port; :attr:`port` is the one bound. Threads: one
    accepting connections, and two per connection (socket to bus, bus to socket), all
    daemon threads, all joined by :meth:`stop`.
    """

    def __init__(
        self,
        channels: Mapping[str, str],
        *,
        host: str = DEFAULT_HOST,
        port: int = 0,
        rawmode_grace_s: float = RAWMODE_GRACE_S,
        backlog: int = 8,
    ) -> None:
        if not channels:
            raise ValueError("at least one channel must be served")
        for name in channels:
            if not name or any(c.isspace() or c in "<>" for c in name):
                raise ValueError(f"channel name {name!r} cannot be sent in the protocol")
        if not 0 <= port <= 0xFFFF:
            raise ValueError(f"port must be in 0..65535, got {port}")
        if not rawmode_grace_s >= 0.0:
            raise ValueError(f"rawmode_grace_s must be >= 0, got {rawmode_grace_s}")
        self._channels = dict(channels)
        self._host = host
        self._requested_port = port
        self._rawmode_grace_s = rawmode_grace_s
        self._backlog = backlog
        self._lock = threading.Lock()
        self._connections: set[_Connection] = set()
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._port: int | None = None
        self._counts: dict[str, int] = dict.fromkeys(
            (
                "connections_accepted",
                "frames_from_clients",
                "frames_to_clients",
                "frames_not_forwarded",
                "bad_elements",
                "frames_refused_by_bus",
            ),
            0,
        )

    # -- properties

    @property
    def host(self) -> str:
        return self._host

    @property
    def port(self) -> int:
        """The bound TCP port (raises before :meth:`start`)."""
        if self._port is None:
            raise RuntimeError("socketcand server is not started")
        return self._port

    @property
    def channels(self) -> dict[str, str]:
        return dict(self._channels)

    @property
    def rawmode_grace_s(self) -> float:
        return self._rawmode_grace_s

    @property
    def running(self) -> bool:
        return self._accept_thread is not None

    def stats(self) -> SocketcandStats:
        with self._lock:
            return SocketcandStats(connections_open=len(self._connections), **self._counts)

    # -- life cycle

    def start(self) -> None:
        """Bind, listen and start accepting; returns once :attr:`port` is valid."""
        if self._accept_thread is not None:
            raise RuntimeError("socketcand server is already running")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            # A restarted device must be able to rebind a fixed port at once.
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((self._host, self._requested_port))
            listener.listen(self._backlog)
        except OSError:
            listener.close()
            raise
        # The accept loop blocks in select on the listener and this pair; a byte on the
        # pair wakes it at once on stop (closing a listener does not wake accept()).
        self._wake_r, self._wake_w = socket.socketpair()
        self._listener = listener
        self._port = int(listener.getsockname()[1])
        self._stopping.clear()
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name=f"socketcand-accept[{self._port}]", daemon=True
        )
        self._accept_thread.start()
        logger.info(
            "socketcand server on %s:%d serving %s", self._host, self._port, sorted(self._channels)
        )

    def stop(self) -> None:
        """Close the port and every connection, join every thread (no-op if stopped)."""
        thread = self._accept_thread
        if thread is None:
            return
        self._stopping.set()
        assert self._wake_w is not None
        try:
            self._wake_w.send(b"x")
        except OSError:  # pragma: no cover - the pair is ours and open
            logger.exception("socketcand server: could not wake the accept loop")
        thread.join()
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._listener = self._wake_r = self._wake_w = None
        with self._lock:
            connections = list(self._connections)
        for connection in connections:
            connection.request_stop()
        for connection in connections:
            connection.join(_JOIN_TIMEOUT_S)
        self._accept_thread = None
        logger.info("socketcand server on %s:%s stopped", self._host, self._port)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()

    # -- used by connections

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def _forget(self, connection: _Connection) -> None:
        with self._lock:
            self._connections.discard(connection)

    # -- accept loop

    def _accept_loop(self) -> None:
        listener, wake_r = self._listener, self._wake_r
        assert listener is not None and wake_r is not None
        while not self._stopping.is_set():
            try:
                readable, _, _ = select.select([listener, wake_r], [], [])
            except OSError:  # pragma: no cover - only if a socket was closed under us
                logger.exception("socketcand server: select failed; no more connections")
                return
            if wake_r in readable or self._stopping.is_set():
                return
            try:
                sock, peer = listener.accept()
            except OSError:
                logger.exception("socketcand server: accept failed")
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            connection = _Connection(self, sock, f"{peer[0]}:{peer[1]}")
            with self._lock:
                self._connections.add(connection)
                self._counts["connections_accepted"] += 1
            logger.info("socketcand server: client %s connected", connection.peer)
            connection.start()


class _Connection:
    """One client: a reading thread (socket -> bus, commands) and, once a channel is
    open, a writing thread (bus -> socket)."""

    def __init__(self, server: SocketcandServer, sock: socket.socket, peer: str) -> None:
        self._server = server
        self._sock = sock
        self.peer = peer
        # Both threads write to the socket (replies, frames); one element must not be
        # interleaved with another.
        self._send_lock = threading.Lock()
        # Guards shutdown()/close() of the socket, which two threads may race to do.
        self._sock_lock = threading.Lock()
        self._sock_closed = False
        self._stop = threading.Event()
        self._bus: can.BusABC | None = None
        #: monotonic time from which frames are forwarded; None before rawmode.
        self._forward_from: float | None = None
        self._reader = threading.Thread(
            target=self._read_loop, name=f"socketcand-rx[{peer}]", daemon=True
        )
        self._writer: threading.Thread | None = None

    def start(self) -> None:
        self._reader.start()

    def request_stop(self) -> None:
        """Ask both threads to end; a blocked socket read returns at once."""
        self._stop.set()
        with self._sock_lock:
            if not self._sock_closed:
                # OSError: the client already went away.
                with contextlib.suppress(OSError):
                    self._sock.shutdown(socket.SHUT_RDWR)

    def join(self, timeout_s: float) -> None:
        self._reader.join(timeout_s)
        if self._reader.is_alive():  # pragma: no cover - a bug, not a runtime condition
            logger.error("socketcand connection %s did not stop", self.peer)

    # -- socket -> bus

    def _read_loop(self) -> None:
        try:
            self._send_text("< hi >")
            pending = ""
            while not self._stop.is_set():
                data = self._sock.recv(_RECV_BYTES)
                if not data:
                    break
                _quickack(self._sock)
                pending = self._handle_text(pending + data.decode("ascii", errors="replace"))
        except OSError as error:
            if not self._stop.is_set():
                logger.info("socketcand client %s: connection lost (%s)", self.peer, error)
        finally:
            self._close()
        logger.info("socketcand server: client %s disconnected", self.peer)

    def _close(self) -> None:
        self.request_stop()
        if self._writer is not None:
            self._writer.join(_JOIN_TIMEOUT_S)
        if self._bus is not None:
            self._bus.shutdown()
        with self._sock_lock:
            self._sock_closed = True
            self._sock.close()
        self._server._forget(self)

    def _handle_text(self, text: str) -> str:
        """Act on every complete element of ``text``; return the incomplete rest."""
        while True:
            start = text.find("<")
            if start < 0:
                if text.strip():
                    self._bad(f"text outside an element: {text[:40]!r}")
                return ""
            if text[:start].strip():
                self._bad(f"text outside an element: {text[:start][:40]!r}")
            end = text.find(">", start)
            if end < 0:
                rest = text[start:]
                if len(rest) > MAX_ELEMENT_CHARS:
                    self._bad(f"unterminated element: {rest[:40]!r}...")
                    return ""
                return rest
            self._handle_element(text[start + 1 : end].split())
            text = text[end + 1 :]

    def _handle_element(self, tokens: list[str]) -> None:
        command = tokens[0] if tokens else ""
        forward_from = self._forward_from
        if forward_from is not None and time.monotonic() < forward_from:
            # The client sends nothing before its handshake is complete, so anything it
            # sends after rawmode proves it has read the ok: forward from now on, so the
            # reply to a first command sent at once is not held back.
            self._forward_from = time.monotonic()
        if command == "send":
            self._handle_send(tokens)
        elif command == "open":
            self._handle_open(tokens)
        elif command == "rawmode":
            if self._bus is None:
                self._refuse("rawmode before open")
                return
            # Set before the ok goes out, so the grace period covers the whole reply.
            self._forward_from = time.monotonic() + self._server.rawmode_grace_s
            self._send_text("< ok >")
        elif command == "echo":
            self._send_text("< echo >")
        elif command in _HANDSHAKE_ONLY:
            self._refuse(f"{command} is not supported by this server")
        else:
            self._refuse(f"unknown element {' '.join(tokens)[:40]!r}")

    def _handle_open(self, tokens: list[str]) -> None:
        if self._bus is not None:
            self._refuse("a channel is already open")
            return
        if len(tokens) != 2 or tokens[1] not in self._server.channels:
            self._refuse(f"could not open bus {' '.join(tokens[1:])[:40]!r}")
            return
        virtual_channel = self._server.channels[tokens[1]]
        self._bus = can.Bus(interface="virtual", channel=virtual_channel)
        self._writer = threading.Thread(
            target=self._write_loop, name=f"socketcand-tx[{self.peer}]", daemon=True
        )
        self._writer.start()
        self._send_text("< ok >")
        logger.info("socketcand client %s opened %s", self.peer, tokens[1])

    def _handle_send(self, tokens: list[str]) -> None:
        if self._bus is None:
            self._refuse("send before open")
            return
        try:
            msg = parse_send(tokens)
        except SocketcandProtocolError as error:
            self._bad(str(error))
            return
        try:
            self._bus.send(msg, timeout=BUS_SEND_TIMEOUT_S)
        except can.CanError:
            self._server._count("frames_refused_by_bus")
            logger.warning(
                "socketcand client %s: bus refused frame 0x%X", self.peer, msg.arbitration_id
            )
            return
        self._server._count("frames_from_clients")

    def _refuse(self, reason: str) -> None:
        """Answer an element that cannot be served (see the module docstring)."""
        self._bad(reason)
        if self._forward_from is None:
            self._send_text(f"< error {reason} >")

    def _bad(self, reason: str) -> None:
        self._server._count("bad_elements")
        logger.warning("socketcand client %s: %s", self.peer, reason)

    # -- bus -> socket

    def _write_loop(self) -> None:
        bus = self._bus
        assert bus is not None
        try:
            while not self._stop.is_set():
                msg = bus.recv(timeout=STOP_POLL_S)
                if msg is None:
                    continue
                batch = [msg]
                # `is not None`: a Message with DLC 0 is falsy (its len() is its DLC).
                while len(batch) < MAX_BATCH_FRAMES and (
                    (more := bus.recv(timeout=0.0)) is not None
                ):
                    batch.append(more)
                forward_from = self._forward_from
                if forward_from is None or time.monotonic() < forward_from:
                    # Drained all the same: an unread virtual-bus queue grows without bound.
                    self._server._count("frames_not_forwarded", len(batch))
                    continue
                elements = [element for m in batch if (element := frame_element(m)) is not None]
                if len(elements) < len(batch):
                    self._server._count("frames_not_forwarded", len(batch) - len(elements))
                if elements:
                    self._send_text("".join(elements))
                    self._server._count("frames_to_clients", len(elements))
        except (OSError, can.CanError) as error:
            if not self._stop.is_set():
                logger.info("socketcand client %s: write failed (%s)", self.peer, error)
        finally:
            # Wake the reading thread, which closes the connection.
            self.request_stop()

    def _send_text(self, text: str) -> None:
        with self._send_lock:
            self._sock.sendall(text.encode("ascii"))


def _quickack(sock: socket.socket) -> None:
    """Re-arm immediate ACKs (Linux resets TCP_QUICKACK after some reads)."""
    option = getattr(socket, "TCP_QUICKACK", None)
    if option is not None:
        # OSError: the socket closed under us; nothing to tune then.
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, option, 1)
