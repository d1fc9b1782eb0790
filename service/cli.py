"""Service commands of the `higoc` script: api, db upgrade, sweep submit/show/list/priority/cancel/retry,
runs list/show/cancel, table, compare, export, study save/load/tables and plot (a sweep; `plot` is a group the science
layer adds the pictures of one run to).

Client commands talk to the REST API at HIGOC_URL (default http://127.0.0.1:8000) with
HIGOC_API_TOKEN; `api`, `db` and `study` open the database themselves. Heavy imports stay inside the
command bodies so `higoc --help` is quick.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import socket
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

DEFAULT_URL = "http://127.0.0.1:8000"

db_app = typer.Typer(no_args_is_help=True, help="Database schema (alembic migrations).")
sweep_app = typer.Typer(no_args_is_help=True, help="Submit, list, cancel and retry sweeps over the REST API.")
runs_app = typer.Typer(no_args_is_help=True, help="List, show and cancel runs over the REST API.")


class PlotGroup(TyperGroup):
    """`higoc plot SWEEP_ID ...` draws a sweep (its `sweep` command, the default); the science
    layer adds the pictures of one run to the same group (`higoc plot value-map RUN`,
    `higoc plot subgoals RUN`: higoc.cli.render)."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:  # typer's own click Context
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
            args = ["sweep", *args]
        return super().parse_args(ctx, args)


study_app = typer.Typer(
    no_args_is_help=True,
    help="A study as a folder: save sweeps with their results and artifacts, load them into another store, "
    "print their tables (service/study.py).",
)
plot_app = typer.Typer(
    cls=PlotGroup,
    no_args_is_help=True,
    help="Paper-ready pictures: `higoc plot SWEEP_ID --out F.png` (a sweep's curves or bars), and of one run "
    "(value-map, subgoals).",
)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and names that resolve only to them (localhost)."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=1)


def _client() -> Any:
    import httpx

    headers = {}
    token = os.environ.get("HIGOC_API_TOKEN")
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return httpx.Client(
        base_url=os.environ.get("HIGOC_URL", DEFAULT_URL).rstrip("/") + "/api/v1", headers=headers, timeout=60.0
    )


def _check(resp: Any) -> Any:
    if resp.status_code >= 400:
        try:
            detail = resp.json().get("detail", resp.text)
        except ValueError:
            detail = resp.text
        if isinstance(detail, list):
            detail = "; ".join(f"{'.'.join(str(p) for p in d.get('loc', []))}: {d.get('msg')}" for d in detail)
        _fail(f"HTTP {resp.status_code}: {detail}")
    return resp


def load_sweep_file(path: Path) -> dict[str, Any]:
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    elif path.suffix.lower() == ".json":
        data = json.loads(text)
    else:
        raise ValueError(f"{path}: expected a .json, .yaml or .yml file")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a sweep file holds one object {{name, base, grid}}")
    return data


@db_app.command("upgrade")
def db_upgrade(revision: Annotated[str, typer.Argument(help="target revision")] = "head") -> None:
    """Apply migrations to HIGOC_DATABASE_URL."""
    from service.settings import Settings
    from service.store import current_revision, upgrade

    url = Settings().database_url
    upgrade(url, revision)
    typer.echo(f"database at revision {current_revision(url)}")


@sweep_app.command("submit")
def sweep_submit(
    file: Annotated[Path, typer.Argument(exists=True, dir_okay=False, help="sweep .json or .yaml")],
    idempotency_key: Annotated[str | None, typer.Option(help="repeat-safe submission key")] = None,
    priority: Annotated[
        int | None,
        typer.Option(help="claim order, higher first (-1000 to 1000; default: the file's, else 0)"),
    ] = None,
) -> None:
    """POST a sweep file; prints the sweep id and run count."""
    try:
        body = load_sweep_file(file)
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    if priority is not None:
        body["priority"] = priority
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    with _client() as c:
        out = _check(c.post("/sweeps", json=body, headers=headers)).json()
    typer.echo(json.dumps({"id": out["id"], "runs": out["runs"]}))


