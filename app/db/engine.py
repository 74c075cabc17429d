"""Engine and session-factory construction for the clinic database (SQLite or PostgreSQL).

The URL is a setting: a single clinic uses a SQLite file, a multi-site deployment points the
same code at PostgreSQL. Nothing is created at import time; the server builds one engine.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

# How long a SQLite writer waits for another one's lock before failing (milliseconds). The
# server, the CLI and tests may touch the same file; a few seconds covers any commit we make.
# The server takes its own from ``[storage] database_busy_timeout_s``.
SQLITE_BUSY_TIMEOUT_MS = 5000


def _sqlite_settings(busy_timeout_ms: int) -> Callable[[Any, Any], None]:
    def configure(dbapi_connection: Any, _record: Any) -> None:
        # Per-connection settings: SQLite forgets foreign_keys and busy_timeout on every new
        # connection. WAL lets the dashboard read while a trial's rows are written, and it
        # survives a crash better than the default rollback journal; it persists in the file.
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
            # NORMAL is durable across application crashes in WAL mode and much faster than
            # FULL.
            cursor.execute("PRAGMA synchronous=NORMAL")
        finally:
            cursor.close()

    return configure


def make_engine(
    url: str, busy_timeout_ms: int = SQLITE_BUSY_TIMEOUT_MS, *, read_only: bool = False
) -> Engine:
    """An engine for ``url``; SQLite gets WAL, foreign keys and a busy timeout of
    ``busy_timeout_ms`` (PostgreSQL waits for locks as its server is configured).

    ``read_only``: the database refuses every write through this engine (a SQLite file
    opened ``mode=ro``, a PostgreSQL session with ``default_transaction_read_only``), for
    commands that read beside a running server (``hipexo report``)."""
    parsed = make_url(url)
    if read_only and parsed.get_backend_name() == "sqlite":
        ro = parsed.set(database=f"file:{parsed.database}", query={"mode": "ro", "uri": "true"})
        engine = create_engine(ro, connect_args={"check_same_thread": False})
        event.listen(engine, "connect", _sqlite_settings(busy_timeout_ms))
        return engine
    if read_only:
        options = "-c default_transaction_read_only=on"
        return create_engine(url, pool_pre_ping=True, connect_args={"options": options})
    if parsed.get_backend_name() == "sqlite":
        # The server hands sessions to worker threads (FastAPI runs sync routes in a pool).
        engine = create_engine(url, connect_args={"check_same_thread": False})
        event.listen(engine, "connect", _sqlite_settings(busy_timeout_ms))
        return engine
    # Long-lived server: a dropped PostgreSQL connection should be replaced, not surface a 500.
    return create_engine(url, pool_pre_ping=True)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """A session factory bound to ``engine``.

    ``expire_on_commit=False`` so objects returned by a committed unit of work can still be
    read (e.g. serialised into a response) after the session is closed.
    """
    return sessionmaker(bind=engine, expire_on_commit=False)
