"""The runs' reads the API needs: runs listed and shown with their results, curves and the
artifacts they used, queue statistics, and the rows of tables, curves and exports. SQL only;
routes call these. A sweep's life is service/sweep_records.py's, artifacts are
service/artifact_records.py's.

A run, result or the queue comes back as a TypedDict below: the keys and
types are the response schema's (service/schemas.py), so a route validates it into that schema
unchanged and a reader sees what a record holds without running a query. Table and export
rows stay ``dict[str, Any]``: their keys are the config fields a caller names at run time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any, Literal, TypedDict

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from higoc.artifacts import RESULT_SCALARS
from service.errors import NotFound
from service.failures import failure_cause, strip_ansi
from service.fields import TABLE_FIELDS, config_value
from service.progress import ProgressRecord, stage_progress
from service.status import RunStatus
from service.store import (
    RUN_CONFIG_COLUMNS,
    Artifact,
    ArtifactUse,
    MetricRow,
    Result,
    Run,
    utcnow,
)
from service.sweep_records import StatusCounts, status_counts, sweep_exists
from service.tables import REFERENCES_FIELD


class RunConfigRecord(TypedDict):
    """The config knobs `runs` keeps in indexed columns (store.RUN_CONFIG_COLUMNS, same order)."""

    task: str
    quality: str
    algo: str
    label: str
    horizon: int | None
    goal_period: int | None
    goal_noise_prob: float | None
    beta: float | None
    prior_weight: float | None
    goal_model: str | None
    preset: str
    seed: int


class RunRecord(RunConfigRecord):
    id: int
    sweep_id: int | None
    status: RunStatus
    attempts: int
    max_attempts: int
    config_hash: str
    group_key: str
    cancel_requested: bool
    error: str | None  # every attempt's error, tracebacks included, without colour codes
    cause: str | None  # the last attempt's exception line (service.failures.failure_cause)
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    # the result's scores, None without one; off_road_rate also for results recorded before
    # evaluations told leaving the road apart from the other collisions
    normalized_score: float | None
    collision_rate: float | None
    off_road_rate: float | None
    success_rate: float | None
    progress: ProgressRecord | None  # the stage at work while the run runs (service.progress)


Outcome = Literal["crash", "off_road", "success", "time_up"]


class ResultRecord(TypedDict):
    normalized_score: float
    mean_return: float
    collision_rate: float
    off_road_rate: float | None
    success_rate: float
    episodes: int
    returns: list[float]
    outcomes: list[Outcome] | None  # how each episode ended, None where the result lacks the lists
    extra: dict[str, Any]
    created_at: datetime


class ArtifactRefRecord(TypedDict):
    kind: str
    key: str
    built_by_run_id: int | None
    reused: bool  # built by another run (of this sweep or an earlier one), not this one


class RunDetailRecord(RunRecord):
    config: dict[str, Any]
    lease_owner: str | None
    lease_expires_at: datetime | None
    run_after: datetime
    result: ResultRecord | None
    curve: dict[str, list[list[float]]]  # name -> [[step, value], ...] in step order
    artifacts: list[ArtifactRefRecord]


class LeaseRecord(TypedDict):
    run_id: int
    sweep_id: int | None
    owner: str | None
    expires_at: datetime | None
    attempts: int
    cancel_requested: bool


class QueueRecord(TypedDict):
    counts: StatusCounts
    oldest_queued_age_s: float | None
    oldest_queued_run_id: int | None
    leases_held: int
    leases: list[LeaseRecord]


def off_road_rate(extra: Mapping[str, Any] | None) -> float | None:
    """The share of episodes that left the road, from a result's extra (higoc's EvalResult:
    off_road_rate, or its per-episode off_roads); None for a result recorded without them."""
    if not isinstance(extra, Mapping):
        return None
    rate = extra.get("off_road_rate")
    if isinstance(rate, int | float) and not isinstance(rate, bool):
        return float(rate)
    flags = extra.get("off_roads")
    if isinstance(flags, list) and flags:
        return sum(bool(f) for f in flags) / len(flags)
    return None


def episode_outcomes(extra: Mapping[str, Any] | None, episodes: int) -> list[Outcome] | None:
    """How each evaluation episode ended: off_road (left the road, which the collision rate
    counts too), crash (any other collision), success, or time_up (the time limit, neither);
    None when the result does not hold the per-episode crashes and successes."""
    if not isinstance(extra, Mapping):
        return None
    crashes, successes, off = extra.get("crashes"), extra.get("successes"), extra.get("off_roads")
    if not (isinstance(crashes, list) and isinstance(successes, list) and len(crashes) == len(successes) == episodes):
        return None
    if not (isinstance(off, list) and len(off) == episodes):
        off = [False] * episodes
    out: list[Outcome] = []
    for crashed, success, left in zip(crashes, successes, off, strict=True):
        out.append("off_road" if left else "crash" if crashed else "success" if success else "time_up")
    return out


def _run_record(run: Run, res: Result | None = None, artifacts: Path | None = None) -> RunRecord:
    scored = res is not None and run.status == RunStatus.SUCCEEDED
    running = artifacts is not None and run.status == RunStatus.RUNNING
    return RunRecord(
        id=run.id,
        sweep_id=run.sweep_id,
        status=run.status,
        attempts=run.attempts,
        max_attempts=run.max_attempts,
        config_hash=run.config_hash,
        group_key=run.group_key,
        cancel_requested=run.cancel_requested,
        error=None if run.error is None else strip_ansi(run.error),
        cause=failure_cause(run.error),
        created_at=run.created_at,
        started_at=run.started_at,
        finished_at=run.finished_at,
        task=run.task,
        quality=run.quality,
        algo=run.algo,
        label=run.label,
        horizon=run.horizon,
        goal_period=run.goal_period,
        goal_noise_prob=run.goal_noise_prob,
        beta=run.beta,
        prior_weight=run.prior_weight,
        goal_model=run.goal_model,
        preset=run.preset,
        seed=run.seed,
        normalized_score=res.normalized_score if scored and res is not None else None,
        collision_rate=res.collision_rate if scored and res is not None else None,
        off_road_rate=off_road_rate(res.extra) if scored and res is not None else None,
        success_rate=res.success_rate if scored and res is not None else None,
        progress=stage_progress(artifacts, run.config) if running and artifacts is not None else None,
    )


def list_runs(
    engine: Engine, filters: Mapping[str, Any], limit: int, offset: int, artifacts: Path | None = None
) -> tuple[list[RunRecord], int]:
    """Runs matching every given filter (sweep_id, status, any top-level config field), with
    their result's scores and, given the artifact root, each running run's stage progress."""
    conds = [getattr(Run, k) == v for k, v in filters.items() if v is not None]
    with Session(engine) as s:
        total = int(s.scalar(select(func.count()).select_from(Run).where(*conds)) or 0)
        rows = s.execute(
            select(Run, Result)
            .outerjoin(Result, Result.run_id == Run.id)
            .where(*conds)
            .order_by(Run.id)
            .limit(limit)
            .offset(offset)
        ).tuples()
        return [_run_record(r, res, artifacts) for r, res in rows], total


def _result_record(res: Result | None) -> ResultRecord | None:
    if res is None:
        return None
    return ResultRecord(
        normalized_score=res.normalized_score,
        mean_return=res.mean_return,
        collision_rate=res.collision_rate,
        off_road_rate=off_road_rate(res.extra),
        success_rate=res.success_rate,
        episodes=res.episodes,
        returns=res.returns,
        outcomes=episode_outcomes(res.extra, res.episodes),
        extra=res.extra,
        created_at=res.created_at,
    )


def run_detail(engine: Engine, run_id: int, artifacts: Path | None = None) -> RunDetailRecord:
    """A run with its result, curves and the artifacts it used; given the artifact root, the
    stage progress of a running run (service.progress)."""
    with Session(engine) as s:
        run = s.get(Run, run_id)
        if run is None:
            raise NotFound("run", run_id)
        res = s.scalars(select(Result).where(Result.run_id == run_id)).one_or_none()
        curve: dict[str, list[list[float]]] = {}
        for name, step, value in s.execute(
            select(MetricRow.name, MetricRow.step, MetricRow.value)
            .where(MetricRow.run_id == run_id)
            .order_by(MetricRow.name, MetricRow.step, MetricRow.id)
        ):
            curve.setdefault(name, []).append([step, value])
        used = list(
            s.execute(
                select(Artifact.kind, Artifact.key, Artifact.built_by_run_id)
                .join(ArtifactUse, ArtifactUse.artifact_id == Artifact.id)
                .where(ArtifactUse.run_id == run_id)
                .order_by(Artifact.kind)
            ).tuples()
        )
        return RunDetailRecord(
            **_run_record(run, res, artifacts),
            config=run.config,
            lease_owner=run.lease_owner,
            lease_expires_at=run.lease_expires_at,
            run_after=run.run_after,
            result=_result_record(res),
            curve=curve,
            artifacts=[
                ArtifactRefRecord(kind=k, key=key, built_by_run_id=by, reused=by != run_id) for k, key, by in used
            ],
        )


def run_evaluation_key(engine: Engine, run_id: int) -> str | None:
    """The key of the evaluation artifact the run used (its media folder's name), None before it has one."""
    with Session(engine) as s:
        if s.get(Run, run_id) is None:
            raise NotFound("run", run_id)
        return s.scalar(
            select(Artifact.key)
            .join(ArtifactUse, ArtifactUse.artifact_id == Artifact.id)
            .where(ArtifactUse.run_id == run_id, Artifact.kind == "evaluation")
        )


def run_exists(engine: Engine, run_id: int) -> None:
    with Session(engine) as s:
        if s.get(Run, run_id) is None:
            raise NotFound("run", run_id)


def table_rows(engine: Engine, sweep_id: int, metric: str, fields: Sequence[str] = ()) -> list[dict[str, Any]]:
    """One mapping per run of the sweep: its config columns, ``fields`` that are not columns
    (read from the stored config; dotted ones from inside a group), ``id``, ``group_key`` and
    ``metric`` (None unless the run succeeded with a result), and ``references`` (the result's
    normalized-score references, higoc's DatasetMeta.references; None where not recorded)."""
    sweep_exists(engine, sweep_id)
    cols = [getattr(Run, c) for c in RUN_CONFIG_COLUMNS]
    from_config = [f for f in fields if f not in RUN_CONFIG_COLUMNS]
    extra = [Run.config] if from_config else []
    with Session(engine) as s:
        rows = s.execute(
            select(
                Run.id,
                Run.group_key,
                *cols,
                *extra,
                getattr(Result, metric).label("_metric"),
                Result.extra.label("_result_extra"),
                Run.status,
            )
            .outerjoin(Result, Result.run_id == Run.id)
            .where(Run.sweep_id == sweep_id)
            .order_by(Run.id)
        ).all()
    out = []
    for r in rows:
        d = {c: getattr(r, c) for c in RUN_CONFIG_COLUMNS}
        for f in from_config:
            d[f] = config_value(r.config, f)
        d["id"] = r.id
        d["group_key"] = r.group_key
        d[metric] = r._metric if r.status == RunStatus.SUCCEEDED else None
        result_extra = r._result_extra if r.status == RunStatus.SUCCEEDED else None
        d[REFERENCES_FIELD] = result_extra.get("references") if isinstance(result_extra, dict) else None
        out.append(d)
    return out


def metric_names(engine: Engine, sweep_id: int) -> list[str]:
    """The learning-curve names the sweep's runs logged, sorted."""
    with Session(engine) as s:
        return sorted(
            s.scalars(
                select(MetricRow.name).join(Run, Run.id == MetricRow.run_id).where(Run.sweep_id == sweep_id).distinct()
            )
        )


def curve_points(engine: Engine, sweep_id: int, name: str) -> dict[int, list[tuple[int, float]]]:
    """run id -> its (step, value) points of curve ``name``, in step order."""
    out: dict[int, list[tuple[int, float]]] = {}
    with Session(engine) as s:
        for run_id, step, value in s.execute(
            select(MetricRow.run_id, MetricRow.step, MetricRow.value)
            .join(Run, Run.id == MetricRow.run_id)
            .where(Run.sweep_id == sweep_id, MetricRow.name == name)
            .order_by(MetricRow.run_id, MetricRow.step, MetricRow.id)
        ):
            out.setdefault(int(run_id), []).append((int(step), float(value)))
    return out


def export_rows(engine: Engine, sweep_id: int) -> list[dict[str, Any]]:
    """One flat mapping per run of the sweep: id, status, attempts, the failure's cause and its
    error (service.failures), every config field
    (groups flattened with dots), the result's metrics and the last value of each learning
    curve (``final:<name>``). Missing values are None."""
    sweep_exists(engine, sweep_id)
    with Session(engine) as s:
        runs = s.execute(
            select(
                Run.id, Run.status, Run.attempts, Run.error, Run.config, *[getattr(Result, m) for m in RESULT_SCALARS]
            )
            .outerjoin(Result, Result.run_id == Run.id)
            .where(Run.sweep_id == sweep_id)
            .order_by(Run.id)
        ).all()
        last_step = (
            select(MetricRow.run_id, MetricRow.name, func.max(MetricRow.step).label("step"))
            .join(Run, Run.id == MetricRow.run_id)
            .where(Run.sweep_id == sweep_id)
            .group_by(MetricRow.run_id, MetricRow.name)
            .subquery()
        )
        finals: dict[int, dict[str, float]] = {}
        for run_id, name, value in s.execute(
            select(MetricRow.run_id, MetricRow.name, MetricRow.value)
            .join(
                last_step,
                (last_step.c.run_id == MetricRow.run_id)
                & (last_step.c.name == MetricRow.name)
                & (last_step.c.step == MetricRow.step),
            )
            .order_by(MetricRow.id)
        ):
            finals.setdefault(int(run_id), {})[f"final:{name}"] = float(value)  # the last write wins
    out = []
    for r in runs:
        row: dict[str, Any] = {
            "run_id": r.id,
            "status": r.status,
            "attempts": r.attempts,
            "cause": failure_cause(r.error),
            "error": None if r.error is None else strip_ansi(r.error),
        }
        row.update({f: config_value(r.config, f) for f in TABLE_FIELDS})
        row.update({m: getattr(r, m) for m in RESULT_SCALARS})
        row.update(finals.get(r.id, {}))
        out.append(row)
    return out


def queue_stats(engine: Engine, leases_shown: int = 100) -> QueueRecord:
    """Counts by status, the oldest queued run's age, and the leases held (running runs,
    soonest expiry first; at most ``leases_shown`` of them listed)."""
    now = utcnow()
    with Session(engine) as s:
        counts = status_counts(s)
        oldest_row = s.execute(
            select(Run.id, Run.created_at)
            .where(Run.status == RunStatus.QUEUED)
            .order_by(Run.created_at, Run.id)
            .limit(1)
        ).first()
        leases = [
            LeaseRecord(run_id=rid, sweep_id=sid, owner=owner, expires_at=exp, attempts=att, cancel_requested=cr)
            for rid, sid, owner, exp, att, cr in s.execute(
                select(Run.id, Run.sweep_id, Run.lease_owner, Run.lease_expires_at, Run.attempts, Run.cancel_requested)
                .where(Run.status == RunStatus.RUNNING)
                .order_by(Run.lease_expires_at, Run.id)
                .limit(leases_shown)
            )
        ]
    oldest: datetime | None = None if oldest_row is None else oldest_row[1]
    if oldest is not None and oldest.tzinfo is None:
        oldest = oldest.replace(tzinfo=now.tzinfo)
    return QueueRecord(
        counts=counts,
        oldest_queued_age_s=None if oldest is None else max((now - oldest).total_seconds(), 0.0),
        oldest_queued_run_id=None if oldest_row is None else oldest_row[0],
        leases_held=counts[RunStatus.RUNNING],
        leases=leases,
    )