def duration_text(seconds: float) -> str:
    """A time left as a person reads it: 45 s, 12 min, 3.2 h."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def progress_text(p: dict[str, Any]) -> str:
    """A running stage's progress (the API's ProgressOut) on one line:
    ``policy 1200/3000 steps (40 %), 25.0 steps/s, about 72 s left``."""
    loop = f" loop {p['loop']}" if p["loop"] > 1 else ""
    text = f"{p['stage']}{loop} {p['step']}/{p['steps']} steps ({100 * p['fraction']:.0f} %)"
    if p["steps_per_s"] is not None:
        text += f", {p['steps_per_s']:.3g} steps/s"
    if p["eta_s"] is not None:
        text += f", about {duration_text(p['eta_s'])} left"
    if p["resumed_at"] is not None:
        text += f" (resumed at step {p['resumed_at'][1]})"
    return text


def running_progress(c: Any, sweep_id: int) -> list[str]:
    """``run ID: <progress>`` for each running run of the sweep (those whose stage reports one)."""
    page = _check(c.get("/runs", params={"sweep_id": sweep_id, "status": "running", "limit": 1000})).json()
    return [f"run {r['id']}: {progress_text(r['progress'])}" for r in page["items"] if r["progress"] is not None]


@sweep_app.command("show")
def sweep_show(sweep_id: int) -> None:
    """A sweep's run counts by status, and the progress of its running runs' stages."""
    with _client() as c:
        out = _check(c.get(f"/sweeps/{sweep_id}")).json()
        running = running_progress(c, sweep_id) if out["counts"]["running"] else []
    typer.echo(f"sweep {out['id']} {out['name']!r}: {out['runs']} runs, priority {out['priority']}")
    for status, n in out["counts"].items():
        typer.echo(f"  {status:<10} {n}")
    for line in running:
        typer.echo(f"  {line}")


WhereOption = Annotated[
    list[str] | None,
    typer.Option(
        "--where",
        help="FIELD=VALUE: only runs whose config has it (label=HiGoC, policy.steps=2000, data.behaviour=sac, "
        "horizon=- for none); values read as a config file reads them; repeatable",
    ),
]


def _where_params(where: list[str] | None) -> dict[str, Any]:
    """The API's where query (repeated), checked here first so a typo fails before any request."""
    from service.fields import parse_where

    try:
        parse_where(where or [])
    except ValueError as exc:
        _fail(f"--where {exc}")
    return {"where": list(where)} if where else {}


# the options of an ablation table, shared by `higoc table` and `higoc study tables`
TableRows = Annotated[str, typer.Option("--rows", help="comma-separated config fields")]
TableCols = Annotated[str, typer.Option("--cols", help="comma-separated config fields")]
TableMetric = Annotated[
    str, typer.Option("--metric", help="normalized_score | mean_return | collision_rate | success_rate")
]
TableFormat = Annotated[str, typer.Option("--format", help="json | csv | markdown | latex")]
TableDigits = Annotated[int | None, typer.Option("--digits", help="decimals")]
TableInterval = Annotated[
    str, typer.Option("--interval", help="std | ci (95 % bootstrap interval of the mean over seeds)")
]
MixPrecisions = Annotated[
    bool, typer.Option("--mix-precisions", help="allow runs of different policy.compute_dtype in one table")
]


def table(
    sweep_id: int,
    rows: TableRows = "quality,horizon",
    cols: TableCols = "label",
    metric: TableMetric = "normalized_score",
    format: TableFormat = "markdown",
    digits: TableDigits = None,
    interval: TableInterval = "std",
    mix_precisions: MixPrecisions = False,
    where: WhereOption = None,
) -> None:
    """An ablation table of a sweep: mean ± sample std (ddof=1) and n over seeds.

    Rows and columns: any config field, group fields as policy.steps."""
    params: dict[str, Any] = {
        "rows": rows,
        "cols": cols,
        "metric": metric,
        "format": format,
        "interval": interval,
        **_where_params(where),
    }
    if mix_precisions:
        params["mix_precisions"] = "true"
    if digits is not None:
        params["digits"] = digits
    with _client() as c:
        resp = _check(c.get(f"/sweeps/{sweep_id}/table", params=params))
    typer.echo(json.dumps(resp.json(), indent=1) if format == "json" else resp.text.rstrip("\n"))


@sweep_app.command("list")
def sweep_list(
    limit: Annotated[int, typer.Option(min=1, max=1000)] = 100,
    offset: Annotated[int, typer.Option(min=0)] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="the API's JSON")] = False,
) -> None:
    """Sweeps, oldest first: id, name, created, priority, runs by status."""
    with _client() as c:
        out = _check(c.get("/sweeps", params={"limit": limit, "offset": offset})).json()
    if as_json:
        typer.echo(json.dumps(out, indent=1))
        return
    typer.echo(
        f"{'id':>5}  {'created (UTC)':<19}  {'prio':>4}  {'runs':>5}  {'queued':>6} {'running':>7} {'succeeded':>9} "
        f"{'failed':>6} {'cancelled':>9}  name"
    )
    for sw in out["items"]:
        k = sw["counts"]
        typer.echo(
            f"{sw['id']:>5}  {sw['created_at'][:19].replace('T', ' '):<19}  {sw['priority']:>4}  {sw['runs']:>5}  {k['queued']:>6} "
            f"{k['running']:>7} {k['succeeded']:>9} {k['failed']:>6} {k['cancelled']:>9}  {sw['name']}"
        )
    typer.echo(f"{len(out['items'])} of {out['total']} sweeps")


@sweep_app.command("priority")
def sweep_priority(
    sweep_id: int,
    priority: Annotated[int, typer.Argument(help="claim order, higher first (-1000 to 1000)")],
) -> None:
    """Set a sweep's priority: its queued runs are claimed before those of lower ones."""
    with _client() as c:
        out = _check(c.patch(f"/sweeps/{sweep_id}", json={"priority": priority})).json()
    typer.echo(f"sweep {sweep_id}: priority {out['priority']} ({out['queued']} queued runs)")


