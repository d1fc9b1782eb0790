"""Service commands of the `higoc` script: api, db upgrade, sweep submit/show, table.

Client commands talk to the REST API at HIGOC_URL (default http://127.0.0.1:8000) with
HIGOC_API_TOKEN; `api` and `db` open the database themselves. Heavy imports stay inside the
command bodies so `higoc --help` is quick.
"""

from __future__ import annotations

import ipaddress
import json
import os
import socket
from pathlib import Path
from typing import Annotated, Any

import typer

DEFAULT_URL = "http://127.0.0.1:8000"

db_app = typer.Typer(no_args_is_help=True, help="Database schema (alembic migrations).")
sweep_app = typer.Typer(no_args_is_help=True, help="Submit and inspect sweeps over the REST API.")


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
    return httpx.Client(base_url=os.environ.get("HIGOC_URL", DEFAULT_URL).rstrip("/") + "/api/v1",
                        headers=headers, timeout=60.0)


def _check(resp: Any) -> Any:
    if resp.status_code >= 400:
        try:
            detail = resp.json().get("detail", resp.text)
        except ValueError:
            detail = resp.text
        if isinstance(detail, list):
            detail = "; ".join(
                f"{'.'.join(str(p) for p in d.get('loc', []))}: {d.get('msg')}" for d in detail
            )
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
) -> None:
    """POST a sweep file; prints the sweep id and run count."""
    try:
        body = load_sweep_file(file)
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    with _client() as c:
        out = _check(c.post("/sweeps", json=body, headers=headers)).json()
    typer.echo(json.dumps({"id": out["id"], "runs": out["runs"]}))


@sweep_app.command("show")
def sweep_show(sweep_id: int) -> None:
    """A sweep's run counts by status."""
    with _client() as c:
        out = _check(c.get(f"/sweeps/{sweep_id}")).json()
    typer.echo(f"sweep {out['id']} {out['name']!r}: {out['runs']} runs")
    for status, n in out["counts"].items():
        typer.echo(f"  {status:<10} {n}")


def table(
    sweep_id: int,
    rows: Annotated[str, typer.Option(help="comma-separated config fields")] = "quality,horizon",
    cols: Annotated[str, typer.Option(help="comma-separated config fields")] = "label",
    metric: Annotated[str, typer.Option(help="normalized_score | mean_return | collision_rate | success_rate")] = "normalized_score",
    format: Annotated[str, typer.Option("--format", help="json | csv | markdown | latex")] = "markdown",
    digits: Annotated[int | None, typer.Option(help="decimals")] = None,
) -> None:
    """An ablation table of a sweep: mean ± sample std (ddof=1) and n over seeds."""
    params: dict[str, Any] = {"rows": rows, "cols": cols, "metric": metric, "format": format}
    if digits is not None:
        params["digits"] = digits
    with _client() as c:
        resp = _check(c.get(f"/sweeps/{sweep_id}/table", params=params))
    typer.echo(json.dumps(resp.json(), indent=1) if format == "json" else resp.text.rstrip("\n"))


def api(
    host: Annotated[str, typer.Option(help="address to listen on")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535)] = 8000,
) -> None:
    """Serve the REST API (uvicorn). Beyond loopback only with HIGOC_API_TOKEN set."""
    from service.settings import Settings

    settings = Settings()
    if settings.token is None and not is_loopback(host):
        _fail(f"refusing to listen on non-loopback address {host!r} without HIGOC_API_TOKEN; "
              "set a token or use --host 127.0.0.1")
    import uvicorn

    from service.app import create_app

    uvicorn.run(create_app(settings), host=host, port=port, log_level="info")


def register(app: typer.Typer) -> None:
    """Add this layer's commands to the top-level app (workers/cli.py)."""
    app.command("api")(api)
    app.command("table")(table)
    app.add_typer(db_app, name="db")
    app.add_typer(sweep_app, name="sweep")
