"""uvicorn as the server runs it: connections capped per port, a header timeout that
spares WebSockets (issue 27); a real uvicorn on a real socket, small limits."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import uvicorn
from websockets.sync.client import connect

from app.serving import ShedH11Protocol
from tests.app.conftest import free_port, wait_until


class Small(ShedH11Protocol):
    max_connections = 3
    header_timeout_s = 0.5


async def app(scope: Any, receive: Any, send: Any) -> None:
    if scope["type"] == "websocket":
        await receive()  # connect
        await send({"type": "websocket.accept"})
        while (msg := await receive())["type"] == "websocket.receive":
            await send({"type": "websocket.send", "text": msg.get("text", "")})
        return
    if scope["type"] == "http":
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})


@contextlib.contextmanager
def serving() -> Iterator[int]:
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, http=Small, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_until("uvicorn", lambda: server.started, 30)
    try:
        yield port
    finally:
        server.should_exit = True
        thread.join(10)


def _closed(sock: socket.socket, within_s: float) -> bool:
    """Whether the server closed ``sock`` (EOF or reset) within ``within_s``."""
    sock.settimeout(within_s)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def test_a_connection_without_a_request_is_closed_and_one_over_the_cap_at_once() -> None:
    with serving() as port:
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(3)]
        t0 = time.monotonic()
        over = socket.create_connection(("127.0.0.1", port))
        assert _closed(over, 5.0), "a 4th connection over a cap of 3 was kept"
        assert time.monotonic() - t0 < 0.5 + 5.0
        assert all(_closed(s, 10.0) for s in idle), "idle connections were not closed"
        for s in [*idle, over]:
            s.close()
        # Room again: a request is served.
        with socket.create_connection(("127.0.0.1", port)) as s:
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
            assert s.recv(100).startswith(b"HTTP/1.1 200")


def test_a_websocket_outlives_the_header_timeout() -> None:
    """A dashboard tab's WebSocket has no request cycle after its upgrade: the header
    timeout must not take it for a connection that never sent a request."""
    with serving() as port, connect(f"ws://127.0.0.1:{port}/") as ws:
        time.sleep(Small.header_timeout_s * 3)
        ws.send("still here")
        assert ws.recv(timeout=5) == "still here"