@sweep_app.command("cancel")
def sweep_cancel(sweep_id: int) -> None:
    """Cancel a sweep's unfinished runs: queued ones at once, running ones flagged."""
    with _client() as c:
        out = _check(c.post(f"/sweeps/{sweep_id}/cancel")).json()
    typer.echo(
        f"sweep {sweep_id}: {len(out['cancelled'])} queued runs cancelled, "
        f"{len(out['flagged'])} running runs flagged to stop"
    )


@sweep_app.command("retry")
def sweep_retry(sweep_id: int) -> None:
    """Queue a sweep's failed and cancelled runs again (succeeded ones are kept)."""
    with _client() as c:
        out = _check(c.post(f"/sweeps/{sweep_id}/retry")).json()
    ids = out["requeued"]
    typer.echo(f"sweep {sweep_id}: {len(ids)} runs queued again" + (f" ({_id_list(ids)})" if ids else ""))


def _id_list(ids: list[int], shown: int = 20) -> str:
    text = ", ".join(str(i) for i in ids[:shown])
    return text + (f", ... ({len(ids) - shown} more)" if len(ids) > shown else "")


# what `higoc runs list --sort` orders by: a column of its table (ns for normalized_score)
SORT_FIELDS: dict[str, str] = {
    "id": "id",
    "sweep": "sweep_id",
    "status": "status",
    "task": "task",
    "quality": "quality",
    "algo": "algo",
    "label": "label",
    "horizon": "horizon",
    "goal_period": "goal_period",
    "seed": "seed",
    "ns": "normalized_score",
    "normalized_score": "normalized_score",
    "collision_rate": "collision_rate",
    "off_road_rate": "off_road_rate",
    "success_rate": "success_rate",
}


def sort_runs(items: list[dict[str, Any]], sort: str) -> list[dict[str, Any]]:
    """``items`` ordered by a SORT_FIELDS name, descending with a leading ``-``; runs without a
    value (no result yet, no horizon) last either way, then by id."""
    name = sort.removeprefix("-")
    field = SORT_FIELDS[name]
    have = [r for r in items if r[field] is not None]
    have.sort(key=lambda r: r["id"])
    have.sort(key=lambda r: r[field], reverse=sort.startswith("-"))
    return have + sorted((r for r in items if r[field] is None), key=lambda r: r["id"])


def _rate(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


@runs_app.command("list")
def runs_list(
    sweep: Annotated[int | None, typer.Option("--sweep", help="sweep id")] = None,
    status: Annotated[str | None, typer.Option(help="queued | running | succeeded | failed | cancelled")] = None,
    where: Annotated[
        list[str] | None,
        typer.Option(
            "--where", help="FIELD=VALUE on a top-level config field (task, label, horizon, seed, ...); repeatable"
        ),
    ] = None,
    sort: Annotated[
        str | None,
        typer.Option(
            "--sort",
            help="order the runs listed by FIELD, descending with a leading '-' (--sort=-ns): "
            + ", ".join(SORT_FIELDS),
        ),
    ] = None,
    limit: Annotated[int, typer.Option(min=1, max=1000)] = 100,
    offset: Annotated[int, typer.Option(min=0)] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="the API's JSON")] = False,
) -> None:
    """Runs with the API's filters (GET /runs): oldest first, or by --sort (of the runs fetched:
    --limit, --offset). NS, collision (leaving the road included), off-road and success rates
    from each result; a running run's stage progress."""
    params: dict[str, Any] = {"limit": limit, "offset": offset}
    if sweep is not None:
        params["sweep_id"] = sweep
    if status is not None:
        params["status"] = status
    from service.store import RUN_CONFIG_COLUMNS  # the columns GET /runs filters on

    for item in where or []:
        field, sep, value = item.partition("=")
        if not sep or field not in RUN_CONFIG_COLUMNS:
            _fail(f"--where {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(RUN_CONFIG_COLUMNS)}")
        params[field] = value
    if sort is not None and sort.removeprefix("-") not in SORT_FIELDS:
        _fail(f"--sort {sort!r}: expected FIELD or -FIELD with FIELD one of {', '.join(SORT_FIELDS)}")
    with _client() as c:
        out = _check(c.get("/runs", params=params)).json()
    items = out["items"] if sort is None else sort_runs(out["items"], sort)
    if as_json:
        typer.echo(json.dumps({**out, "items": items}, indent=1))
        return
    typer.echo(
        f"{'id':>6} {'sweep':>5}  {'status':<9} {'tries':>5}  {'task':<12} {'quality':<7} {'label':<14} "
        f"{'H':>3} {'N':>3} {'seed':>5} {'NS':>7} {'coll':>5} {'offrd':>5} {'succ':>5}  progress"
    )
    for r in items:
        tries = f"{r['attempts']}/{r['max_attempts']}"
        ns = "-" if r["normalized_score"] is None else f"{r['normalized_score']:.1f}"
        progress = "" if r["progress"] is None else progress_text(r["progress"])
        typer.echo(
            f"{r['id']:>6} {r['sweep_id'] if r['sweep_id'] is not None else '-':>5}  {r['status']:<9} "
            f"{tries:>5}  {r['task']:<12} {r['quality']:<7} {r['label']:<14} {_dash(r['horizon']):>3} "
            f"{_dash(r['goal_period']):>3} {r['seed']:>5} {ns:>7} {_rate(r['collision_rate']):>5} "
            f"{_rate(r['off_road_rate']):>5} {_rate(r['success_rate']):>5}  {progress}".rstrip()
        )
    typer.echo(f"{len(items)} of {out['total']} runs")


