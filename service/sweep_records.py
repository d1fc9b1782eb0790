"""A sweep's life in the store: created (its runs queued, once per Idempotency-Key),
summarised, listed, cancelled and requeued. SQL only; the routes call these.

What one run's lease and attempts mean is the queue's (service.queue.RunQueue); cancelling
a sweep flags its running runs the way RunQueue.request_cancel flags one, and the dispatcher
that holds each lease ends it. Expanding a request into runs is service.sweeps'.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from datetime import datetime
from typing import Any, TypedDict, cast

from sqlalchemy import Engine, func, insert, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.errors import Conflict, NotFound
from service.status import RUN_STATUSES, RunStatus
from service.store import RUN_CONFIG_COLUMNS, Run, Sweep, db_now, utcnow, write_engine, write_session
from service.sweeps import Cell

StatusCounts = dict[RunStatus, int]  # every status, 0 when no run has it


class SweepRecord(TypedDict):
    id: int
    name: str
    created_at: datetime
    priority: int
    runs: int
    counts: StatusCounts


class SweepSummary(SweepRecord):
    idempotency_key: str | None
    request: dict[str, Any]


def request_hash(request: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(request, sort_keys=True).encode()).hexdigest()


def find_idempotent(engine: Engine, key: str, req_hash: str) -> tuple[int, list[int]] | None:
    """The sweep an earlier request with this Idempotency-Key made, if any; Conflict when the
    key was used for a different request."""
    with Session(engine) as s:
        sweep = s.scalars(select(Sweep).where(Sweep.idempotency_key == key)).one_or_none()
        if sweep is None:
            return None
        if sweep.request_hash != req_hash:
            raise Conflict("Idempotency-Key was already used for a different sweep request")
        ids = list(s.scalars(select(Run.id).where(Run.sweep_id == sweep.id).order_by(Run.id)))
        return sweep.id, ids


def create_sweep(
    engine: Engine,
    name: str,
    request: Mapping[str, Any],
    cells: list[Cell],
    idempotency_key: str | None,
    max_attempts: int = 3,
    priority: int = 0,
) -> tuple[int, list[int], bool]:
    """Store the sweep and one queued run per cell, at ``priority`` (the queue claims higher
    first). Returns (id, run ids, created); a racing request with the same Idempotency-Key
    gets the first one's sweep (created False), at the first one's priority."""
    req_hash = request_hash(request)
    if idempotency_key is not None:
        found = find_idempotent(engine, idempotency_key, req_hash)
        if found is not None:
            return (*found, False)
    now = utcnow()
    try:
        with Session(write_engine(engine)) as s, s.begin():
            sweep = Sweep(
                name=name,
                request=dict(request),
                request_hash=req_hash,
                idempotency_key=idempotency_key,
                created_at=now,
                priority=priority,
            )
            s.add(sweep)
            s.flush()
            rows = []
            for cell in cells:
                cfg = cell.config
                d = cfg.to_dict()
                rows.append(
                    {
                        "sweep_id": sweep.id,
                        "config": d,
                        "config_hash": cfg.config_hash(),
                        "group_key": cfg.group_key(),
                        "status": RunStatus.QUEUED,
                        "attempts": 0,
                        "max_attempts": max_attempts,
                        "run_after": now,
                        "cancel_requested": False,
                        "created_at": now,
                        "priority": priority,
                        **{c: d[c] for c in RUN_CONFIG_COLUMNS},
                    }
                )
            if rows:
                s.execute(insert(Run), rows)
            ids = list(s.scalars(select(Run.id).where(Run.sweep_id == sweep.id).order_by(Run.id)))
            sweep_id = sweep.id
    except IntegrityError:
        if idempotency_key is None:
            raise
        found = find_idempotent(engine, idempotency_key, req_hash)
        if found is None:
            raise
        return (*found, False)
    return sweep_id, ids, True


def status_counts(s: Session, sweep_id: int | None = None) -> StatusCounts:
    q = select(Run.status, func.count()).group_by(Run.status)
    if sweep_id is not None:
        q = q.where(Run.sweep_id == sweep_id)
    got = {st: n for st, n in s.execute(q).tuples()}
    return {st: int(got.get(st, 0)) for st in RUN_STATUSES}


def sweep_summary(engine: Engine, sweep_id: int) -> SweepSummary:
    with Session(engine) as s:
        sweep = s.get(Sweep, sweep_id)
        if sweep is None:
            raise NotFound("sweep", sweep_id)
        counts = status_counts(s, sweep_id)
        return SweepSummary(
            id=sweep.id,
            name=sweep.name,
            created_at=sweep.created_at,
            priority=sweep.priority,
            idempotency_key=sweep.idempotency_key,
            runs=sum(counts.values()),
            counts=counts,
            request=sweep.request,
        )


def list_sweeps(engine: Engine, limit: int, offset: int) -> tuple[list[SweepRecord], int]:
    with Session(engine) as s:
        total = int(s.scalar(select(func.count()).select_from(Sweep)) or 0)
        sweeps = list(s.scalars(select(Sweep).order_by(Sweep.id).limit(limit).offset(offset)))
        counts: dict[int, StatusCounts] = {sw.id: dict.fromkeys(RUN_STATUSES, 0) for sw in sweeps}
        if sweeps:
            for sid, st, n in s.execute(  # sweep_id is never None here: filtered by IN
                select(Run.sweep_id, Run.status, func.count())
                .where(Run.sweep_id.in_(list(counts)))
                .group_by(Run.sweep_id, Run.status)
            ):
                counts[cast(int, sid)][st] = int(n)
        items = [
            SweepRecord(
                id=sw.id,
                name=sw.name,
                created_at=sw.created_at,
                priority=sw.priority,
                runs=sum(counts[sw.id].values()),
                counts=counts[sw.id],
            )
            for sw in sweeps
        ]
    return items, total


def set_priority(engine: Engine, sweep_id: int, priority: int) -> int:
    """The sweep's priority, and its runs' (each holds a copy: RunQueue.claim orders by it).
    A run already claimed keeps its lease; retried or requeued later, it has the new one.
    Returns how many of its runs are queued (what the change reorders)."""
    with write_session(engine) as s:
        sweep = s.get(Sweep, sweep_id)
        if sweep is None:
            raise NotFound("sweep", sweep_id)
        sweep.priority = priority
        s.execute(
            update(Run)
            .where(Run.sweep_id == sweep_id)
            .values(priority=priority)
            .execution_options(synchronize_session=False)
        )
        return int(s.scalar(select(func.count()).where(Run.sweep_id == sweep_id, Run.status == RunStatus.QUEUED)) or 0)


def sweep_exists(engine: Engine, sweep_id: int) -> None:
    with Session(engine) as s:
        if s.get(Sweep, sweep_id) is None:
            raise NotFound("sweep", sweep_id)


def cancel_sweep(engine: Engine, sweep_id: int) -> tuple[list[int], list[int]]:
    """Cancel what of a sweep has not finished: queued runs become cancelled at once,
    running ones get the cancel flag for their dispatcher (as ``RunQueue.request_cancel``);
    finished runs are left as they are. Returns (cancelled ids, flagged ids)."""
    with write_session(engine) as s:
        now = db_now(s)
        rows = list(
            s.execute(
                select(Run.id, Run.status)
                .where(Run.sweep_id == sweep_id, Run.status.in_((RunStatus.QUEUED, RunStatus.RUNNING)))
                .order_by(Run.id)
                .with_for_update()
            ).tuples()
        )
        queued = [rid for rid, st in rows if st == RunStatus.QUEUED]
        running = [rid for rid, st in rows if st == RunStatus.RUNNING]
        if queued:
            s.execute(
                update(Run)
                .where(Run.id.in_(queued), Run.status == RunStatus.QUEUED)
                .values(status=RunStatus.CANCELLED, finished_at=now, cancel_requested=True)
                .execution_options(synchronize_session=False)
            )
        if running:
            s.execute(
                update(Run)
                .where(Run.id.in_(running), Run.status == RunStatus.RUNNING)
                .values(cancel_requested=True)
                .execution_options(synchronize_session=False)
            )
    return queued, running


def requeue_sweep(engine: Engine, sweep_id: int) -> list[int]:
    """Failed and cancelled runs of a sweep back to queued with fresh attempts; succeeded,
    queued and running runs are left alone. Returns the requeued ids."""
    with write_session(engine) as s:
        now = db_now(s)
        ids = list(
            s.scalars(
                select(Run.id)
                .where(Run.sweep_id == sweep_id, Run.status.in_((RunStatus.FAILED, RunStatus.CANCELLED)))
                .order_by(Run.id)
                .with_for_update()
            )
        )
        if ids:
            s.execute(
                update(Run)
                .where(Run.id.in_(ids), Run.status.in_((RunStatus.FAILED, RunStatus.CANCELLED)))
                .values(
                    status=RunStatus.QUEUED,
                    attempts=0,
                    cancel_requested=False,
                    lease_owner=None,
                    lease_expires_at=None,
                    run_after=now,
                    finished_at=None,
                )
                .execution_options(synchronize_session=False)
            )
    return ids
