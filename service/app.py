"""The REST API (FastAPI) over the store and queue: sweeps, runs, tables, artifacts, queue.

`create_app(settings)` builds everything; nothing is created at import. Migrations run at
startup. Routes are thin: parse, call one function of service.records / service.queue, return
a typed schema. Bad input is a 4xx naming the field and the rule, never a 500.
"""

from __future__ import annotations

import hmac
import ipaddress
from collections.abc import AsyncIterator, Awaitable, Callable, MutableMapping
from contextlib import asynccontextmanager
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Path, Query, Request, status
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Engine
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import analysis, dashboard, records, tables
from service.errors import Conflict, InvalidTransition, NotFound, RequestInvalid
from service.queue import RunQueue
from service.schemas import (
    MAX_NESTING,
    ArtifactKind,
    ArtifactPage,
    CancelOut,
    CompareOut,
    CurvesOut,
    Health,
    IqmPage,
    QueueOut,
    RetryOut,
    RunDetail,
    RunPage,
    RunStatus,
    SweepCancelOut,
    SweepCreated,
    SweepDetail,
    SweepPage,
    SweepRequest,
    TableOut,
)
from service.settings import Settings
from service.store import make_engine, upgrade
from service.sweeps import expand

API_PREFIX = "/api/v1"
MAX_ID = 2**31 - 1  # ids, offsets and id filters: PostgreSQL's INTEGER columns
Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
ASGIApp = Callable[[Scope, Callable[[], Awaitable[Message]], Callable[[Message], Awaitable[None]]], Awaitable[None]]

IdPath = Annotated[int, Path(ge=1, le=MAX_ID, description="database id")]
Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=MAX_ID)]
TextFilter = Annotated[str | None, Query(max_length=200, pattern=r"^[^\x00]*$")]
IntFilter = Annotated[int | None, Query(ge=0, le=MAX_ID)]
FloatFilter = Annotated[float | None, Query(allow_inf_nan=False, ge=-1e300, le=1e300)]