def _dash(value: Any) -> str:
    return "-" if value is None else str(value)


OUTCOME_MARKS = {"crash": "x", "off_road": "o", "success": "+", "time_up": "."}
OUTCOME_KEY = "x crash, o off-road, + success, . time up"


def outcome_strip(outcomes: list[str]) -> str:
    """Each episode's end as one character (OUTCOME_MARKS), ten to a group."""
    marks = "".join(OUTCOME_MARKS[o] for o in outcomes)
    return " ".join(marks[i : i + 10] for i in range(0, len(marks), 10))


def _rate3(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def run_identity(run: dict[str, Any]) -> str:
    """What the run is, on one line: algo and label, task, data (behaviour and quality), H, N,
    eta, seed, precision (the config's compute dtype and the CPU kind the evaluation ran on)
    and gradient steps, as the dashboard's run header shows them."""
    cfg = run["config"]
    data = cfg.get("data") or {}
    policy = cfg.get("policy") or {}
    extra = (run["result"] or {}).get("extra") or {}
    cpu = (extra.get("precision") or {}).get("cpu")
    precision = str(policy.get("compute_dtype", "-")) + (f" on {cpu}" if cpu else "")
    return (
        f"{run['algo']} {run['label']!r}: task {run['task']}, data {data.get('behaviour', '-')} {run['quality']}, "
        f"H {_dash(run['horizon'])}, N {_dash(run['goal_period'])}, eta {_dash(run['goal_noise_prob'])}, "
        f"seed {run['seed']}, precision {precision}, steps {_dash(policy.get('steps'))}"
    )


@runs_app.command("show")
def runs_show(
    run_id: int,
    as_json: Annotated[bool, typer.Option("--json", help="the API's JSON, curves included")] = False,
) -> None:
    """A run: status and attempts, why it failed (then every attempt's error), result, artifacts
    (built or reused), resolved config."""
    with _client() as c:
        out = _check(c.get(f"/runs/{run_id}")).json()
    if as_json:
        typer.echo(json.dumps(out, indent=1))
        return
    typer.echo(
        f"run {out['id']} (sweep {_dash(out['sweep_id'])}): {out['status']}, attempt "
        f"{out['attempts']} of {out['max_attempts']}" + (", cancel requested" if out["cancel_requested"] else "")
    )
    if out["error"]:
        # the cause right under the status: the traceback below is long, and its first line is the dispatcher's
        typer.echo(f"error: {out['cause'] or '-'}")
    typer.echo(run_identity(out))
    if out["progress"] is not None:
        typer.echo(f"progress: {progress_text(out['progress'])}")
    if out["error"]:
        typer.echo("every attempt's error:\n  " + out["error"].rstrip().replace("\n", "\n  "))
    res = out["result"]
    if res is not None:
        typer.echo(
            f"result: normalized_score {res['normalized_score']:.2f}, mean_return {res['mean_return']:.2f}, "
            f"collision_rate {res['collision_rate']:.3f} (off_road_rate {_rate3(res['off_road_rate'])}), "
            f"success_rate {res['success_rate']:.3f} ({res['episodes']} episodes)"
        )
        if res["outcomes"] is not None:
            typer.echo(f"episodes: {outcome_strip(res['outcomes'])}  ({OUTCOME_KEY})")
    for a in out["artifacts"]:
        how = f"reused (built by run {a['built_by_run_id']})" if a["reused"] else "built by this run"
        typer.echo(f"artifact {a['kind']:<11} {a['key']}  {how}")
    for name, points in sorted(out["curve"].items()):
        typer.echo(f"curve {name}: {len(points)} points, last {points[-1][1]:.4g} at step {points[-1][0]}")
    typer.echo("config:")
    typer.echo(json.dumps(out["config"], indent=1, sort_keys=True))


@runs_app.command("cancel")
def runs_cancel(run_id: int) -> None:
    """Cancel a run: a queued one at once, a running one when its dispatcher sees the flag."""
    with _client() as c:
        out = _check(c.post(f"/runs/{run_id}/cancel")).json()
    typer.echo(f"run {run_id}: {out['status']}" + (" (cancel requested)" if out["status"] == "running" else ""))


def compare(
    sweep_id: int,
    a: Annotated[str | None, typer.Argument(help="a value of FIELD ('-' for none); omit A and B for IQMs")] = None,
    b: Annotated[str | None, typer.Argument(help="the value A is compared against")] = None,
    field: Annotated[str, typer.Option(help="config field whose values are compared (policy.steps too)")] = "label",
    metric: Annotated[
        str, typer.Option(help="normalized_score | mean_return | collision_rate | success_rate")
    ] = "normalized_score",
    reps: Annotated[int, typer.Option(min=100, max=100_000, help="bootstrap resamples")] = 10_000,
    level: Annotated[float, typer.Option(min=0.5, max=0.999, help="interval coverage")] = 0.95,
    where: WhereOption = None,
    pool: Annotated[
        bool, typer.Option("--pool", help="allow pairs of several labels or algos (their differences averaged)")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="the API's JSON")] = False,
) -> None:
    """A - B paired within cells: bootstrap interval, P(improvement), IQMs; or the IQM per value.

    With A and B: runs pair when they share the seed and every config field that varies within
    a side (so --field horizon compares HiGoC with HiGoC), never across labels or algos unless
    --pool; the mean per-seed difference, its bootstrap interval, P(improvement), each side's IQM
    (stratified bootstrap), and a verdict from 5 paired seeds up. Without them: the IQM of every
    value of FIELD."""
    params: dict[str, Any] = {"field": field, "metric": metric, "reps": reps, "level": level, **_where_params(where)}
    pct = f"{100 * level:g} %"
    if (a is None) != (b is None):
        _fail("give both A and B, or neither (for the IQM of every value)")
    with _client() as c:
        if a is None:
            out = _check(c.get(f"/sweeps/{sweep_id}/iqm", params=params)).json()
        else:
            extra = {"a": a, "b": b, **({"pool": "true"} if pool else {})}
            out = _check(c.get(f"/sweeps/{sweep_id}/compare", params={**params, **extra})).json()
    if as_json:
        typer.echo(json.dumps(out, indent=1))
        return
    if out["where"]:
        typer.echo(f"runs with {', '.join(out['where'])}")
    sides = out["items"] if a is None else [out["a"], out["b"]]
    typer.echo(
        f"{field:<16} {'IQM':>9}  {pct + ' interval (stratified bootstrap)':<34} {'mean':>9} {'runs':>5} {'cells':>5}"
    )
    for side in sides:
        iv = "-" if side["low"] is None else f"[{side['low']:.2f}, {side['high']:.2f}]"
        typer.echo(
            f"{side['value']:<16} {side['iqm']:>9.2f}  {iv:<34} {side['mean']:>9.2f} {side['runs']:>5} {side['strata']:>5}"
        )
    if a is not None:
        d = out["difference"]
        seeds = ", ".join(f"{x['seed']}: {x['difference']:+.2f}" for x in d["per_seed"])
        cells = f"{d['cells']} cell{'s' if d['cells'] != 1 else ''} ({', '.join(d['labels'])})"
        typer.echo(
            f"{a} - {b} on {metric}, paired over {d['seeds']} seeds in {cells}: {d['mean']:+.2f}, "
            f"{pct} interval [{d['low']:+.2f}, {d['high']:+.2f}] (n = {d['seeds']}); "
            f"P(improvement) {d['prob_improvement']:.2f}; {d['verdict']}"
        )
        if d["seeds"] < d["min_seeds"]:
            typer.echo(f"(a verdict needs {d['min_seeds']} paired seeds: the interval of fewer says little)")
        typer.echo(f"per seed: {seeds}")
        if d["differs_with"]:
            typer.echo(f"changes with {field} too: {', '.join(d['differs_with'])}")


