"""Auth is attached once, to the whole app, and reaches every write: walk every route the app
serves (its included routers too) and check that each carries the token check, that each
write shows the bearer scheme in /docs, and that each write refuses a request without the
token. A write route added without them fails here."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi import APIRouter, FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.testclient import TestClient

from service.app import create_app
from service.deps import READS, Router, bearer_scheme, require_token
from service.settings import Settings

from .conftest import TOKEN


def _routes(app: FastAPI) -> list[Any]:
    """Every route the app serves, with the dependencies it runs with. FastAPI 0.16x keeps an
    included router whole in ``app.routes``; `iter_route_contexts` yields its effective
    routes (older versions copied them into ``app.routes``)."""
    try:
        from fastapi.routing import iter_route_contexts
    except ImportError:  # pragma: no cover - older FastAPI
        return list(app.routes)
    return list(iter_route_contexts(app.routes))


def _calls(dependant: Dependant) -> Iterator[Any]:
    for sub in dependant.dependencies:
        yield sub.call
        yield from _calls(sub)


def unguarded(app: FastAPI) -> list[str]:
    """'METHOD path' of each route that writes without the token check or the bearer scheme."""
    bad = []
    for route in _routes(app):
        writes = sorted(set(route.methods or ()) - READS)
        dependant = getattr(route, "dependant", None)
        calls = set(_calls(dependant)) if dependant is not None else set()
        if require_token not in calls and (writes or dependant is not None):
            bad.append(f"{','.join(writes) or 'GET'} {route.path}: no require_token")
        if writes and bearer_scheme not in calls:
            bad.append(f"{','.join(writes)} {route.path}: no bearer scheme in /docs")
    return bad


def _app(token: str | None = TOKEN) -> FastAPI:
    return create_app(Settings(database_url="sqlite:///:memory:", api_token=token))


def test_every_write_route_carries_the_token_check() -> None:
    app = _app()
    writes = [r for r in _routes(app) if set(r.methods or ()) - READS]
    assert len(writes) >= 4  # POST /sweeps, /sweeps/{id}/cancel, /sweeps/{id}/retry, /runs/{id}/cancel
    assert unguarded(app) == []


def test_the_walk_finds_a_write_added_without_the_router() -> None:
    app = _app()
    plain = APIRouter()

    @plain.post("/plain-write")
    def plain_write() -> None: ...

    app.include_router(plain, prefix="/api/v1")
    assert unguarded(app) == ["POST /api/v1/plain-write: no bearer scheme in /docs"]

    bare = FastAPI()  # an app made without create_app: no check anywhere
    marked = Router()

    @marked.delete("/thing")
    def delete_thing() -> None: ...

    bare.include_router(marked)
    assert unguarded(bare) == ["DELETE /thing: no require_token"]


@pytest.mark.parametrize("token", [None, "wrong"])
def test_every_write_route_refuses_without_the_token(token: str | None) -> None:
    app = _app()
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    writes = [(m, r.path) for r in _routes(app) for m in sorted(set(r.methods or ()) - READS)]
    # no lifespan: a route that reached the database would fail, so a 401 shows the check ran first
    client = TestClient(app, raise_server_exceptions=True)
    for method, path in writes:
        url = path.replace("{sweep_id}", "1").replace("{run_id}", "1")
        resp = client.request(method, url, headers=headers, json={})
        assert resp.status_code == 401, (method, path, resp.status_code, resp.text)
        assert resp.headers["www-authenticate"] == "Bearer"
