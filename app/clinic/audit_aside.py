"""Audit rows of safety actions, kept like outcomes: a file first, then the database.

Stop and E-STOP answer without waiting for the database, so their audit rows are written
aside (``Clinic._audit_aside``). Before, that was one try on a thread: a database locked
across a Stop lost the row, with the thread's traceback in the log. Now each row is an
fsynced file in ``recordings/.audit-pending/`` the moment the action is taken (who acted,
when, what), written to the database by a worker thread that retries while the database
refuses (0.2 s, doubling to 5 s), and removed once committed. A server stopped meanwhile
leaves the files; the next one writes them at start, with their true time.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.clinic.outcomes import _write_durably
from app.db import crud
from app.db.actor import Actor, acting, current_actor

log = logging.getLogger(__name__)

#: The folder of pending rows, inside the recordings folder (backed up with it).
PENDING_DIR = ".audit-pending"
FIRST_RETRY_S = 0.2
LONGEST_RETRY_S = 5.0


class AsideAudits:
    """Audit rows written aside: durably queued, stored when the database takes them."""

    def __init__(self, sessions: sessionmaker[Session], recordings_dir: Path) -> None:
        self.sessions = sessions
        self.folder = recordings_dir / PENDING_DIR
        self._wake = threading.Event()
        self._lock = threading.Lock()
        #: Rows whose file could not be written (a full disk): kept in memory instead.
        self._unfiled: list[dict[str, Any]] = []
        self._thread = threading.Thread(target=self._run, name="audit-aside", daemon=True)
        self._thread.start()  # also writes what a previous server left

    def add(self, action: str, trial_id: int | None) -> None:
        """Queue the row for ``action`` (who acts: this context's actor) and return."""
        actor = current_actor()
        row = {
            "action": action,
            "trial_id": trial_id,
            "detail": {"trial": trial_id},
            "actor": actor.source,
            "client": actor.client,
            "at": datetime.now(UTC).isoformat(),
        }
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            name = f"{time.time_ns():020d}-{action}.json"
            _write_durably(self.folder / name, json.dumps(row).encode())
        except OSError as exc:
            log.error("audit row %s could not be filed (%s): kept in memory", action, exc)
            with self._lock:
                self._unfiled.append(row)
        self._wake.set()

    def pending(self) -> int:
        """Rows not in the database yet."""
        with self._lock:
            unfiled = len(self._unfiled)
        return unfiled + len(self._files())

    def _files(self) -> list[Path]:
        try:
            return sorted(self.folder.glob("*.json"))
        except OSError:
            return []

    def _run(self) -> None:
        wait_s = FIRST_RETRY_S
        while True:
            if self._store_all():
                wait_s = FIRST_RETRY_S
                self._wake.wait()
            else:
                self._wake.wait(wait_s)
                wait_s = min(LONGEST_RETRY_S, wait_s * 2)
            self._wake.clear()

    def _store_all(self) -> bool:
        """Every pending row into the database, oldest first; False if it refused."""
        for path in self._files():
            try:
                row = json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                log.error("unreadable audit row %s (%s): left for an operator", path, exc)
                path.rename(path.with_suffix(".unreadable"))
                continue
            if not self._store(row):
                return False
            path.unlink(missing_ok=True)
        with self._lock:
            rows, self._unfiled = self._unfiled, []
        for i, row in enumerate(rows):
            if not self._store(row):
                with self._lock:
                    self._unfiled[:0] = rows[i:]
                return False
        return True

    def _store(self, row: dict[str, Any]) -> bool:
        """One row, as its actor at its time; False while the database refuses."""
        late = f"stored late: the database refused it at {row['at']}"
        try:
            with acting(Actor(str(row["actor"]), row.get("client"))), self.sessions() as db:
                entry = crud.audit(
                    db=db, action=row["action"], trial_id=row["trial_id"], detail=row["detail"]
                )
                entry.at = datetime.fromisoformat(row["at"])
                if (time.time() - entry.at.timestamp()) > 1.0:
                    entry.detail = {**(entry.detail or {}), "note": late}
                db.commit()
        except (OperationalError, DBAPIError) as exc:
            log.warning("audit row %s waits for the database (%s)", row["action"], exc.orig)
            return False
        except crud.DomainError as exc:  # e.g. its trial is not in this database
            log.error("audit row %s cannot be stored (%s): dropped", row["action"], exc)
        return True