class BodyLimit:
    """Refuse request bodies over ``limit`` bytes (413) before the app parses them, whether
    or not the client sent Content-Length."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def _refuse(self, scope: Scope, receive: Any, send: Any, code: int, msg: str) -> None:
        resp = JSONResponse(
            {"detail": [{"loc": ["body"], "msg": msg, "type": "body_too_large" if code == 413 else "bad_request"}]},
            status_code=code,
        )
        await resp(scope, receive, send)

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        too_large = f"request body larger than {self.limit} bytes (HIGOC_MAX_BODY_BYTES)"
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await self._refuse(scope, receive, send, 400, "Content-Length is not an integer")
                    return
                if declared > self.limit:
                    await self._refuse(scope, receive, send, 413, too_large)
                    return
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            size += len(body)
            if size > self.limit:
                await self._refuse(scope, receive, send, 413, too_large)
                return
            chunks.append(body)
            more = message.get("more_body", False)
        data = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": data, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


def _host_is_loopback(host: str) -> bool:
    """``host`` (a Host header or a URL's host, maybe with a port) names this machine only.
    Names are never resolved, unlike the CLI's `is_loopback`: a rebinding name resolves to
    127.0.0.1 by design."""
    host = host.strip().lower()
    if host.startswith("["):  # [::1]:8000
        host = host[1:].split("]", 1)[0]
    elif host.count(":") == 1:  # 127.0.0.1:8000, localhost:8000
        host = host.split(":", 1)[0]
    if host in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LoopbackGuard:
    """Without HIGOC_API_TOKEN the service is open, so it answers this machine only, whoever
    started it (``higoc api``, or uvicorn on the factory directly):

    - bound beyond loopback: every request is refused (403);
    - a Host header that is not a loopback name (DNS rebinding: a page on evil.example whose
      name resolves to 127.0.0.1 would otherwise read every GET): 403;
    - a write (POST, PUT, PATCH, DELETE) a browser sends from another site (its Origin, or
      Sec-Fetch-Site: cross-site; a plain HTML form can POST a cancel): 403;
    - a write from another origin of this machine (an Origin whose host:port is not the Host
      header's, or Sec-Fetch-Site: same-site): 403, so that only the dashboard's own pages
      can press its cancel and retry buttons.

    With a token, writes need it and the service may listen anywhere; this guard stands aside.
    """

    WRITES = frozenset({"POST", "PUT", "PATCH", "DELETE"})

    def __init__(self, app: ASGIApp, token_set: bool) -> None:
        self.app = app
        self.token_set = token_set

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if self.token_set or scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        why = self._refusal(scope)
        if why is None:
            await self.app(scope, receive, send)
            return
        resp = JSONResponse({"detail": why}, status_code=403)
        await resp(scope, receive, send)

    def _refusal(self, scope: Scope) -> str | None:
        server = scope.get("server")
        if server is not None and not _host_is_loopback(str(server[0])):
            return "this service has no HIGOC_API_TOKEN and answers on loopback only; set a token to listen on " + str(
                server[0]
            )
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host")
        if host is not None and not _host_is_loopback(host):
            return f"Host {host!r} is not this machine (without HIGOC_API_TOKEN only loopback names are served)"
        if scope["method"] in self.WRITES:
            origin = headers.get("origin")
            if origin is not None and origin != "null":
                origin_host = origin.split("://", 1)[-1].split("/", 1)[0]
                if not _host_is_loopback(origin_host):
                    return f"cross-site request from {origin!r} refused (set HIGOC_API_TOKEN for remote clients)"
                if host is not None and origin_host.lower() != host.strip().lower():
                    # another port of this machine is another web app (a notebook, a dev
                    # server): its pages may not press the dashboard's buttons either
                    return f"cross-origin request from {origin!r} refused: only this service's own pages may write"
            elif origin == "null" or headers.get("sec-fetch-site") == "cross-site":
                return "cross-site request refused (set HIGOC_API_TOKEN for remote clients)"
            if headers.get("sec-fetch-site") in ("cross-site", "same-site"):
                return "cross-origin request refused: only this service's own pages may write"
        return None


def _engine(request: Request) -> Engine:
    engine: Engine = request.app.state.engine
    return engine


def _queue(request: Request) -> RunQueue:
    queue: RunQueue = request.app.state.queue
    return queue


def _settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


EngineDep = Annotated[Engine, Depends(_engine)]
QueueDep = Annotated[RunQueue, Depends(_queue)]
SettingsDep = Annotated[Settings, Depends(_settings)]
_bearer = HTTPBearer(auto_error=False, description="HIGOC_API_TOKEN, when the service has one")


def _require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    _check_token(settings, credentials.credentials if credentials is not None else "")


def _check_token(settings: Settings, given: str) -> None:
    """401 unless ``given`` is the service's token (or the service has none)."""
    token = settings.token
    if token is None:
        return
    if not hmac.compare_digest(given.encode(), token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong bearer token (Authorization: Bearer <HIGOC_API_TOKEN>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


AuthDep = Depends(_require_token)
READS = frozenset({"GET", "HEAD", "OPTIONS"})


def _writes_need_the_token(request: Request, settings: SettingsDep) -> None:
    """App-wide: every route but reads needs the token, so a route added later starts closed.
    (The routes that write also declare AuthDep, which puts the bearer scheme in /docs.)"""
    if request.method in READS:
        return
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    _check_token(settings, given.strip() if scheme.lower() == "bearer" else "")


ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"description": "unknown id"},
    409: {"description": "invalid transition"},
}

sweeps = APIRouter(prefix="/sweeps", tags=["sweeps"])
runs = APIRouter(prefix="/runs", tags=["runs"])
misc = APIRouter(tags=["service"])


@sweeps.post(
    "",
    status_code=201,
    response_model=SweepCreated,
    dependencies=[AuthDep],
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
    """Expand the grid into runs and queue them. A repeat with the same Idempotency-Key
    returns the first request's sweep (200)."""
    request = body.model_dump(mode="json")
    if idempotency_key is not None:
        found = records.find_idempotent(engine, idempotency_key, records.request_hash(request))
        if found is not None:
            response.status_code = 200
            return SweepCreated(id=found[0], run_ids=found[1], runs=len(found[1]))
    cells = expand(body.base, body.grid, settings.max_runs)
    if not cells:
        raise RequestInvalid([{"loc": ["body", "grid"], "msg": "the grid makes no runs", "type": "empty_grid"}])
    sweep_id, run_ids, created = records.create_sweep(engine, body.name, request, cells, idempotency_key)
    if not created:
        response.status_code = 200
    return SweepCreated(id=sweep_id, run_ids=run_ids, runs=len(run_ids))


@sweeps.get("", response_model=SweepPage)
def list_sweeps(engine: EngineDep, limit: Limit = 100, offset: Offset = 0) -> SweepPage:
    items, total = records.list_sweeps(engine, limit, offset)
    return SweepPage.model_validate({"items": items, "total": total, "limit": limit, "offset": offset})


@sweeps.get("/{sweep_id}", response_model=SweepDetail, responses=ERRORS)
def get_sweep(sweep_id: IdPath, engine: EngineDep) -> SweepDetail:
    """The sweep, with its run counts by status."""
    return SweepDetail.model_validate(records.sweep_summary(engine, sweep_id))


@sweeps.post("/{sweep_id}/retry", response_model=RetryOut, dependencies=[AuthDep], responses=ERRORS)
def retry_sweep(sweep_id: IdPath, engine: EngineDep, queue: QueueDep) -> RetryOut:
    """Requeue the sweep's failed and cancelled runs (never succeeded ones)."""
    records.sweep_exists(engine, sweep_id)
    return RetryOut(sweep_id=sweep_id, requeued=queue.requeue_sweep(sweep_id))


@sweeps.post("/{sweep_id}/cancel", response_model=SweepCancelOut, dependencies=[AuthDep], responses=ERRORS)
def cancel_sweep(sweep_id: IdPath, engine: EngineDep, queue: QueueDep) -> SweepCancelOut:
    """Cancel the sweep's unfinished runs: queued ones at once, running ones flagged for their
    dispatcher. Finished runs are left as they are (and nothing is deleted)."""
    records.sweep_exists(engine, sweep_id)
    cancelled, flagged = queue.cancel_sweep(sweep_id)
    return SweepCancelOut(sweep_id=sweep_id, cancelled=cancelled, flagged=flagged)


TABLE_MEDIA = {"csv": "text/csv", "markdown": "text/markdown", "latex": "application/x-latex"}
MetricName = Literal["normalized_score", "mean_return", "collision_rate", "success_rate"]
FieldsQuery = Annotated[
    str, Query(max_length=500, description="comma-separated config fields (policy.steps for a group's)")
]
Reps = Annotated[int, Query(ge=100, le=100_000, description="bootstrap resamples")]
Level = Annotated[float, Query(ge=0.5, le=0.999, description="interval coverage")]
_TOP_FIELDS = ", ".join(f for f in tables.TABLE_FIELDS if "." not in f)


def _fields(param: str, text: str) -> list[str]:
    names = [f.strip() for f in text.split(",") if f.strip()]
    if not names:
        raise RequestInvalid(
            [{"loc": ["query", param], "msg": "name at least one config field", "type": "value_error"}]
        )
    bad = [f for f in names if f not in tables.TABLE_FIELDS]
    if bad:
        raise RequestInvalid(
            [
                {
                    "loc": ["query", param],
                    "type": "value_error",
                    "msg": f"unknown field {bad[0]!r}; must be a config field ({_TOP_FIELDS}) or a group's field "
                    "written group.field (policy.steps, data.episodes, planner.population, ...)",
                }
            ]
        )
    if len(set(names)) != len(names):
        raise RequestInvalid([{"loc": ["query", param], "msg": "a field is named twice", "type": "value_error"}])
    return names


@sweeps.get(
    "/{sweep_id}/table",
    response_model=TableOut,
    responses={**ERRORS, 200: {"content": {m: {"schema": {"type": "string"}} for m in TABLE_MEDIA.values()}}},
)
def sweep_table(
    sweep_id: IdPath,
    engine: EngineDep,
    rows: FieldsQuery = "quality,horizon",
    cols: FieldsQuery = "label",
    metric: MetricName = "normalized_score",
    format: Literal["json", "csv", "markdown", "latex"] = "json",
    digits: Annotated[int | None, Query(ge=0, le=10, description="decimals in text formats")] = None,
    interval: Annotated[
        Literal["std", "ci"],
        Query(
            description="std: mean ± sample std; ci: also a 95 % bootstrap interval of the mean over "
            "seeds, shown in place of the std in text formats"
        ),
    ] = "std",
) -> Any:
    """Mean ± one sample standard deviation (ddof=1) and n over seeds per cell; cells with no
    result are missing (null, "-", empty), never zero. Rows and columns: any config field."""
    row_fields = _fields("rows", rows)
    col_fields = _fields("cols", cols)
    if set(row_fields) & set(col_fields):
        raise RequestInvalid(
            [{"loc": ["query", "cols"], "msg": "a field cannot be both a row and a column", "type": "value_error"}]
        )
    table = tables.build_table(
        records.table_rows(engine, sweep_id, metric, [*row_fields, *col_fields]),
        metric,
        row_fields,
        col_fields,
        interval,
    )
    out = tables.render(table, format, digits)
    if isinstance(out, dict):
        return TableOut.model_validate(out)
    return PlainTextResponse(out, media_type=TABLE_MEDIA[format])


@sweeps.get("/{sweep_id}/curves", response_model=CurvesOut, responses=ERRORS)
def sweep_curves(
    sweep_id: IdPath,
    engine: EngineDep,
    metric: Annotated[
        str | None,
        Query(
            max_length=200,
            pattern=r"^[^\x00]*$",
            description="a curve's name (default: curve/normalized_score, else the first)",
        ),
    ] = None,
    group_by: FieldsQuery = "label",
) -> CurvesOut:
    """Learning curves of the sweep's runs grouped by config fields: at each gradient step the
    mean over seeds, the sample std (the band is mean ± std) and n."""
    fields = _fields("group_by", group_by)
    records.sweep_exists(engine, sweep_id)
    names = records.metric_names(engine, sweep_id)
    if metric is None:
        metric = "curve/normalized_score" if "curve/normalized_score" in names else (names[0] if names else None)
    elif metric not in names:
        raise RequestInvalid(
            [
                {
                    "loc": ["query", "metric"],
                    "type": "value_error",
                    "msg": f"no run of this sweep logged {metric!r}; logged: {', '.join(names) or 'none'}",
                }
            ]
        )
    groups = (
        []
        if metric is None
        else analysis.curve_groups(
            records.table_rows(engine, sweep_id, "normalized_score", fields),
            records.curve_points(engine, sweep_id, metric),
            fields,
        )
    )
    return CurvesOut.model_validate({"metric": metric, "group_by": fields, "names": names, "groups": groups})


def _one_field(param: str, text: str) -> str:
    names = _fields(param, text)
    if len(names) != 1:
        raise RequestInvalid([{"loc": ["query", param], "msg": "name exactly one config field", "type": "value_error"}])
    return names[0]


@sweeps.get("/{sweep_id}/compare", response_model=CompareOut, responses=ERRORS)
def sweep_compare(
    sweep_id: IdPath,
    engine: EngineDep,
    a: Annotated[
        str, Query(min_length=1, max_length=200, pattern=r"^[^\x00]*$", description="a value of field ('-' for none)")
    ],
    b: Annotated[str, Query(min_length=1, max_length=200, pattern=r"^[^\x00]*$", description="another value of field")],
    field: Annotated[str, Query(max_length=200, description="the config field whose values are compared")] = "label",
    metric: MetricName = "normalized_score",
    reps: Reps = 10_000,
    level: Level = 0.95,
) -> CompareOut:
    """a - b on a metric, paired by seed (a side spanning several cells averages them per seed):
    the mean difference, its percentile bootstrap interval over seeds, P(improvement) (share of
    seeds where a beats b), and each side's IQM with a stratified bootstrap interval."""
    name = _one_field("field", field)
    if a == b:
        raise RequestInvalid([{"loc": ["query", "b"], "msg": "a and b must differ", "type": "value_error"}])
    rows = records.table_rows(engine, sweep_id, metric, [name])
    try:
        out = analysis.compare(rows, name, a, b, metric, reps, level)
    except ValueError as exc:
        side = str(exc).split(":", 1)[0]
        raise RequestInvalid(
            [{"loc": ["query", side if side in ("a", "b") else "b"], "msg": str(exc), "type": "value_error"}]
        ) from None
    return CompareOut.model_validate(out)


@sweeps.get("/{sweep_id}/iqm", response_model=IqmPage, responses=ERRORS)
def sweep_iqm(
    sweep_id: IdPath,
    engine: EngineDep,
    field: Annotated[str, Query(max_length=200)] = "label",
    metric: MetricName = "normalized_score",
    reps: Reps = 10_000,
    level: Level = 0.95,
) -> IqmPage:
    """Interquartile mean of the metric for each value of a field (rliable), with a stratified
    bootstrap interval: runs are resampled within their cell (runs that differ only by seed)."""
    name = _one_field("field", field)
    rows = records.table_rows(engine, sweep_id, metric, [name])
    return IqmPage.model_validate(
        {
            "field": name,
            "metric": metric,
            "level": level,
            "reps": reps,
            "items": analysis.iqm_by(rows, name, metric, reps, level),
        }
    )


@sweeps.get("/{sweep_id}/export", responses={**ERRORS, 200: {"content": {"text/csv": {"schema": {"type": "string"}}}}})
def sweep_export(sweep_id: IdPath, engine: EngineDep, format: Literal["csv", "json"] = "csv") -> Response:
    """One line per run: run_id, status, attempts, error, every config field (group fields as
    group.field), the result's metrics and each learning curve's last value (final:<name>)."""
    rows = records.export_rows(engine, sweep_id)
    if format == "json":
        return JSONResponse(rows)
    return PlainTextResponse(
        analysis.export_csv(rows),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="sweep-{sweep_id}.csv"'},
    )


@runs.get("", response_model=RunPage)
def list_runs(
    engine: EngineDep,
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
    """Runs, oldest first, filtered by sweep, status and any top-level config field."""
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
    items, total = records.list_runs(engine, filters, limit, offset)
    return RunPage.model_validate({"items": items, "total": total, "limit": limit, "offset": offset})


@runs.get("/{run_id}", response_model=RunDetail, responses=ERRORS)
def get_run(run_id: IdPath, engine: EngineDep) -> RunDetail:
    """Config, status, attempts, error, result and learning curves (name -> [[step, value]])."""
    return RunDetail.model_validate(records.run_detail(engine, run_id))


@runs.post("/{run_id}/cancel", response_model=CancelOut, dependencies=[AuthDep], responses=ERRORS)
def cancel_run(run_id: IdPath, queue: QueueDep) -> CancelOut:
    """A queued run is cancelled at once; a running one is flagged for its dispatcher to stop.
    409 once finished."""
    new = queue.request_cancel(run_id)
    return CancelOut(id=run_id, status=new, cancel_requested=True)


@misc.get("/artifacts", response_model=ArtifactPage, tags=["artifacts"])
def list_artifacts(
    engine: EngineDep, kind: ArtifactKind | None = None, limit: Limit = 100, offset: Offset = 0
) -> ArtifactPage:
    """Stage outputs: key, path, the run that built each, and the runs that used it."""
    items, total = records.list_artifacts(engine, kind, limit, offset)
    return ArtifactPage.model_validate({"items": items, "total": total, "limit": limit, "offset": offset})


@misc.get("/queue", response_model=QueueOut)
def queue_stats(engine: EngineDep) -> QueueOut:
    """Run counts by status and the age of the oldest queued run."""
    return QueueOut.model_validate(records.queue_stats(engine))


@misc.get("/healthz", response_model=Health)
def healthz(request: Request, engine: EngineDep) -> Health:
    return Health(status="ok", database=engine.dialect.name, revision=request.app.state.revision)


def _error_handlers(app: FastAPI) -> None:
    async def not_found(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    async def conflict(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    async def invalid(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestInvalid)
        return JSONResponse({"detail": exc.errors}, status_code=422)

    async def unparsable(request: Request, exc: Exception) -> JSONResponse:
        # FastAPI's default echoes each offending input back: a lone surrogate cannot be
        # encoded, a deep object overflows the encoder. The field and the rule are enough.
        assert isinstance(exc, RequestValidationError)
        detail = [
            {
                "loc": [_printable(p) for p in e.get("loc", ())],
                "msg": _printable(e.get("msg", "")),
                "type": _printable(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        return JSONResponse({"detail": detail}, status_code=422)

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        if exc.status_code == 400 and isinstance(exc.__cause__, RecursionError):
            # FastAPI's "error parsing the body": json.loads past the recursion limit
            return JSONResponse(
                {
                    "detail": [
                        {
                            "loc": ["body"],
                            "msg": "the JSON body nests too deep to parse "
                            f"(a sweep nests at most {MAX_NESTING} levels)",
                            "type": "json_too_deep",
                        }
                    ]
                },
                status_code=422,
            )
        return await http_exception_handler(request, exc)

    app.add_exception_handler(NotFound, not_found)
    app.add_exception_handler(InvalidTransition, conflict)
    app.add_exception_handler(Conflict, conflict)
    app.add_exception_handler(RequestInvalid, invalid)
    app.add_exception_handler(RequestValidationError, unparsable)
    app.add_exception_handler(StarletteHTTPException, http_error)


def _printable(value: object) -> str | int:
    """A location part or message as JSON can carry it: lone surrogates escaped."""
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    return str(value).encode("utf-8", "backslashreplace").decode("utf-8")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API for ``settings`` (default: from HIGOC_* variables). Applies migrations and opens
    the engine at startup, disposes it at shutdown."""
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from service.store import current_revision

        upgrade(settings.database_url)
        engine = make_engine(settings.database_url)
        app.state.engine = engine
        app.state.queue = RunQueue(engine)
        app.state.revision = current_revision(settings.database_url)
        try:
            yield
        finally:
            engine.dispose()

    app = FastAPI(
        title="higoc",
        version="0.1.0",
        lifespan=lifespan,
        dependencies=[Depends(_writes_need_the_token)],
        description="Experiment service for HiGoC (hierarchical planning through goal-conditioned "
        "offline RL): sweeps, a durable run queue, results and ablation tables.",
    )
    app.state.settings = settings
    for router in (sweeps, runs, misc):
        app.include_router(router, prefix=API_PREFIX)
    app.add_api_route("/healthz", healthz, methods=["GET"], include_in_schema=False)
    app.include_router(dashboard.router)
    app.add_api_route("/", dashboard.root, methods=["GET"], include_in_schema=False)
    _error_handlers(app)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(LoopbackGuard, token_set=settings.token is not None)
    return app