def export(
    sweep_id: int,
    out: Annotated[Path, typer.Option("--out", "-o", help="FILE.csv or FILE.parquet")],
    format: Annotated[str | None, typer.Option("--format", help="csv | parquet (default: from --out's suffix)")] = None,
    where: WhereOption = None,
) -> None:
    """One line per run of a sweep (every config field, status, every metric) for pandas."""
    fmt = format or out.suffix.lower().lstrip(".")
    if fmt not in ("csv", "parquet"):
        _fail(f"--format: csv or parquet, not {fmt!r}")
    if fmt == "parquet":
        try:
            import pandas as pd
            import pyarrow  # noqa: F401
        except ImportError:
            _fail("Parquet needs pandas and pyarrow (pip install pyarrow); write a .csv instead")
    with _client() as c:
        resp = _check(c.get(f"/sweeps/{sweep_id}/export", params={"format": "csv", **_where_params(where)}))
    import csv
    import io

    if fmt == "csv":
        out.write_bytes(resp.content)  # as sent: CRLF line ends, quoted line breaks inside fields
    else:
        pd.read_csv(io.StringIO(resp.text)).to_parquet(out, index=False)
    # records, not newlines: a quoted field may hold line breaks (an error's traceback)
    runs = max(sum(1 for _ in csv.reader(io.StringIO(resp.text, newline=""))) - 1, 0)
    typer.echo(f"wrote {runs} runs to {out}")


