"""Slow clients are cut off (issue 35): a real uvicorn on 127.0.0.1, as `higoc api` starts it
(service.server.server_config), with a 1 s request bound and at most 4 connections, and real
sockets that send their headers or body a byte at a time, or nothing."""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from .conftest import TOKEN, Server, running_api

BOUND_S = 1.0  # HIGOC_REQUEST_TIMEOUT_S of this server
CONNECTIONS = 4  # HIGOC_MAX_CONNECTIONS of this server
SLACK_S = 2.0  # a loaded 2-core machine: the cut comes within the bound and this


@pytest.fixture(scope="module")
def slow_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    def hook(app: Any) -> None:
        @app.get("/api/v1/slow-answer")
        def slow_answer() -> dict[str, float]:
            time.sleep(2.5 * BOUND_S)  # the app's own work: not the client's slowness
            return {"slept_s": 2.5 * BOUND_S}

    db = tmp_path_factory.mktemp("slow-clients") / "higoc.db"
    with running_api(db, TOKEN, hook, request_timeout_s=BOUND_S, max_connections=CONNECTIONS) as srv:
        yield srv


def _connect(server: Server) -> socket.socket:
    host, port = server.url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=5)


def _trickle(sock: socket.socket, data: bytes, every_s: float, give_up_s: float) -> tuple[float | None, bytes]:
    """Send ``data`` a byte every ``every_s`` (then nothing) until the server closes the
    connection or ``give_up_s`` passes: the seconds it took the server to close (None if it
    never did) and what it answered."""
    t0 = time.monotonic()
    got = b""
    i = 0
    while time.monotonic() - t0 < give_up_s:
        readable, _, _ = select.select([sock], [], [], every_s)
        if readable:
            try:
                chunk = sock.recv(65536)
            except ConnectionResetError:
                return time.monotonic() - t0, got
            if not chunk:
                return time.monotonic() - t0, got
            got += chunk
            continue
        if i < len(data):
            try:
                sock.sendall(data[i : i + 1])
            except (BrokenPipeError, ConnectionResetError):
                return time.monotonic() - t0, got
            i += 1
    return None, got


def test_headers_sent_a_byte_at_a_time_are_cut_off(slow_api: Server) -> None:
    with _connect(slow_api) as sock:
        sock.sendall(b"GET /api/v1/healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        closed, answer = _trickle(sock, b"X-Slow: " + b"a" * 200, every_s=0.1, give_up_s=BOUND_S + 6)
    assert closed is not None and closed < BOUND_S + SLACK_S, closed
    assert answer.startswith(b"HTTP/1.1 408 "), answer[:100]


def test_a_connection_that_sends_nothing_is_cut_off(slow_api: Server) -> None:
    with _connect(slow_api) as sock:
        closed, answer = _trickle(sock, b"", every_s=0.1, give_up_s=BOUND_S + 6)
    assert closed is not None and closed < BOUND_S + SLACK_S, closed
    assert answer.startswith(b"HTTP/1.1 408 "), answer[:100]


def test_the_next_request_on_a_kept_alive_connection_is_bounded_too(slow_api: Server) -> None:
    """After one answer, the next request's headers trickle in: uvicorn's keep-alive timer
    stops at the first byte, the request bound does not."""
    with _connect(slow_api) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        first = sock.recv(65536)
        assert first.startswith(b"HTTP/1.1 200 "), first[:100]
        closed, _ = _trickle(sock, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n", every_s=0.1, give_up_s=8)
    assert closed is not None and closed < BOUND_S + SLACK_S, closed


def test_a_body_sent_a_byte_at_a_time_is_cut_off_and_nothing_is_stored(slow_api: Server) -> None:
    body = b'{"name": "slow-body", "base": {"task": "roundabout", "preset": "smoke"}, "grid": {}}'
    head = (
        f"POST /api/v1/sweeps HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    with _connect(slow_api) as sock:
        sock.sendall(head)
        closed, answer = _trickle(sock, body, every_s=0.1, give_up_s=BOUND_S + 8)
    assert closed is not None and closed < BOUND_S + SLACK_S, closed
    assert b" 201 " not in answer
    with slow_api.client() as c:
        assert all(s["name"] != "slow-body" for s in c.get("/sweeps").json()["items"])


def test_a_slow_answer_is_not_the_clients_fault(slow_api: Server) -> None:
    """The bound covers receiving the request, not the service's work on it."""
    t0 = time.monotonic()
    resp = httpx.get(slow_api.url + "/api/v1/slow-answer", timeout=30)
    assert resp.status_code == 200 and time.monotonic() - t0 >= 2.5 * BOUND_S


def test_connections_past_the_cap_get_a_503_until_the_slow_ones_are_cut(slow_api: Server) -> None:
    held = [_connect(slow_api) for _ in range(CONNECTIONS)]
    try:
        time.sleep(0.3)  # the server has accepted them
        over = httpx.get(slow_api.url + "/healthz", timeout=10)
        assert over.status_code == 503, over.status_code
        deadline = time.monotonic() + BOUND_S + SLACK_S + 2
        while time.monotonic() < deadline:
            resp = httpx.get(slow_api.url + "/healthz", timeout=10)
            if resp.status_code == 200:
                break
            time.sleep(0.2)
        assert resp.status_code == 200, "the idle connections were never cut, so the cap stayed full"
        for sock in held:  # each idle connection was closed by the server
            sock.settimeout(1)
            assert sock.recv(65536).startswith(b"HTTP/1.1 408 ")
    finally:
        for sock in held:
            sock.close()


def test_the_numbers_are_in_docs_cluster(tmp_path: Path) -> None:
    """docs/cluster.md gives the defaults beside the advice to put a reverse proxy in front."""
    from service.settings import Settings

    text = (Path(__file__).resolve().parents[2] / "docs" / "cluster.md").read_text(encoding="utf-8")
    s = Settings(database_url=f"sqlite:///{tmp_path}/x.db")
    assert f"HIGOC_REQUEST_TIMEOUT_S` ({s.request_timeout_s:g} s" in text
    assert f"HIGOC_MAX_CONNECTIONS` ({s.max_connections}" in text
    assert "reverse proxy" in text


def test_higoc_api_serves_with_these_bounds(tmp_path: Path) -> None:
    """`higoc api` itself (a subprocess, as a user starts it) cuts an idle connection with a
    408 within HIGOC_REQUEST_TIMEOUT_S."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {
        **os.environ,
        "HIGOC_DATABASE_URL": f"sqlite:///{tmp_path / 'higoc.db'}",
        "HIGOC_ARTIFACTS": str(tmp_path / "artifacts"),
        "HIGOC_REQUEST_TIMEOUT_S": str(BOUND_S),
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }
    env.pop("HIGOC_API_TOKEN", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "workers.cli", "api", "--port", str(port)],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, "higoc api did not start"
            time.sleep(0.3)
        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
            closed, answer = _trickle(sock, b"", every_s=0.1, give_up_s=BOUND_S + 6)
        assert closed is not None and closed < BOUND_S + SLACK_S, closed
        assert answer.startswith(b"HTTP/1.1 408 "), answer[:100]
    finally:
        proc.terminate()
        proc.wait(timeout=30)
