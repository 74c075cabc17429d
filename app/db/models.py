"""SQLAlchemy 2 typed models of the clinic database (subjects, visits, trials, files, audit).

The schema is created by the hand-written Alembic migrations in ``migrations/``; this module
is their reference (``env.py`` uses ``Base.metadata``) and what the data functions query.
Every timestamp is stored and returned timezone-aware in UTC, on SQLite as on PostgreSQL.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from controller.core.messages import TrialState
from controller.core.tables import HEEL_STRIKE_NAMES, HeelStrikeSource
from controller.core.tasks import TASK_NAMES

# Trial states, tasks and heel-strike sources the database accepts: the code base's trial
# state enum, task table and heel-strike source table (canonical spelling: the values
# stored). "simulation" is accepted beside them as it always was (no trial of the clinic
# writes it; rows that hold it stay valid).
TRIAL_STATES = tuple(s.value for s in TrialState)
FINAL_TRIAL_STATES = tuple(s.value for s in TrialState if s.final)
TASKS = TASK_NAMES
HEEL_STRIKE_SOURCES = (*HEEL_STRIKE_NAMES, "simulation")

# Deterministic constraint names, so migrations (and SQLite batch rebuilds) can refer to them.
NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """The current time, timezone-aware, in UTC."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A ``DateTime(timezone=True)`` that always hands back aware UTC datetimes.

    SQLite has no time-zone type and returns naive values; PostgreSQL returns the session's
    zone. Normalising here keeps comparisons and JSON output identical on both backends.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            # A naive value would be ambiguous later; refuse it rather than guess a zone.
            raise ValueError("naive datetime given to a UTC column; use datetime.now(UTC)")
        value = value.astimezone(UTC)
        # SQLite stores the literal text: store it naive, it is UTC by construction.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    """Declarative base of every hipexo table."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON()}


class Subject(Base):
    """A patient, known only by a pseudonymous code (never a name)."""

    __tablename__ = "subjects"

    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(String(32), unique=True, nullable=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    sessions: Mapped[list[Session]] = relationship(
        back_populates="subject", order_by="Session.id", foreign_keys="Session.subject_id"
    )

    def __repr__(self) -> str:
        return f"Subject(id={self.id!r}, code={self.code!r})"


class Session(Base):
    """One visit of a subject; trials run inside it. ``closed_at`` is set when it ends."""

    __tablename__ = "sessions"
    __table_args__ = (Index(None, "subject_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), nullable=False)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[datetime | None] = mapped_column(default=None)
    restored_bins: Mapped[int] = mapped_column(Integer, default=0, server_default=text("0"))
    # Snapshots also point at sessions; use_alter breaks the cycle for create_all/drop_all.
    restored_snapshot_id: Mapped[int | None] = mapped_column(
        ForeignKey("snapshots.id", use_alter=True), default=None
    )
    #: Encoder readings with the patient standing, taken at donning (deg); every trial of
    #: the visit subtracts them. None until the visit is zeroed.
    zero_left_deg: Mapped[float | None] = mapped_column(Float, default=None)
    zero_right_deg: Mapped[float | None] = mapped_column(Float, default=None)
    zeroed_at: Mapped[datetime | None] = mapped_column(default=None)
    #: Re-donnings of the cuffs within the visit ("cuff re-donned" at Zero); a visit
    #: starts with its first donning (0).
    donning: Mapped[int] = mapped_column(Integer, default=0, server_default=text("0"))

    subject: Mapped[Subject] = relationship(back_populates="sessions", foreign_keys=[subject_id])
    trials: Mapped[list[Trial]] = relationship(back_populates="session", order_by="Trial.id")

    @property
    def is_closed(self) -> bool:
        return self.closed_at is not None

    def __repr__(self) -> str:
        return f"Session(id={self.id!r}, subject_id={self.subject_id!r})"


class Trial(Base):
    """One walking bout under a task context, with its adaptation flags and outcome."""

    __tablename__ = "trials"
    __table_args__ = (
        CheckConstraint(
            "state IN (" + ", ".join(f"'{s}'" for s in TRIAL_STATES) + ")", name="state"
        ),
        Index(None, "session_id"),
        Index(None, "state"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), nullable=False)
    task: Mapped[str] = mapped_column(String(8), nullable=False)
    speed_mps: Mapped[float] = mapped_column(Float, nullable=False)
    incline_deg: Mapped[float] = mapped_column(Float, nullable=False)
    adapt: Mapped[bool] = mapped_column(Boolean, nullable=False)
    replay: Mapped[bool] = mapped_column(Boolean, nullable=False)
    #: False: a transparent trial (estimate and adapt, torque stays zero).
    assist: Mapped[bool] = mapped_column(Boolean, default=True, server_default=text("true"))
    heel_strikes: Mapped[str] = mapped_column(
        String(32),
        default=HeelStrikeSource.FORCE_PLATE.value,
        server_default=HeelStrikeSource.FORCE_PLATE.value,
    )
    state: Mapped[str] = mapped_column(String(16), default="running", server_default="running")
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(default=None)
    summary: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    fault: Mapped[str | None] = mapped_column(Text, default=None)
    #: The whole trial as asked for (``TrialSpec.record()``): every option, including those
    #: without a column of their own. None for trials stored before it existed.
    spec: Mapped[dict[str, Any] | None] = mapped_column(default=None)

    session: Mapped[Session] = relationship(back_populates="trials")
    recording: Mapped[Recording | None] = relationship(back_populates="trial")

    def __repr__(self) -> str:
        return f"Trial(id={self.id!r}, task={self.task!r}, state={self.state!r})"


class Recording(Base):
    """The MCAP file of one trial; ``path`` is relative to the recordings folder."""

    __tablename__ = "recordings"

    id: Mapped[int] = mapped_column(primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), unique=True, nullable=False)
    path: Mapped[str] = mapped_column(String(512), nullable=False)
    # BIGINT: a long trial's MCAP can pass 2 GiB, the limit of a PostgreSQL INTEGER.
    size_bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    trial: Mapped[Trial] = relationship(back_populates="recording")

    def __repr__(self) -> str:
        return f"Recording(id={self.id!r}, trial_id={self.trial_id!r}, path={self.path!r})"


class Snapshot(Base):
    """A subject's replay buffer and head weights for both sides, as one checked blob.

    ``data`` is the container written by ``app.db.crud`` (left blob, then right blob);
    ``checksum`` is the sha256 hex of ``data``.
    """

    __tablename__ = "snapshots"
    __table_args__ = (Index(None, "subject_id"), Index(None, "created_at"))

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), nullable=False)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), nullable=False)
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"), default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    format_version: Mapped[int] = mapped_column(Integer, nullable=False)
    checksum: Mapped[str] = mapped_column(String(64), nullable=False)
    bins_left: Mapped[int] = mapped_column(Integer, nullable=False)
    bins_right: Mapped[int] = mapped_column(Integer, nullable=False)
    data: Mapped[bytes] = mapped_column(LargeBinary, nullable=False)

    @property
    def bins(self) -> int:
        """Bins over both sides."""
        return self.bins_left + self.bins_right

    def __repr__(self) -> str:
        return (
            f"Snapshot(id={self.id!r}, subject_id={self.subject_id!r}, "
            f"bins=({self.bins_left!r}, {self.bins_right!r}))"
        )


