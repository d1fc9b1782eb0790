"""/api/v1/sweeps/{id}/...: what a sweep's results say: the ablation table, learning curves,
a paired comparison, IQMs and the export. Reads only; the statistics are in service/analysis.py
and service/tables.py, the SQL in service/records.py."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import Query
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from service import analysis, records, sweep_records, tables
from service.deps import ERRORS, EngineDep, HeavyRead, IdPath, Router, SettingsDep, check_bootstrap_work
from service.errors import RequestInvalid
from service.fields import TABLE_FIELDS
from service.schemas import CompareOut, CurvesOut, IqmPage, TableOut

router = Router(prefix="/sweeps", tags=["sweeps"])

TABLE_MEDIA = {"csv": "text/csv", "markdown": "text/markdown", "latex": "application/x-latex"}
MetricName = Literal["normalized_score", "mean_return", "collision_rate", "success_rate"]
FieldsQuery = Annotated[
    str, Query(max_length=500, description="comma-separated config fields (policy.steps for a group's)")
]
Reps = Annotated[int, Query(ge=100, le=100_000, description="bootstrap resamples")]
Level = Annotated[float, Query(ge=0.5, le=0.999, description="interval coverage")]
_TOP_FIELDS = ", ".join(f for f in TABLE_FIELDS if "." not in f)


def _fields(param: str, text: str) -> list[str]:
    names = [f.strip() for f in text.split(",") if f.strip()]
    if not names:
        raise RequestInvalid(
            [{"loc": ["query", param], "msg": "name at least one config field", "type": "value_error"}]
        )
    bad = [f for f in names if f not in TABLE_FIELDS]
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


@router.get(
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
    mix_precisions: Annotated[
        bool,
        Query(
            description="put runs of different policy.compute_dtype in one table (refused by default "
            "unless policy.compute_dtype is a row or column)"
        ),
    ] = False,
) -> Any:
    """Mean ± one sample standard deviation (ddof=1) and n over seeds per cell; cells with no
    result are missing (null, "-", empty), never zero. Rows and columns: any config field.
    Runs trained in different precisions are not mixed in one table unless asked."""
    row_fields = _fields("rows", rows)
    col_fields = _fields("cols", cols)
    if set(row_fields) & set(col_fields):
        raise RequestInvalid(
            [{"loc": ["query", "cols"], "msg": "a field cannot be both a row and a column", "type": "value_error"}]
        )
    runs = records.table_rows(engine, sweep_id, metric, [*row_fields, *col_fields, tables.PRECISION_FIELD])
    mixed = tables.mixed_precisions(runs, metric, row_fields, col_fields)
    if mixed and not mix_precisions:
        raise RequestInvalid(
            [
                {
                    "loc": ["query", "mix_precisions"],
                    "type": "mixed_precisions",
                    "msg": f"the table's runs computed in {' and '.join(mixed)} ({tables.PRECISION_FIELD}); put "
                    f"{tables.PRECISION_FIELD} in rows or cols, filter to one, or pass mix_precisions=true",
                    "precisions": mixed,
                }
            ]
        )
    table = tables.build_table(
        runs,
        metric,
        row_fields,
        col_fields,
        interval,
    )
    out = tables.render(table, format, digits)
    if isinstance(out, dict):
        return TableOut.model_validate(out)
    return PlainTextResponse(out, media_type=TABLE_MEDIA[format])


@router.get("/{sweep_id}/curves", response_model=CurvesOut, responses=ERRORS)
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
    sweep_records.sweep_exists(engine, sweep_id)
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


HEAVY = {**ERRORS, 503: {"description": "HIGOC_MAX_HEAVY_READS comparisons already running; see Retry-After"}}


@router.get("/{sweep_id}/compare", response_model=CompareOut, responses=HEAVY, dependencies=[HeavyRead])
def sweep_compare(
    sweep_id: IdPath,
    engine: EngineDep,
    settings: SettingsDep,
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
    check_bootstrap_work(settings, reps, analysis.resampled_runs(rows, name, metric, (a, b)))
    try:
        out = analysis.compare(rows, name, a, b, metric, reps, level)
    except ValueError as exc:
        side = str(exc).split(":", 1)[0]
        raise RequestInvalid(
            [{"loc": ["query", side if side in ("a", "b") else "b"], "msg": str(exc), "type": "value_error"}]
        ) from None
    return CompareOut.model_validate(out)


@router.get("/{sweep_id}/iqm", response_model=IqmPage, responses=HEAVY, dependencies=[HeavyRead])
def sweep_iqm(
    sweep_id: IdPath,
    engine: EngineDep,
    settings: SettingsDep,
    field: Annotated[str, Query(max_length=200)] = "label",
    metric: MetricName = "normalized_score",
    reps: Reps = 10_000,
    level: Level = 0.95,
) -> IqmPage:
    """Interquartile mean of the metric for each value of a field (rliable), with a stratified
    bootstrap interval: runs are resampled within their cell (runs that differ only by seed)."""
    name = _one_field("field", field)
    rows = records.table_rows(engine, sweep_id, metric, [name])
    check_bootstrap_work(settings, reps, analysis.resampled_runs(rows, name, metric))
    return IqmPage.model_validate(
        {
            "field": name,
            "metric": metric,
            "level": level,
            "reps": reps,
            "items": analysis.iqm_by(rows, name, metric, reps, level),
        }
    )


@router.get("/{sweep_id}/export", responses={**ERRORS, 200: {"content": {"text/csv": {"schema": {"type": "string"}}}}})
def sweep_export(sweep_id: IdPath, engine: EngineDep, format: Literal["csv", "json"] = "csv") -> Response:
    """One line per run: run_id, status, attempts, cause, error, every config field (group fields as
    group.field), the result's metrics and each learning curve's last value (final:<name>)."""
    rows = records.export_rows(engine, sweep_id)
    if format == "json":
        return JSONResponse(rows)
    return PlainTextResponse(
        analysis.export_csv(rows),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="sweep-{sweep_id}.csv"'},
    )