def plot(
    sweep_id: int,
    out: Annotated[Path, typer.Option("--out", "-o", help="FILE.png, FILE.svg or FILE.pdf")],
    kind: Annotated[str, typer.Option(help="curves (learning curves) | bars (a table's metric)")] = "curves",
    group_by: Annotated[
        str, typer.Option(help="config field(s) that make the lines or bars (policy.steps too)")
    ] = "label",
    metric: Annotated[
        str | None,
        typer.Option(
            help="curves: a logged curve (default: the evaluation score, curve/normalized_score else "
            "eval/normalized_score, when logged); bars: normalized_score | mean_return | collision_rate | success_rate"
        ),
    ] = None,
    rows: Annotated[str, typer.Option(help="bars: the table's rows, one group of bars each")] = "quality",
    interval: Annotated[str, typer.Option(help="bars: error bars std | ci")] = "std",
    title: Annotated[str | None, typer.Option(help="title (default: what is drawn)")] = None,
    where: WhereOption = None,
) -> None:
    """A paper-ready picture of a sweep (PNG, SVG or PDF): learning curves or bars.

    Curves: grouped by a field, mean and a ± std band over seeds. Bars: a table's metric with
    error bars (std, or the bootstrap interval with --interval ci)."""
    from service import plots

    try:
        plots._format(out)
    except ValueError as exc:
        _fail(str(exc))
    if kind not in ("curves", "bars"):
        _fail(f"--kind: curves or bars, not {kind!r}")
    filters = _where_params(where)
    with _client() as c:
        if kind == "curves":
            params = {"group_by": group_by, **({"metric": metric} if metric else {}), **filters}
            data = _check(c.get(f"/sweeps/{sweep_id}/curves", params=params)).json()
        else:
            params = {
                "rows": rows,
                "cols": group_by,
                "metric": metric or "normalized_score",
                "interval": interval,
                **filters,
            }
            data = _check(c.get(f"/sweeps/{sweep_id}/table", params=params)).json()
    try:
        if kind == "curves":
            plots.plot_curves(data, out, title)
        else:
            plots.plot_bars(data, out, title)
    except ValueError as exc:
        _fail(str(exc))
    typer.echo(f"wrote {out} ({out.stat().st_size} bytes)")


def api(
    host: Annotated[str, typer.Option(help="address to listen on")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535)] = 8000,
) -> None:
    """Serve the REST API (uvicorn). Beyond loopback only with HIGOC_API_TOKEN set."""
    from service.settings import Settings

    settings = Settings()
    if settings.token is None and not is_loopback(host):
        _fail(
            f"refusing to listen on non-loopback address {host!r} without HIGOC_API_TOKEN; "
            "set a token or use --host 127.0.0.1"
        )
    import uvicorn

    from service.app import create_app
    from service.server import server_config

    uvicorn.Server(server_config(create_app(settings), settings, host=host, port=port, log_level="info")).run()


def _size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000  # type: ignore[assignment]
    raise AssertionError


def _ranges(pairs: list[tuple[int, int]]) -> list[str]:
    """``a -> b`` per source/target id pair, runs of consecutive pairs written ``a-a' -> b-b'``."""
    out: list[str] = []
    i = 0
    while i < len(pairs):
        j = i
        while j + 1 < len(pairs) and pairs[j + 1][0] == pairs[j][0] + 1 and pairs[j + 1][1] == pairs[j][1] + 1:
            j += 1
        (a, b), (a2, b2) = pairs[i], pairs[j]
        out.append(f"{a} -> {b}" if i == j else f"{a}-{a2} -> {b}-{b2}")
        i = j + 1
    return out


@study_app.command("save")
def study_save(
    out: Annotated[Path, typer.Argument(help="the bundle's folder (created; studies/<name>/ in the repository)")],
    sweep: Annotated[list[int], typer.Option("--sweep", help="a sweep id of the store; repeatable")],
    with_policies: Annotated[
        bool, typer.Option("--with-policies", help="also the goal models' and policies' files (large)")
    ] = False,
    force: Annotated[bool, typer.Option("--force", help="replace a bundle already at OUT")] = False,
) -> None:
    """Save sweeps of HIGOC_DATABASE_URL with their runs, results, curves and stage records, and the
    artifact files of HIGOC_ARTIFACTS dear to rebuild (datasets, SAC behaviour runs, evaluations,
    checkpoints of unfinished stages), to a folder another machine loads with `higoc study load`."""
    from service.settings import Settings
    from service.store import make_engine
    from service.study import StudyError, save_study

    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        saved = save_study(engine, settings.artifacts, out, sweep, with_policies=with_policies, force=force)
    except StudyError as exc:
        _fail(str(exc))
    finally:
        engine.dispose()
    typer.echo(f"saved sweeps {', '.join(map(str, saved.sweeps))} ({saved.rows['runs']} runs) to {saved.path}")
    rows = ", ".join(f"{name} {n}" for name, n in saved.rows.items())
    for kind, n in saved.weights.items():
        typer.echo(f"  {kind:<11} {_size(n):>10}" + (f"  ({rows})" if kind == "rows" else ""))
    typer.echo(f"  {'total':<11} {_size(saved.total_bytes):>10}  ({saved.files} artifact files)")