class HeelStrikeCalibration(Base):
    """A subject's per-task kinematic heel-strike calibration: the interval from the hip
    flexion maximum to heel contact, per side, as a fraction of the stride, fitted on a
    short first-visit walk against a footswitch (controller.control.gait_events). Trials with
    kinematic heel strikes on later visits use the newest row of their task."""

    __tablename__ = "heel_strike_calibrations"
    __table_args__ = (Index(None, "subject_id", "task"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), nullable=False)
    session_id: Mapped[int | None] = mapped_column(ForeignKey("sessions.id"), default=None)
    #: The task key (e.g. ``LG 0.6``: task and speed, controller.control.gait_events.task_key).
    task: Mapped[str] = mapped_column(String(32), nullable=False)
    left_offset_fraction: Mapped[float] = mapped_column(Float, nullable=False)
    right_offset_fraction: Mapped[float] = mapped_column(Float, nullable=False)
    strikes: Mapped[int] = mapped_column(Integer, nullable=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    def __repr__(self) -> str:
        return f"HeelStrikeCalibration(subject_id={self.subject_id!r}, task={self.task!r})"


class AuditLog(Base):
    """What was done, when, by whom, to which subject/session/trial (no personal data in
    ``detail``). ``actor`` is where it came from (``api``, ``dashboard``, or ``server`` for
    what the server did by itself; ``unknown`` for entries older than this column) and
    ``client_addr`` the client's ``host:port``."""

    __tablename__ = "audit_log"
    __table_args__ = (Index(None, "at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(default=utcnow)
    action: Mapped[str] = mapped_column(String(32), nullable=False)
    subject_id: Mapped[int | None] = mapped_column(ForeignKey("subjects.id"), default=None)
    session_id: Mapped[int | None] = mapped_column(ForeignKey("sessions.id"), default=None)
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"), default=None)
    detail: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    actor: Mapped[str] = mapped_column(
        String(16), nullable=False, default="server", server_default="unknown"
    )
    client_addr: Mapped[str | None] = mapped_column(String(64), default=None)

    def __repr__(self) -> str:
        return f"AuditLog(id={self.id!r}, action={self.action!r}, actor={self.actor!r})"
