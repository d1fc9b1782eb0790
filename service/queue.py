"""The durable run queue: what claim, renew, complete, fail and cancel mean for a run's lease
and attempts.

Workers change runs only through RunQueue. Every write is one short transaction (BEGIN
IMMEDIATE on SQLite, row locks with SKIP LOCKED on PostgreSQL). Completion and failure are
compare-and-set on (id, lease owner, status = running): a worker whose lease was taken over
is told so (False / None) and nothing it sends is written. Runs are never deleted.

Lease owners must be unique per claimer process (e.g. "host:pid:uuid"). The CAS fences by
owner and, where the caller passes it, by attempt: a result of an earlier attempt of the same
owner is dropped too. Every time a lease is set or compared is the database's clock
(`db_now`), never the claimer's own, so dispatchers on hosts with skewed clocks cannot take
each other's runs.

A sweep's life (created, listed, cancelled, requeued) is service/sweep_records.py's, and
artifacts are service/artifact_records.py's: RunQueue's artifact methods hand the workers'
calls to it, so the queue stays the workers' one door to the store.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import ColumnElement, CursorResult, Engine, and_, func, insert, or_, select, update
from sqlalchemy.engine import Result as SqlResult
from sqlalchemy.orm import Session

from higoc.artifacts import RESULT_SCORES
from service import artifact_records
from service.artifact_records import ArtifactInfo
from service.errors import InvalidTransition, NotFound
from service.failures import strip_ansi
from service.status import RUN_STATUSES, RunStatus
from service.store import MetricRow, Result, Run, db_now, write_session

MAX_RETRY_DELAY_S = 3600.0
MAX_ERROR_CHARS = 65_536  # a run's error history keeps its newest this many characters


def error_history(previous: str | None, attempt: int, error: str) -> str:
    """The error text kept on a run: every attempt's error, newest last, cut from the front
    beyond MAX_ERROR_CHARS (an earlier attempt's failure is often the telling one). Kept plain:
    ANSI colour codes (Ray's tracebacks) are stripped."""
    error = strip_ansi(error)
    if not previous:
        return error[-MAX_ERROR_CHARS:]
    joined = f"{previous}\n\n[attempt {attempt}] {error}"
    if len(joined) <= MAX_ERROR_CHARS:
        return joined
    return "[earlier errors cut]\n" + joined[-MAX_ERROR_CHARS:]


def _rowcount(result: SqlResult[Any]) -> int:
    """Rows an UPDATE matched; DML through Session.execute returns a CursorResult."""
    return cast("CursorResult[Any]", result).rowcount


def _leased_to(run_id: int, owner: str, attempt: int | None = None) -> tuple[ColumnElement[bool], ...]:
    """The compare of every compare-and-set: the run is running under ``owner``'s lease (on
    ``attempt``, when given)."""
    cond = (Run.id == run_id, Run.lease_owner == owner, Run.status == RunStatus.RUNNING)
    return cond if attempt is None else (*cond, Run.attempts == attempt)


def _cas(s: Session, run_id: int, owner: str, attempt: int | None = None, **values: Any) -> int:
    """UPDATE the run with ``values`` only while ``owner`` holds its lease; rows changed."""
    return _rowcount(
        s.execute(
            update(Run)
            .where(*_leased_to(run_id, owner, attempt))
            .values(**values)
            .execution_options(synchronize_session=False)
        )
    )


@dataclass(frozen=True)
class ClaimedRun:
    id: int
    sweep_id: int | None
    config: dict[str, Any]
    attempts: int
    max_attempts: int
    lease_owner: str
    lease_expires_at: datetime
    priority: int = 0  # its sweep's (claim order)


@dataclass(frozen=True)
class RunResult:
    normalized_score: float
    mean_return: float
    collision_rate: float
    success_rate: float
    episodes: int
    returns: list[float]
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Metric:
    step: int
    name: str
    value: float


def _check_result(result: RunResult) -> None:
    """Refuse what the store cannot keep or the API cannot serve (NaN, inf): a worker bug
    must surface at the call, not as a failed insert or an unserialisable response."""
    for name in RESULT_SCORES:
        if not math.isfinite(getattr(result, name)):
            raise ValueError(f"RunResult.{name} must be finite, got {getattr(result, name)!r}")
    if result.episodes < 0:
        raise ValueError("RunResult.episodes must be >= 0")
    try:
        json.dumps([result.returns, result.extra], allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"RunResult.returns/extra must be finite JSON: {exc}") from None


def _storable(metrics: Sequence[Metric]) -> list[Metric]:
    """Learning-curve points that can be stored: non-finite values (a diverging loss) are
    left out, since SQLite stores NaN as NULL and JSON has no NaN; names are checked."""
    for m in metrics:
        if not m.name or len(m.name) > 200:
            raise ValueError(f"metric name must be 1..200 characters: {m.name[:50]!r}")
    return [m for m in metrics if math.isfinite(m.value)]


def retry_delay(retry_delay_s: float, attempts: int) -> float:
    """Exponential backoff: retry_delay_s * 2**(attempts-1), capped at an hour."""
    return min(retry_delay_s * 2.0 ** max(attempts - 1, 0), MAX_RETRY_DELAY_S)


def _given_back(cancel_requested: bool, now: Any) -> dict[str, Any]:
    """The columns of a run given back by its dispatcher (`release`, `release_orphans`):
    'queued' at once with that attempt not counted, or 'cancelled' if a cancel was pending."""
    if cancel_requested:
        return {"status": RunStatus.CANCELLED, "lease_expires_at": None, "finished_at": now}
    return {
        "status": RunStatus.QUEUED,
        "lease_owner": None,
        "lease_expires_at": None,
        "run_after": now,
        "attempts": Run.attempts - 1,
    }


class RunQueue:
    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def _tx(self) -> AbstractContextManager[Session]:
        return write_session(self._engine)

    # -- claiming ----------------------------------------------------------------------

    def claim(self, owner: str, lease_seconds: float, limit: int = 1, sweep_id: int | None = None) -> list[ClaimedRun]:
        """Lease up to ``limit`` runs to ``owner``: queued ones whose run_after has come and
        whose cancel flag is clear, and running ones whose lease expired; those of the highest
        priority (their sweep's) first, the oldest first within a priority.
        attempts + 1 on each. Atomic: no run is leased to two owners at once. ``sweep_id``
        limits the claim to one sweep (a dispatcher dedicated to a study)."""
        if limit < 1 or lease_seconds <= 0:
            raise ValueError("claim: limit must be >= 1 and lease_seconds > 0")
        self.reclaim_expired()  # exhausted expired leases become failed, not claimable
        with self._tx() as s:
            now = db_now(s)
            expires = now + timedelta(seconds=lease_seconds)
            claimable = self._claimable(now, sweep_id)
            ids = list(
                s.scalars(
                    select(Run.id)
                    .where(claimable)
                    .order_by(Run.priority.desc(), Run.id)
                    .limit(limit)
                    .with_for_update(skip_locked=True)
                )
            )
            if not ids:
                return []
            rows = s.execute(
                update(Run)
                .where(Run.id.in_(ids), claimable)
                .values(
                    status=RunStatus.RUNNING,
                    lease_owner=owner,
                    lease_expires_at=expires,
                    attempts=Run.attempts + 1,
                    started_at=now,
                )
                .returning(Run.id, Run.sweep_id, Run.config, Run.attempts, Run.max_attempts, Run.priority)
                .execution_options(synchronize_session=False)
            ).all()
        # in claim order: the dispatcher starts them so
        return [
            ClaimedRun(r.id, r.sweep_id, r.config, r.attempts, r.max_attempts, owner, expires, r.priority)
            for r in sorted(rows, key=lambda r: (-r.priority, r.id))
        ]

    @staticmethod
    def _claimable(now: datetime, sweep_id: int | None) -> ColumnElement[bool]:
        claimable = or_(
            and_(Run.status == RunStatus.QUEUED, Run.run_after <= now, Run.cancel_requested.is_(False)),
            and_(
                Run.status == RunStatus.RUNNING,
                Run.lease_expires_at < now,
                Run.cancel_requested.is_(False),
                Run.attempts < Run.max_attempts,
            ),
        )
        return claimable if sweep_id is None else and_(claimable, Run.sweep_id == sweep_id)

    def renew(self, run_id: int, owner: str, lease_seconds: float, attempt: int | None = None) -> bool:
        """Extend our lease; False if the run is no longer running under ``owner``."""
        with self._tx() as s:
            now = db_now(s)
            n = _cas(s, run_id, owner, attempt, lease_expires_at=now + timedelta(seconds=lease_seconds))
        return n == 1

    def reclaim_expired(self) -> int:
        """Expired leases: back to queued (claimable now), or failed when attempts are used up,
        or cancelled when a cancel was requested. Returns how many runs changed."""
        with self._tx() as s:
            now = db_now(s)
            # SKIP LOCKED: rows a claimer holds right now are its business; never wait on them
            expired = s.execute(
                select(Run.id, Run.cancel_requested, Run.attempts, Run.max_attempts, Run.error)
                .where(Run.status == RunStatus.RUNNING, Run.lease_expires_at < now)
                .order_by(Run.id)
                .with_for_update(skip_locked=True)
            ).all()
            for r in expired:
                values: dict[str, Any]
                if r.cancel_requested:
                    values = {"status": RunStatus.CANCELLED, "lease_expires_at": None, "finished_at": now}
                elif r.attempts >= r.max_attempts:
                    note = f"lease expired on the last attempt ({r.attempts} of {r.max_attempts}): worker lost"
                    values = {
                        "status": RunStatus.FAILED,
                        "lease_expires_at": None,
                        "finished_at": now,
                        # its own attempt, so the note is the cause shown (service.failures)
                        "error": error_history(r.error, r.attempts, note),
                    }
                else:
                    values = {
                        "status": RunStatus.QUEUED,
                        "lease_owner": None,
                        "lease_expires_at": None,
                        "run_after": now,
                    }
                s.execute(
                    update(Run)
                    .where(Run.id == r.id, Run.status == RunStatus.RUNNING)
                    .values(**values)
                    .execution_options(synchronize_session=False)
                )
        return len(expired)

    # -- reporting back ------------------------------------------------------------------

    def _held(self, s: Session, run_id: int, owner: str, attempt: int | None = None) -> bool:
        held = s.scalar(select(Run.id).where(*_leased_to(run_id, owner, attempt)).with_for_update())
        return held is not None

    def add_metrics(self, run_id: int, owner: str, metrics: Sequence[Metric], attempt: int | None = None) -> bool:
        """Append learning-curve points while running; False (nothing written) if stale."""
        with self._tx() as s:
            if not self._held(s, run_id, owner, attempt):
                return False
            self._insert_metrics(s, run_id, metrics)
        return True

    @staticmethod
    def _insert_metrics(s: Session, run_id: int, metrics: Sequence[Metric]) -> None:
        metrics = _storable(metrics)
        if metrics:
            s.execute(
                insert(MetricRow),
                [{"run_id": run_id, "step": m.step, "name": m.name, "value": m.value} for m in metrics],
            )

    def complete(
        self,
        run_id: int,
        owner: str,
        result: RunResult,
        metrics: Sequence[Metric] = (),
        attempt: int | None = None,
    ) -> bool:
        """CAS running -> succeeded on (id, owner[, attempt]); writes the result and final
        metrics. False means the lease was lost and nothing was written. ValueError (before
        anything is written) for a result with NaN or inf.

        A cancel requested while the run was running does not undo a result that arrives
        before the dispatcher acts on it: the run ends succeeded with its cancel flag set
        (service/README.md, "Cancelling")."""
        _check_result(result)
        with self._tx() as s:
            now = db_now(s)
            n = _cas(s, run_id, owner, attempt, status=RunStatus.SUCCEEDED, lease_expires_at=None, finished_at=now)
            if n != 1:
                return False
            s.execute(
                insert(Result).values(
                    run_id=run_id,
                    normalized_score=result.normalized_score,
                    mean_return=result.mean_return,
                    collision_rate=result.collision_rate,
                    success_rate=result.success_rate,
                    episodes=result.episodes,
                    returns=list(result.returns),
                    extra=dict(result.extra),
                    created_at=now,
                )
            )
            self._insert_metrics(s, run_id, metrics)
        return True

    def fail(
        self,
        run_id: int,
        owner: str,
        error: str,
        retry_delay_s: float = 5.0,
        retryable: bool = True,
        attempt: int | None = None,
    ) -> RunStatus | None:
        """An application failure: 'queued' again after a backoff while attempts remain and
        the error is ``retryable``, else 'failed'; 'cancelled' if a cancel was pending. The
        error is appended to the run's earlier attempts' errors (`error_history`). None if
        the lease is no longer ours (nothing written)."""
        with self._tx() as s:
            now = db_now(s)
            run = s.execute(
                select(Run.attempts, Run.max_attempts, Run.cancel_requested, Run.error)
                .where(*_leased_to(run_id, owner, attempt))
                .with_for_update()
            ).one_or_none()
            if run is None:
                return None
            values: dict[str, Any] = {
                "error": error_history(run.error, run.attempts, error),
                "lease_expires_at": None,
            }
            if run.cancel_requested:
                values.update(status=RunStatus.CANCELLED, finished_at=now)
            elif run.attempts >= run.max_attempts or not retryable:
                values.update(status=RunStatus.FAILED, finished_at=now)
            else:
                values.update(
                    status=RunStatus.QUEUED,
                    lease_owner=None,
                    run_after=now + timedelta(seconds=retry_delay(retry_delay_s, run.attempts)),
                )
            s.execute(update(Run).where(Run.id == run_id).values(**values).execution_options(synchronize_session=False))
        return RunStatus(values["status"])

    # -- cancellation --------------------------------------------------------------------

    def request_cancel(self, run_id: int) -> RunStatus:
        """queued -> cancelled at once; running -> cancel flag for its dispatcher (status stays
        'running' until it calls mark_cancelled); finished -> InvalidTransition."""
        with self._tx() as s:
            now = db_now(s)
            status = s.scalar(select(Run.status).where(Run.id == run_id).with_for_update())
            if status is None:
                raise NotFound("run", run_id)
            if status.finished:
                raise InvalidTransition(f"run {run_id} is already {status}; cannot cancel")
            values: dict[str, Any] = (
                {"status": RunStatus.CANCELLED, "finished_at": now, "cancel_requested": True}
                if status == RunStatus.QUEUED
                else {"cancel_requested": True}
            )
            s.execute(update(Run).where(Run.id == run_id).values(**values).execution_options(synchronize_session=False))
        return RunStatus.CANCELLED if status == RunStatus.QUEUED else status

    def cancel_requested(self, owner: str) -> list[int]:
        with Session(self._engine) as s:
            return list(
                s.scalars(
                    select(Run.id)
                    .where(
                        Run.lease_owner == owner,
                        Run.status == RunStatus.RUNNING,
                        Run.cancel_requested.is_(True),
                    )
                    .order_by(Run.id)
                )
            )

    def release(self, run_id: int, owner: str, attempt: int | None = None) -> RunStatus | None:
        """Give a run back unfinished (its dispatcher is stopping): 'queued', claimable at
        once and with this attempt not counted, or 'cancelled' if a cancel was pending.
        None if the lease is no longer ours (nothing written)."""
        with self._tx() as s:
            now = db_now(s)
            run = s.execute(
                select(Run.cancel_requested).where(*_leased_to(run_id, owner, attempt)).with_for_update()
            ).one_or_none()
            if run is None:
                return None
            values = _given_back(bool(run.cancel_requested), now)
            s.execute(update(Run).where(Run.id == run_id).values(**values).execution_options(synchronize_session=False))
        return RunStatus(values["status"])

    def release_orphans(self, host: str, alive: Callable[[int], bool]) -> list[int]:
        """Runs leased to a dispatcher on ``host`` whose process is gone (the machine was stopped,
        the service killed with -9), given back as `release` gives them: 'queued' at once with
        that attempt not counted, or 'cancelled' if a cancel was pending. Their leases need not
        have expired: the owner that holds them cannot renew them.

        A lease owner is ``host:pid:nonce`` (workers.dispatcher.default_owner); ``alive(pid)``
        says whether that process still runs. A run of a study that spans many stops of its
        machine is not failed as "worker lost" on its third stop: a stage it was building
        resumes from its checkpoint. A dispatcher of another host is left to its lease, and a
        pid that is alive (or reused) is left too, so the worst case is the lease's expiry,
        which counts the attempt as before. Returns the ids given back."""
        prefix = f"{host}:"
        with self._tx() as s:
            now = db_now(s)
            held = s.execute(
                select(Run.id, Run.lease_owner, Run.cancel_requested)
                .where(Run.status == RunStatus.RUNNING, Run.lease_owner.startswith(prefix, autoescape=True))
                .order_by(Run.id)
                .with_for_update(skip_locked=True)
            ).all()
            released: list[int] = []
            for r in held:
                parts = str(r.lease_owner)[len(prefix) :].split(":")
                if len(parts) != 2 or not parts[0].isdigit() or alive(int(parts[0])):
                    continue
                values = _given_back(bool(r.cancel_requested), now)
                n = _rowcount(
                    s.execute(
                        update(Run)
                        .where(Run.id == r.id, Run.status == RunStatus.RUNNING, Run.lease_owner == r.lease_owner)
                        .values(**values)
                        .execution_options(synchronize_session=False)
                    )
                )
                if n:
                    released.append(r.id)
        return released

    def mark_cancelled(self, run_id: int, owner: str, attempt: int | None = None) -> bool:
        with self._tx() as s:
            now = db_now(s)
            n = _cas(s, run_id, owner, attempt, status=RunStatus.CANCELLED, lease_expires_at=None, finished_at=now)
        return n == 1

    def counts(self) -> dict[RunStatus, int]:
        with Session(self._engine) as s:
            got = {st: n for st, n in s.execute(select(Run.status, func.count()).group_by(Run.status)).tuples()}
        return {status: int(got.get(status, 0)) for status in RUN_STATUSES}

    # -- the artifacts a run builds and uses (service.artifact_records) -----------------------

    def record_artifact(
        self, kind: str, key: str, path: str, size_bytes: int, built_by_run_id: int | None
    ) -> ArtifactInfo:
        """Upsert by (kind, key): a rebuilt artifact replaces path, size, builder and time."""
        return artifact_records.record_artifact(self._engine, kind, key, path, size_bytes, built_by_run_id)

    def find_artifact(self, kind: str, key: str) -> ArtifactInfo | None:
        return artifact_records.find_artifact(self._engine, kind, key)

    def mark_artifact_used(self, kind: str, key: str, run_id: int) -> None:
        """Record that ``run_id`` used the artifact; idempotent."""
        artifact_records.mark_artifact_used(self._engine, kind, key, run_id)