@study_app.command("load")
def study_load(
    bundle: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="a folder `higoc study save` wrote")],
) -> None:
    """Import a study into HIGOC_DATABASE_URL and HIGOC_ARTIFACTS: all or nothing, again adds
    nothing; a key the target holds otherwise is refused. Unfinished runs come in queued."""
    from service.settings import Settings
    from service.store import make_engine, upgrade
    from service.study import StudyError, load_study

    settings = Settings()
    upgrade(settings.database_url)
    engine = make_engine(settings.database_url)
    try:
        loaded = load_study(engine, settings.artifacts, bundle)
    except StudyError as exc:
        _fail(f"{exc} (nothing was imported)")
    finally:
        engine.dispose()
    typer.echo(f"loaded {bundle} into {settings.database_shown} (artifacts {settings.artifacts})")
    typer.echo("sweeps (bundle -> store): " + ", ".join(_ranges(sorted(loaded.sweep_ids.items()))))
    typer.echo("runs (bundle -> store): " + ", ".join(_ranges(sorted(loaded.run_ids.items()))))
    if loaded.nothing_added:
        typer.echo("nothing added: the store already holds this study")
        return
    typer.echo(
        "added: "
        + ", ".join(f"{name} {n}" for name, n in loaded.added.items())
        + f"; {loaded.files_written} files ({_size(loaded.bytes_written)})"
    )
    if loaded.requeued:
        n = len(loaded.requeued)
        typer.echo(f"queued for the dispatcher: {n} run{'s' if n != 1 else ''} ({_id_list(loaded.requeued)})")


@study_app.command("tables")
def study_tables(
    bundle: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="a folder `higoc study save` wrote")],
    sweep: Annotated[
        list[int] | None, typer.Option("--sweep", help="a sweep id as the bundle keeps it (default: every sweep)")
    ] = None,
    rows: TableRows = "quality,horizon",
    cols: TableCols = "label",
    metric: TableMetric = "normalized_score",
    format: TableFormat = "markdown",
    digits: TableDigits = None,
    interval: TableInterval = "std",
    mix_precisions: MixPrecisions = False,
) -> None:
    """A bundle's ablation tables, as `higoc table` prints them, without a service: the bundle is
    loaded into a temporary SQLite store (docs print their tables from studies/<name>/)."""
    from service.fields import TABLE_FIELDS
    from service.study import StudyError, bundle_tables

    row_fields = [f.strip() for f in rows.split(",") if f.strip()]
    col_fields = [f.strip() for f in cols.split(",") if f.strip()]
    bad = [f for f in [*row_fields, *col_fields] if f not in TABLE_FIELDS]
    if bad or not row_fields or not col_fields:
        _fail(f"--rows/--cols: unknown or missing field {bad[0] if bad else ''!r}")
    from higoc.artifacts import RESULT_SCORES

    if metric not in RESULT_SCORES:
        _fail(f"--metric: unknown metric {metric!r}")
    if format not in ("json", "csv", "markdown", "latex") or interval not in ("std", "ci"):
        _fail("--format: json | csv | markdown | latex; --interval: std | ci")
    try:
        out = bundle_tables(
            bundle, row_fields, col_fields, metric, format, digits, interval, mix_precisions, sweep or ()
        )
    except StudyError as exc:
        _fail(str(exc))
    if format == "json":
        typer.echo(json.dumps([{"sweep": t.sweep_id, "name": t.name, "table": t.table} for t in out], indent=1))
        return
    for i, t in enumerate(out):
        if len(out) > 1:
            if i:
                typer.echo("")
            heading = f"sweep {t.sweep_id}: {t.name}"
            typer.echo(f"### {heading}\n" if format == "markdown" else f"% {heading}" if format == "latex" else heading)
        assert isinstance(t.table, str)
        typer.echo(t.table.rstrip("\n"))


