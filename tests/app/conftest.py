"""Fixtures for the server: a real app on a temporary data dir and database."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

TOKEN = "test-token-0123456789-abcdefghijklmnop"


def database_urls() -> list[str]:
    urls = ["sqlite"]
    if os.environ.get("HIPEXO_TEST_POSTGRES_URL"):
        urls.append("postgres")
    return urls


@pytest.fixture(params=database_urls())
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A fresh database: a SQLite file, or a new PostgreSQL database when CI offers one."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'hipexo.db'}"
        return
    import sqlalchemy as sa

    base = os.environ["HIPEXO_TEST_POSTGRES_URL"]
    name = f"hipexo_t{os.getpid()}_{time.monotonic_ns() % 10**9}"
    admin = sa.create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = sa.engine.make_url(base).set(database=name).render_as_string(hide_password=False)
    try:
        yield url
    finally:
        drop_database(admin, name)
        admin.dispose()


def drop_database(admin: Any, name: str, tries: int = 10) -> None:
    """``DROP DATABASE … WITH (FORCE)`` as the test role. FORCE may only end the role's own
    sessions: when the server's autovacuum worker (the superuser's) is inside the database
    at that moment, PostgreSQL refuses with InsufficientPrivilege; it leaves within a
    moment, so the drop is tried again."""
    import sqlalchemy as sa

    for attempt in range(tries):
        try:
            with admin.connect() as c:
                c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            return
        except sa.exc.ProgrammingError as exc:
            if "InsufficientPrivilege" not in type(exc.orig).__name__ or attempt == tries - 1:
                raise
            time.sleep(0.5)


def wait_until(what: str, check: Callable[[], Any], timeout_s: float = 30.0) -> Any:
    """Poll ``check`` until it returns something truthy (returned); fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``hipexo serve`` as a real process on 127.0.0.1, restartable on the same data dir
    and the same two ports (as a clinic restarts it)."""

    def __init__(
        self,
        data_dir: Path,
        database_url: str,
        extra_args: list[str] | None = None,
        log_path: Path | None = None,
        popen: dict[str, Any] | None = None,
    ) -> None:
        self.data_dir, self.database_url = data_dir, database_url
        #: More keyword arguments of ``subprocess.Popen`` (a session, a descriptor limit).
        self.popen = popen or {}
        self.extra_args = extra_args or []
        #: The server's output (default: server.log in the data dir).
        self.log_path = log_path or data_dir / "server.log"
        self.port = free_port()
        self.dashboard_port = free_port()
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def dashboard_url(self) -> str:
        """The dashboard's address with the token, as ``hipexo serve`` prints it: opening
        it sets the dashboard cookie and redirects to the bare address."""
        return f"http://127.0.0.1:{self.dashboard_port}/?token={TOKEN}"

    def start(self, timeout_s: float = 240.0) -> None:
        """Start and wait until it answers; the ceiling is generous (a loaded 2-core host
        measured over 60 s), the wait ends as soon as it answers."""
        env = dict(os.environ, HIPEXO_TOKEN=TOKEN, HIPEXO_DATABASE_URL=self.database_url)
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "app.cli",
                "serve",
                "--data-dir",
                str(self.data_dir),
                "--api-port",
                str(self.port),
                "--dashboard-port",
                str(self.dashboard_port),
                *self.extra_args,
            ],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            **self.popen,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError(self.log_path.read_text()[-3000:])
            time.sleep(0.2)
        self.stop()  # never leave it running behind a failed test
        raise RuntimeError("server did not come up")

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self.proc = None

    def client(self, token: str | None = TOKEN) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60.0)


@contextlib.contextmanager
def running_server(data_dir: Path, database_url: str) -> Iterator[Server]:
    """A started ``hipexo serve`` on a new data dir, stopped afterwards."""
    srv = Server(data_dir, database_url)
    data_dir.mkdir()
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def server(tmp_path: Path, database_url: str) -> Iterator[Server]:
    with running_server(tmp_path / "data", database_url) as srv:
        yield srv
