"""The experiment store: SQLAlchemy 2.0 models, the engine factory, the database's clock, a
write transaction and schema upgrades.

Only SQL lives here and in the modules that say what the rows mean: service/queue.py (a run's
lease and attempts), service/sweep_records.py (a sweep's life), service/artifact_records.py
(artifacts) and service/records.py (the API's other reads).
SQLite is the embedded default (WAL, busy_timeout, foreign keys); PostgreSQL runs the same code.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Dialect,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    create_engine,
    event,
    text,
)
from sqlalchemy.engine import make_url
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

from service.status import RunStatus

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"

# Top-level config knobs copied into indexed columns of `runs`, so GET /runs can filter on
# them with plain SQL on SQLite and PostgreSQL alike (no JSON operators).
RUN_CONFIG_COLUMNS: tuple[str, ...] = (
    "task",
    "quality",
    "algo",
    "label",
    "horizon",
    "goal_period",
    "goal_noise_prob",
    "beta",
    "prior_weight",
    "goal_model",
    "preset",
    "seed",
)


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Stored as naive UTC (portable ordering on SQLite's text dates), read back tz-aware."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the store; use timezone-aware UTC")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class StatusColumn(TypeDecorator[RunStatus]):
    """A run's status: stored as its plain value in VARCHAR(16), read back as a RunStatus. A
    value that names no status is refused before it reaches the database."""

    impl = String(16)
    cache_ok = True

    def process_bind_param(self, value: RunStatus | str | None, dialect: Dialect) -> str | None:
        return None if value is None else RunStatus(value).value

    def process_result_value(self, value: str | None, dialect: Dialect) -> RunStatus | None:
        return None if value is None else RunStatus(value)


class Base(DeclarativeBase):
    pass


class Sweep(Base):
    __tablename__ = "sweeps"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    request_hash: Mapped[str] = mapped_column(String(64))
    idempotency_key: Mapped[str | None] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # claim order: runs of a higher priority first, then the oldest (its runs hold a copy)
    priority: Mapped[int] = mapped_column(Integer, default=0, server_default="0")


class Run(Base):
    __tablename__ = "runs"
    __table_args__ = (
        UniqueConstraint("sweep_id", "config_hash", name="uq_runs_sweep_config"),
        Index("ix_runs_claim", "status", "run_after"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    sweep_id: Mapped[int | None] = mapped_column(ForeignKey("sweeps.id"), index=True)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    config_hash: Mapped[str] = mapped_column(String(64), index=True)
    group_key: Mapped[str] = mapped_column(String(64), index=True)
    status: Mapped[RunStatus] = mapped_column(StatusColumn, default=RunStatus.QUEUED)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    lease_owner: Mapped[str | None] = mapped_column(String(200))
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    run_after: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    # its sweep's priority (RunQueue.claim: higher first, then by id)
    priority: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)

    task: Mapped[str] = mapped_column(String(100), index=True)
    quality: Mapped[str] = mapped_column(String(20), index=True)
    algo: Mapped[str] = mapped_column(String(20), index=True)
    label: Mapped[str] = mapped_column(String(200), index=True)
    horizon: Mapped[int | None] = mapped_column(BigInteger, index=True)
    goal_period: Mapped[int | None] = mapped_column(BigInteger, index=True)
    goal_noise_prob: Mapped[float | None] = mapped_column(Float, index=True)
    beta: Mapped[float | None] = mapped_column(Float, index=True)
    prior_weight: Mapped[float | None] = mapped_column(Float, index=True)
    goal_model: Mapped[str | None] = mapped_column(String(20), index=True)
    preset: Mapped[str] = mapped_column(String(20), index=True)
    seed: Mapped[int] = mapped_column(BigInteger, index=True)


class Result(Base):
    __tablename__ = "results"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    # unique: backs the queue's compare-and-set, so a result is never written twice
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), unique=True)
    normalized_score: Mapped[float] = mapped_column(Float)
    mean_return: Mapped[float] = mapped_column(Float)
    collision_rate: Mapped[float] = mapped_column(Float)
    success_rate: Mapped[float] = mapped_column(Float)
    episodes: Mapped[int] = mapped_column(Integer)
    returns: Mapped[list[float]] = mapped_column(JSON)
    extra: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class MetricRow(Base):
    __tablename__ = "metrics"
    __table_args__ = (Index("ix_metrics_run_name_step", "run_id", "name", "step"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    step: Mapped[int] = mapped_column(BigInteger)
    name: Mapped[str] = mapped_column(String(200))
    value: Mapped[float] = mapped_column(Float)


class Artifact(Base):
    __tablename__ = "artifacts"
    __table_args__ = (UniqueConstraint("kind", "key", name="uq_artifacts_kind_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(40), index=True)
    key: Mapped[str] = mapped_column(String(200))
    path: Mapped[str] = mapped_column(Text)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    built_by_run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ArtifactUse(Base):
    __tablename__ = "artifact_uses"

    artifact_id: Mapped[int] = mapped_column(ForeignKey("artifacts.id"), primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    used_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


# --------------------------------------------------------------------------------------
# Engine


def _ensure_sqlite_dir(url: str) -> None:
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
        Path(parsed.database).expanduser().parent.mkdir(parents=True, exist_ok=True)


def make_engine(url: str, busy_timeout_s: float = 30.0) -> Engine:
    """An engine for ``url``. On SQLite: WAL, busy_timeout (how long a statement waits for
    another connection's write lock before "database is locked"; the API waits less than the
    workers and answers 503, service/handlers.py), foreign keys, and transactions begun by us,
    so a connection with execution option ``sqlite_begin="IMMEDIATE"`` takes the write lock at
    BEGIN (the queue's writes do: no lock upgrade deadlock between claimers)."""
    _ensure_sqlite_dir(url)
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return create_engine(url, pool_pre_ping=True)
    engine = create_engine(url, connect_args={"timeout": busy_timeout_s, "check_same_thread": False})

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, record: Any) -> None:
        # let SQLAlchemy's begin event emit BEGIN, instead of pysqlite's implicit one
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        mode = conn.get_execution_options().get("sqlite_begin", "DEFERRED")
        conn.exec_driver_sql(f"BEGIN {mode}")

    return engine


