"""/api/v1/runs: list runs filtered by sweep, status and config fields; show one; cancel one."""

from __future__ import annotations

from fastapi import Request, Response

from service import media, records
from service.deps import (
    ERRORS,
    EngineDep,
    FloatFilter,
    IdPath,
    IntFilter,
    Limit,
    Offset,
    QueueDep,
    Router,
    SettingsDep,
    TextFilter,
)
from service.filestream import descriptor_response
from service.schemas import CancelOut, MediaOut, MediaPage, RunDetail, RunPage
from service.status import RunStatus

router = Router(prefix="/runs", tags=["runs"])


@router.get("", response_model=RunPage)
def list_runs(
    engine: EngineDep,
    settings: SettingsDep,
    sweep_id: IntFilter = None,
    status: RunStatus | None = None,
    task: TextFilter = None,
    quality: TextFilter = None,
    algo: TextFilter = None,
    label: TextFilter = None,
    horizon: IntFilter = None,
    goal_period: IntFilter = None,
    goal_noise_prob: FloatFilter = None,
    beta: FloatFilter = None,
    prior_weight: FloatFilter = None,
    goal_model: TextFilter = None,
    preset: TextFilter = None,
    seed: IntFilter = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> RunPage:
    """Runs, oldest first, filtered by sweep, status and any top-level config field; with each
    one's scores and a running run's stage progress."""
    filters = {
        "sweep_id": sweep_id,
        "status": status,
        "task": task,
        "quality": quality,
        "algo": algo,
        "label": label,
        "horizon": horizon,
        "goal_period": goal_period,
        "goal_noise_prob": goal_noise_prob,
        "beta": beta,
        "prior_weight": prior_weight,
        "goal_model": goal_model,
        "preset": preset,
        "seed": seed,
    }
    items, total = records.list_runs(engine, filters, limit, offset, settings.artifacts)
    return RunPage.model_validate({"items": items, "total": total, "limit": limit, "offset": offset})


@router.get("/{run_id}", response_model=RunDetail, responses=ERRORS)
def get_run(run_id: IdPath, engine: EngineDep, settings: SettingsDep) -> RunDetail:
    """Config, status, attempts, error, result, learning curves (name -> [[step, value]]) and,
    while it runs, its stage's progress."""
    return RunDetail.model_validate(records.run_detail(engine, run_id, settings.artifacts))


@router.post("/{run_id}/cancel", response_model=CancelOut, responses=ERRORS)
def cancel_run(run_id: IdPath, queue: QueueDep) -> CancelOut:
    """A queued run is cancelled at once; a running one is flagged for its dispatcher to stop.
    409 once finished."""
    new = queue.request_cancel(run_id)
    return CancelOut(id=run_id, status=new, cancel_requested=True)


MEDIA_HOW = (
    "made on request from the CLI, on a machine that sees the artifact root: higoc render RUN_ID "
    "[--episode K] (an evaluation episode as a GIF), higoc plot value-map RUN_ID, higoc plot subgoals RUN_ID "
    "[--against RUN_ID]"
)


@router.get("/{run_id}/media", response_model=MediaPage, responses=ERRORS)
def list_run_media(run_id: IdPath, engine: EngineDep, settings: SettingsDep) -> MediaPage:
    """The pictures drawn of this run (episode GIFs, value map, sub-goal samples), in its media folder."""
    key = records.run_evaluation_key(engine, run_id)
    items = [
        MediaOut(**m, url=f"/api/v1/runs/{run_id}/media/{m['name']}") for m in media.list_media(settings.artifacts, key)
    ]
    return MediaPage(items=items, evaluation_key=key, how=MEDIA_HOW)


# A picture, not a page (issue 35): an SVG or a PDF opened on its own would be a document of
# this origin (an SVG's form could post to the service). The CSP sandboxes whatever a browser
# makes of it (no script, no form, no frame around it), nosniff keeps it the type it is sent
# as, and those two types come as attachments, so that their URL opened alone is a download;
# an <img> on the run page still draws the SVG (the disposition governs navigation only).
MEDIA_CSP = "default-src 'none'; style-src 'unsafe-inline'; sandbox; form-action 'none'; frame-ancestors 'none'"


@router.get(
    "/{run_id}/media/{name}",
    response_class=Response,
    responses={**ERRORS, 200: {"content": {t: {} for t in media.MEDIA_TYPES.values()}}},
)
def get_run_media(run_id: IdPath, name: str, request: Request, engine: EngineDep, settings: SettingsDep) -> Response:
    """One picture of the run (404 for a name its media folder does not hold, or reached
    through a link); one byte range is a 206."""
    picture = media.open_media(settings.artifacts, records.run_evaluation_key(engine, run_id), name)
    disposition = "attachment" if picture.media_type in media.DOCUMENT_TYPES else "inline"
    headers = {
        "Cache-Control": "no-cache",
        "Content-Security-Policy": MEDIA_CSP,
        "X-Content-Type-Options": "nosniff",
        "Content-Disposition": f'{disposition}; filename="{picture.name}"',  # the name is [a-z0-9._-] only
    }
    return descriptor_response(
        picture.fd,
        picture.size_bytes,
        picture.mtime,
        picture.media_type,
        request.headers,
        headers,
    )
