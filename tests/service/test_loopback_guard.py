"""Without HIGOC_API_TOKEN the API answers this machine only: other Host names (DNS
rebinding), writes a browser sends from another site, and a bind beyond loopback are refused,
whoever started the server. A real uvicorn on 127.0.0.1 without a token."""

from __future__ import annotations

import asyncio
from typing import Any

import httpx
import pytest

from service.middleware import LoopbackGuard

from .conftest import Server

SWEEP = {"name": "guard", "base": {"task": "roundabout", "preset": "smoke"}, "grid": {"seed": [0]}}


def _client(server: Server) -> httpx.Client:
    return httpx.Client(base_url=server.url + "/api/v1", timeout=30.0)


def test_loopback_clients_read_and_write_without_a_token(open_server: Server) -> None:
    with _client(open_server) as c:
        assert c.get("/queue").status_code == 200
        assert c.get("/queue", headers={"Host": "localhost:8000"}).status_code == 200
        created = c.post("/sweeps", json=SWEEP)
        assert created.status_code == 201, created.text
        same_site = c.post(
            f"/runs/{created.json()['run_ids'][0]}/cancel",
            headers={"Origin": open_server.url, "Sec-Fetch-Site": "same-origin"},
        )
        assert same_site.status_code == 200, same_site.text


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8000", "10.0.0.5:8000", "127.0.0.1.evil.example"])
def test_other_host_names_are_refused(open_server: Server, host: str) -> None:
    with _client(open_server) as c:
        resp = c.get("/sweeps", headers={"Host": host})
        assert resp.status_code == 400 and "not one of this service's names" in resp.text


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "http://evil.example"},
        {"Origin": "null"},
        {"Sec-Fetch-Site": "cross-site"},
        {"Origin": "https://127.0.0.1.evil.example", "Content-Type": "application/x-www-form-urlencoded"},
    ],
)
def test_cross_site_writes_are_refused_and_change_nothing(open_server: Server, headers: dict[str, str]) -> None:
    with _client(open_server) as c:
        run_id = c.post("/sweeps", json={**SWEEP, "name": "guard-2"}).json()["run_ids"][0]
        resp = c.post(f"/runs/{run_id}/cancel", headers=headers)
        assert resp.status_code == 403 and "cross-site" in resp.text
        assert c.get(f"/runs/{run_id}").json()["status"] == "queued"
        assert c.post("/sweeps", json={**SWEEP, "name": "guard-3"}, headers=headers).status_code == 403


def test_writes_from_another_local_origin_are_refused(open_server: Server) -> None:
    """A page of another web app on this machine (another port) cannot press the dashboard's
    buttons: its Origin is loopback but not this service's."""
    port = int(open_server.url.rsplit(":", 1)[1])
    with _client(open_server) as c:
        run_id = c.post("/sweeps", json={**SWEEP, "name": "guard-origin"}).json()["run_ids"][0]
        for headers in (
            {"Origin": f"http://127.0.0.1:{port + 1}"},
            {"Origin": f"http://localhost:{port}"},
            {"Sec-Fetch-Site": "same-site"},
        ):
            resp = c.post(f"/runs/{run_id}/cancel", headers=headers)
            assert resp.status_code == 403 and "cross-origin" in resp.text, headers
        assert c.get(f"/runs/{run_id}").json()["status"] == "queued"
        ok = c.post(f"/runs/{run_id}/cancel", headers={"Origin": f"http://127.0.0.1:{port}"})
        assert ok.status_code == 200, ok.text