def db_now(s: Session) -> datetime:
    """The database server's clock (UTC): the one clock every claimer's leases compare to.

    PostgreSQL's now() (the transaction's start, which is this short transaction); SQLite's
    'now' is the clock of the host that holds the file, the only host its claimers can run on.
    """
    if s.get_bind().dialect.name == "postgresql":
        value = s.scalar(text("SELECT now()"))
    else:
        # SQLite's clock has millisecond resolution: rounded up, so that a time this host's
        # processes wrote a moment ago (a new run's run_after) is never later than "now"
        raw = s.scalar(text("SELECT strftime('%Y-%m-%d %H:%M:%f', 'now')"))
        value = datetime.fromisoformat(str(raw)) + timedelta(microseconds=999)
    if not isinstance(value, datetime):
        raise RuntimeError(f"database clock: unexpected value {value!r}")
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def write_engine(engine: Engine) -> Engine:
    """The same pool, with transactions that take SQLite's write lock at BEGIN."""
    return engine.execution_options(sqlite_begin="IMMEDIATE")


@contextmanager
def write_session(engine: Engine) -> Iterator[Session]:
    """One short write transaction on ``engine`` (SQLite's write lock taken at BEGIN),
    committed on leaving; what it loaded stays readable after."""
    with Session(write_engine(engine), expire_on_commit=False) as session, session.begin():
        yield session


def alembic_config(url: str) -> Any:
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.attributes["database_url"] = url
    return cfg


MIGRATION_LOCK_KEY = 0x6869676F63  # "higoc": the advisory lock every schema upgrade takes


def upgrade(url: str, revision: str = "head") -> None:
    """Apply migrations up to ``revision`` (alembic upgrade head)."""
    from alembic import command

    cfg = alembic_config(url)
    engine = make_engine(url)
    try:
        with write_engine(engine).begin() as conn:
            if conn.dialect.name == "postgresql":
                # the API and each dispatcher upgrade at start: on a fresh database they would
                # race to create the same tables. The lock is held to this transaction's end;
                # SQLite's BEGIN IMMEDIATE already serialises them.
                conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, revision)
    finally:
        engine.dispose()


def downgrade(url: str, revision: str = "base") -> None:
    """Undo migrations down to ``revision``; drops tables (tests and schema work only)."""
    from alembic import command

    cfg = alembic_config(url)
    engine = make_engine(url)
    try:
        with write_engine(engine).begin() as conn:
            cfg.attributes["connection"] = conn
            command.downgrade(cfg, revision)
    finally:
        engine.dispose()


def current_revision(url: str) -> str | None:
    from alembic.runtime.migration import MigrationContext

    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()
