"""/api/v1/sweeps: submit a sweep (its grid expanded into queued runs), list, show, cancel
and retry one. The views of a sweep's results are in sweep_views.py."""

from __future__ import annotations

from typing import Annotated

from fastapi import Header, Response

from service import sweep_records
from service.deps import ERRORS, EngineDep, IdPath, Limit, Offset, Router, SettingsDep
from service.errors import RequestInvalid
from service.schemas import (
    RetryOut,
    SweepCancelOut,
    SweepCreated,
    SweepDetail,
    SweepPage,
    SweepPatch,
    SweepPatched,
    SweepRequest,
)
from service.sweeps import expand

router = Router(prefix="/sweeps", tags=["sweeps"])


@router.post(
    "",
    status_code=201,
    response_model=SweepCreated,
    responses={
        401: {"description": "token required"},
        409: {"description": "Idempotency-Key reused"},
        413: {"description": "body too large"},
    },
)
def create_sweep(
    body: SweepRequest,
    engine: EngineDep,
    settings: SettingsDep,
    response: Response,
    idempotency_key: Annotated[
        str | None, Header(alias="Idempotency-Key", min_length=1, max_length=200, pattern=r"^[\x21-\x7e]+$")
    ] = None,
) -> SweepCreated:
    """Expand the grid into runs and queue them at the request's priority. A repeat with the
    same Idempotency-Key returns the first request's sweep (200), whatever its priority."""
    request = body.model_dump(mode="json", exclude={"priority"})
    if idempotency_key is not None:
        found = sweep_records.find_idempotent(engine, idempotency_key, sweep_records.request_hash(request))
        if found is not None:
            response.status_code = 200
            return SweepCreated(id=found[0], run_ids=found[1], runs=len(found[1]))
    cells = expand(body.base, body.grid, settings.max_runs)
    if not cells:
        raise RequestInvalid([{"loc": ["body", "grid"], "msg": "the grid makes no runs", "type": "empty_grid"}])
    sweep_id, run_ids, created = sweep_records.create_sweep(
        engine, body.name, request, cells, idempotency_key, priority=body.priority
    )
    if not created:
        response.status_code = 200
    return SweepCreated(id=sweep_id, run_ids=run_ids, runs=len(run_ids))


@router.get("", response_model=SweepPage)
def list_sweeps(engine: EngineDep, limit: Limit = 100, offset: Offset = 0) -> SweepPage:
    items, total = sweep_records.list_sweeps(engine, limit, offset)
    return SweepPage.model_validate({"items": items, "total": total, "limit": limit, "offset": offset})


@router.get("/{sweep_id}", response_model=SweepDetail, responses=ERRORS)
def get_sweep(sweep_id: IdPath, engine: EngineDep) -> SweepDetail:
    """The sweep, with its run counts by status."""
    return SweepDetail.model_validate(sweep_records.sweep_summary(engine, sweep_id))


@router.patch("/{sweep_id}", response_model=SweepPatched, responses=ERRORS)
def patch_sweep(sweep_id: IdPath, body: SweepPatch, engine: EngineDep) -> SweepPatched:
    """Change the sweep's priority: its queued runs are claimed at the new one (higher first,
    then the oldest); running runs keep their leases. Its request and runs are untouched."""
    queued = sweep_records.set_priority(engine, sweep_id, body.priority)
    return SweepPatched(sweep_id=sweep_id, priority=body.priority, queued=queued)


@router.post("/{sweep_id}/retry", response_model=RetryOut, responses=ERRORS)
def retry_sweep(sweep_id: IdPath, engine: EngineDep) -> RetryOut:
    """Requeue the sweep's failed and cancelled runs (never succeeded ones)."""
    sweep_records.sweep_exists(engine, sweep_id)
    return RetryOut(sweep_id=sweep_id, requeued=sweep_records.requeue_sweep(engine, sweep_id))


@router.post("/{sweep_id}/cancel", response_model=SweepCancelOut, responses=ERRORS)
def cancel_sweep(sweep_id: IdPath, engine: EngineDep) -> SweepCancelOut:
    """Cancel the sweep's unfinished runs: queued ones at once, running ones flagged for their
    dispatcher. Finished runs are left as they are (and nothing is deleted)."""
    sweep_records.sweep_exists(engine, sweep_id)
    cancelled, flagged = sweep_records.cancel_sweep(engine, sweep_id)
    return SweepCancelOut(sweep_id=sweep_id, cancelled=cancelled, flagged=flagged)