@study_app.command("compare")
def study_compare(
    bundle: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="a folder `higoc study save` wrote")],
    a: Annotated[str, typer.Argument(help="a value of FIELD ('-' for none)")],
    b: Annotated[str, typer.Argument(help="the value A is compared against")],
    by: Annotated[str, typer.Option("--by", help="comma-separated config fields: one line per cell of them")],
    sweep: Annotated[
        list[int] | None,
        typer.Option(
            "--sweep", help="a sweep id as the bundle keeps it; several pool their runs (default: every sweep)"
        ),
    ] = None,
    field: Annotated[str, typer.Option(help="config field whose values are compared")] = "label",
    metric: TableMetric = "normalized_score",
    reps: Annotated[int, typer.Option(min=100, max=100_000, help="bootstrap resamples")] = 10_000,
    level: Annotated[float, typer.Option(min=0.5, max=0.999, help="interval coverage")] = 0.95,
    digits: Annotated[int, typer.Option("--digits", min=0, max=6, help="decimals")] = 1,
) -> None:
    """A - B in every cell of --by, as `higoc compare` computes it, from a bundle: a Markdown
    table (each side's mean over the paired runs, the mean per-seed difference, its bootstrap
    interval, P(A > B), the paired seeds, the verdict), and a last line over the cells that pair, together."""
    from higoc.artifacts import RESULT_SCORES
    from service.fields import TABLE_FIELDS
    from service.study import StudyError, bundle_comparisons

    by_fields = [f.strip() for f in by.split(",") if f.strip()]
    bad = [f for f in [*by_fields, field] if f not in TABLE_FIELDS]
    if bad or not by_fields:
        _fail(f"--by/--field: unknown or missing field {bad[0] if bad else ''!r}")
    if field in by_fields:
        _fail(f"--by: {field!r} is the field compared; name the fields around it")
    if metric not in RESULT_SCORES:
        _fail(f"--metric: unknown metric {metric!r}")
    if a == b:
        _fail("b: A and B must differ")
    try:
        out = bundle_comparisons(bundle, field, a, b, by_fields, metric, reps, level, sweep or ())
    except StudyError as exc:
        _fail(str(exc))
    from service.analysis import value_label

    pct = f"{100 * level:g} %"
    head = [*by_fields, a, b, f"{a} - {b}", f"{pct} interval", f"P({a} > {b})", "seeds", "verdict"]
    typer.echo("| " + " | ".join(head) + " |")
    typer.echo("|" + "---|" * len(by_fields) + "---:|" * 6 + "---|")
    for c in out:
        cell = (
            ["paired cells together", *[""] * (len(by_fields) - 1)]
            if c.cell is None
            else [value_label(v) for v in c.cell]
        )
        if c.result is None:
            typer.echo("| " + " | ".join([*cell, "-", "-", "-", "-", "-", "0", str(c.missing)]) + " |")
            continue
        d = c.result["difference"]
        nums = [
            f"{c.result['a']['mean']:.{digits}f}",
            f"{c.result['b']['mean']:.{digits}f}",
            f"{d['mean']:+.{digits}f}",
            f"[{d['low']:+.{digits}f}, {d['high']:+.{digits}f}]",
            f"{d['prob_improvement']:.2f}",
            str(d["seeds"]),
        ]
        typer.echo("| " + " | ".join([*cell, *nums, d["verdict"]]) + " |")
    typer.echo("")
    typer.echo(
        f"{metric}; {a} and {b}: means over the runs that pair (same seed, same cell); {a} - {b}: the mean "
        f"per-seed difference and its percentile bootstrap interval over seeds ({reps} resamples); a verdict "
        "(holds: the interval above 0; does not hold: below; cannot tell) needs 5 paired seeds."
    )


DOC_BLOCK = re.compile(r"(<!-- higoc (study (?:tables|compare) [^\n]*?) -->\n)(.*?)(<!-- end higoc -->)", re.DOTALL)


def render_doc_tables(text: str) -> str:
    """``text`` with every block between ``<!-- higoc study tables ARGS -->`` (or ``study compare
    ARGS``) and ``<!-- end higoc -->`` replaced by what `higoc study tables ARGS` (`higoc study
    compare ARGS`) prints now (paths relative to the working directory)."""
    import shlex

    from typer.testing import CliRunner

    runner = CliRunner()

    def block(m: re.Match[str]) -> str:
        args = shlex.split(m.group(2))[1:]  # after "study"
        res = runner.invoke(study_app, args)
        if res.exit_code != 0:
            raise ValueError(f"`higoc {m.group(2)}` failed: {res.output.strip()}")
        return f"{m.group(1)}{res.output.rstrip()}\n{m.group(4)}"

    return DOC_BLOCK.sub(block, text)


@study_app.command("docs")
def study_docs(
    files: Annotated[list[Path], typer.Argument(exists=True, dir_okay=False, help="Markdown files to refresh")],
    check: Annotated[bool, typer.Option("--check", help="change nothing; exit 1 where a table is stale")] = False,
) -> None:
    """Refresh the tables a Markdown page prints from studies/: each block between
    `<!-- higoc study tables ARGS -->` (or `study compare ARGS`) and `<!-- end higoc -->` becomes what that command prints,
    so a page cannot drift from its data (--check: say which page is stale, exit 1)."""
    stale = []
    for f in files:
        text = f.read_text(encoding="utf-8")
        try:
            fresh = render_doc_tables(text)
        except ValueError as exc:
            _fail(f"{f}: {exc}")
        if fresh != text:
            stale.append(f)
            if not check:
                f.write_text(fresh, encoding="utf-8")
    for f in stale:
        typer.echo(f"{f}: {'stale (run `higoc study docs` on it)' if check else 'refreshed'}")
    if check and stale:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add this layer's commands to the top-level app (workers/cli.py)."""
    app.command("api")(api)
    app.command("table")(table)
    app.command("compare")(compare)
    app.command("export")(export)
    plot_app.command("sweep")(plot)
    app.add_typer(plot_app, name="plot")
    app.add_typer(db_app, name="db")
    app.add_typer(sweep_app, name="sweep")
    app.add_typer(runs_app, name="runs")
    app.add_typer(study_app, name="study")