def test_a_write_from_the_same_host_and_port_but_another_scheme_or_a_non_origin_is_refused(
    open_server: Server,
) -> None:
    """The Origin check compares scheme, host and port with the request's own: an https page
    on the same host:port is another origin, and an Origin that is not scheme://host[:port]
    (a path, user info, a bad port) is no origin of this service."""
    port = int(open_server.url.rsplit(":", 1)[1])
    with _client(open_server) as c:
        run_id = c.post("/sweeps", json={**SWEEP, "name": "guard-scheme"}).json()["run_ids"][0]
        for origin in (
            f"https://127.0.0.1:{port}",
            f"http://127.0.0.1:{port}/",
            f"http://127.0.0.1:{port}/evil",
            f"http://127.0.0.1:{port}@evil.example",
            f"http://x@127.0.0.1:{port}",
            f"http://127.0.0.1:{port}x",
            f"ftp://127.0.0.1:{port}",
            "127.0.0.1",
        ):
            resp = c.post(f"/runs/{run_id}/cancel", headers={"Origin": origin})
            assert resp.status_code == 403, (origin, resp.status_code)
        assert c.get(f"/runs/{run_id}").json()["status"] == "queued"
        # the default port written or left out is the same origin
        for k, (host, origin) in enumerate(
            (("127.0.0.1:80", "http://127.0.0.1"), ("127.0.0.1", "http://127.0.0.1:80"))
        ):
            other = c.post("/sweeps", json={**SWEEP, "name": f"guard-port-{k}"}).json()["run_ids"][0]
            ok = c.post(f"/runs/{other}/cancel", headers={"Host": host, "Origin": origin})
            assert ok.status_code == 200, (host, origin, ok.text)


def test_a_token_lifts_the_guard_but_not_the_host_check(tmp_path: Any) -> None:
    """With a token, writes from anywhere need it; the Host must still be one of the
    service's names: a configured one (HIGOC_ALLOWED_HOSTS) answers, others do not."""
    from .conftest import TOKEN, running_api

    with running_api(tmp_path / "higoc.db", TOKEN, allowed_hosts="higoc.lab.example,*.lab.example") as srv:
        with srv.client() as c:
            assert c.get("/queue", headers={"Host": "higoc.lab.example"}).status_code == 200
            assert c.get("/queue", headers={"Host": "node3.lab.example:8000"}).status_code == 200
            created = c.post("/sweeps", json=SWEEP, headers={"Host": "higoc.lab.example", "Origin": "http://x.example"})
            assert created.status_code == 201, created.text
            assert c.get("/queue", headers={"Host": "evil.example"}).status_code == 400


def test_a_bind_beyond_loopback_without_a_token_is_refused() -> None:
    """uvicorn --factory service.app:create_app --host 0.0.0.0 skips the CLI's check; the app
    refuses every request. (A scope, not a socket: the tests never listen beyond loopback.)"""
    calls: list[Any] = []

    async def app(scope: Any, receive: Any, send: Any) -> None:
        calls.append(scope)

    sent: list[dict[str, Any]] = []

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b""}

    def request(server: tuple[str, int], token_set: bool) -> int:
        sent.clear()
        scope = {
            "type": "http",
            "method": "GET",
            "path": "/api/v1/queue",
            "headers": [(b"host", b"127.0.0.1")],
            "server": server,
            "query_string": b"",
        }
        asyncio.run(LoopbackGuard(app, token_set)(scope, receive, send))
        return int(sent[0]["status"]) if sent else 200

    assert request(("0.0.0.0", 8000), token_set=False) == 403
    assert b"loopback only" in sent[1]["body"]
    assert request(("192.168.1.20", 8000), token_set=False) == 403
    assert request(("127.0.0.1", 8000), token_set=False) == 200
    assert request(("::1", 8000), token_set=False) == 200
    assert request(("0.0.0.0", 8000), token_set=True) == 200
    assert len(calls) == 3


def test_a_route_added_later_needs_the_token_to_write(tmp_path: Any) -> None:
    from .conftest import TOKEN, running_api

    def hook(app: Any) -> None:
        @app.post("/api/v1/new-write")
        def new_write() -> dict[str, str]:
            return {"ok": "yes"}

        @app.get("/api/v1/new-read")
        def new_read() -> dict[str, str]:
            return {"ok": "yes"}

    with running_api(tmp_path / "higoc.db", TOKEN, hook) as srv:
        with srv.client(token=None) as anon, srv.client() as auth, srv.client(token="wrong") as wrong:
            assert anon.post("/new-write").status_code == 401
            assert wrong.post("/new-write").status_code == 401
            assert auth.post("/new-write").json() == {"ok": "yes"}
            assert anon.get("/new-read").status_code == 200
