"""Fixtures of the service tests: a real uvicorn on 127.0.0.1 over a real SQLite file (one
per session), fresh SQLite stores per test, and PostgreSQL schemas when
HIGOC_TEST_POSTGRES_URL is set."""

from __future__ import annotations

import itertools
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI
from sqlalchemy import Engine, create_engine, text

from service.app import create_app
from service.queue import RunQueue
from service.server import server_config
from service.settings import Settings
from service.store import make_engine, upgrade
from service.sweep_records import create_sweep
from service.sweeps import expand

TOKEN = "test-token-7f3a"
PG_ENV = "HIGOC_TEST_POSTGRES_URL"
# the API server's limits in these tests (table1 needs 180 runs)
MAX_RUNS = 200
MAX_BODY = 64 * 1024


@dataclass(frozen=True)
class Server:
    url: str
    db_url: str
    token: str
    artifacts: Path = Path("artifacts")  # the service's artifact root (HIGOC_ARTIFACTS)

    def client(self, token: str | None = TOKEN) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url + "/api/v1", headers=headers, timeout=30.0)


@contextmanager
def running_api(
    db: Path,
    token: str | None,
    hook: Callable[[FastAPI], None] | None = None,
    db_url: str | None = None,
    **overrides: Any,
) -> Iterator[Server]:
    """A real uvicorn on 127.0.0.1 (a free port) serving create_app over SQLite at ``db``
    (or over ``db_url``, artifacts beside ``db``); ``hook`` may add to the app first;
    ``overrides`` are further Settings fields."""
    db_url = db_url or f"sqlite:///{db}"
    settings = Settings(
        database_url=db_url,
        api_token=token,
        max_runs=MAX_RUNS,
        max_body_bytes=MAX_BODY,
        artifacts=db.parent / "artifacts",
        **overrides,
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    app = create_app(settings)
    if hook is not None:
        hook(app)
    config = server_config(app, settings, log_level="warning", lifespan="on")  # as `higoc api` starts it
    srv = uvicorn.Server(config)
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not srv.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield Server(f"http://127.0.0.1:{port}", db_url, token or "", settings.artifacts)
    finally:
        srv.should_exit = True
        thread.join(timeout=10)
        sock.close()


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def server(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The API with a token, over a SQLite file and (when configured) over PostgreSQL: every
    API test runs against both stores."""
    db = tmp_path_factory.mktemp("api") / "higoc.db"
    if request.param == "sqlite":
        with running_api(db, TOKEN) as srv:
            yield srv
        return
    with pg_schema(f"api_{uuid.uuid4().hex[:10]}") as url, running_api(db, TOKEN, db_url=url) as srv:
        yield srv


@pytest.fixture(scope="session")
def open_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The API without HIGOC_API_TOKEN: open, so loopback only."""
    with running_api(tmp_path_factory.mktemp("open-api") / "higoc.db", None) as srv:
        yield srv


@pytest.fixture()
def api(server: Server) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


@pytest.fixture()
def anon(server: Server) -> Iterator[httpx.Client]:
    with server.client(token=None) as c:
        yield c


@pytest.fixture()
def server_queue(server: Server) -> Iterator[RunQueue]:
    """The queue over the API server's own database file, as a worker would open it."""
    engine = make_engine(server.db_url)
    try:
        yield RunQueue(engine)
    finally:
        engine.dispose()


# -- stores for the store/queue tests: SQLite file, and PostgreSQL when configured --------


def _pg_schema_url(base: str, schema: str) -> str:
    sep = "&" if "?" in base else "?"
    return f"{base}{sep}options=-csearch_path%3D{schema}"


@contextmanager
def pg_schema(schema: str) -> Iterator[str]:
    """A migrated, empty store in a new schema on the PostgreSQL server (dropped afterwards);
    the test is skipped when no server is configured, and fails under CI."""
    base = os.environ.get(PG_ENV)
    if not base:
        if os.environ.get("CI"):
            pytest.fail(f"{PG_ENV} is not set under CI: .ci/run must start PostgreSQL")
        pytest.skip(f"{PG_ENV} is not set: PostgreSQL store tests need a server (.ci/run starts one)")
    admin = create_engine(base)
    with admin.begin() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    url = _pg_schema_url(base, schema)
    try:
        upgrade(url)
        yield url
    finally:
        with admin.begin() as conn:
            conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
        admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A migrated, empty store: a new SQLite file, or a new schema on the PostgreSQL server."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'store.db'}"
        upgrade(url)
        yield url
        return
    with pg_schema(f"t_{uuid.uuid4().hex[:12]}") as url:
        yield url


@pytest.fixture()
def engine(db_url: str) -> Iterator[Engine]:
    eng = make_engine(db_url)
    try:
        yield eng
    finally:
        eng.dispose()


@pytest.fixture()
def queue(engine: Engine) -> RunQueue:
    return RunQueue(engine)


def add_runs(engine: Engine, n: int, name: str = "t", max_attempts: int = 3, **base: Any) -> list[int]:
    """Queue ``n`` smoke runs (seeds 0..n-1) in a new sweep; returns their ids."""
    cells = expand({"task": "roundabout", "preset": "smoke", **base}, {"seed": list(range(n))}, n)
    _, ids, _ = create_sweep(
        engine, name, {"name": name, "n": n, "uid": uuid.uuid4().hex}, cells, None, max_attempts=max_attempts
    )
    return ids


def run_with_media(server: Server) -> tuple[int, str, Path]:
    """A queued run of a new sweep whose evaluation artifact is recorded under a fresh key: its
    id, that key and its media folder's path (not created)."""
    with server.client() as c:
        resp = c.post(
            "/sweeps",
            json={"name": f"m-{uuid.uuid4().hex[:6]}", "base": {"task": "roundabout", "preset": "smoke"}, "grid": {}},
        )
        assert resp.status_code == 201, resp.text
        run_id = int(resp.json()["run_ids"][0])
    key = uuid.uuid4().hex
    engine = make_engine(server.db_url)
    try:
        queue = RunQueue(engine)
        queue.record_artifact("evaluation", key, f"evaluation/{key}.json", 1, run_id)
        queue.mark_artifact_used("evaluation", key, run_id)
    finally:
        engine.dispose()
    return run_id, key, server.artifacts / "media" / key


# -- a small finished sweep, its results written through the queue as a dispatcher would ----

# (label, horizon, policy.steps, seed) -> normalized score; CQL at 40 steps seed 2 is cancelled
# (a missing entry), so that cell has n = 2.
FINISHED_SCORES: dict[tuple[str, int | None, int, int], float] = {
    **{("HiGoC", 1, 30, s): 60.0 + 10 * s for s in range(3)},  # 60, 70, 80
    **{("HiGoC", 3, 30, s): 70.0 + 11 * s for s in range(3)},  # 70, 81, 92: h3 - h1 = 10, 11, 12
    **{("CQL", None, 20, s): 40.0 + 10 * s for s in range(3)},  # 40, 50, 60
    **{("CQL", None, 40, s): 45.0 + 10 * s for s in range(2)},  # 45, 55
}
CURVE_STEPS = (10, 20, 30)


def finished_sweep_body(name: str) -> dict[str, Any]:
    return {
        "name": name,
        "base": {"task": "roundabout", "preset": "smoke", "quality": "medium"},
        "grid": [
            {"algo": "higoc", "label": "HiGoC", "horizon": [1, 3], "seed": [0, 1, 2]},
            {"algo": "cql", "label": "CQL", "policy.steps": [20, 40], "seed": [0, 1, 2]},
        ],
    }


def finish_sweep(client: httpx.Client, queue: RunQueue, name: str) -> int:
    """Submit the sweep above over HTTP, then claim and complete each run with its score and
    two learning curves (curve/normalized_score rising to the score, critic/loss falling)."""
    resp = client.post("/sweeps", json=finished_sweep_body(name))
    assert resp.status_code == 201, resp.text
    sweep_id = int(resp.json()["id"])
    owner = f"finisher-{uuid.uuid4().hex}"
    from service.queue import Metric, RunResult

    for c in queue.claim(owner, 600, limit=100, sweep_id=sweep_id):
        key = (c.config["label"], c.config["horizon"], c.config["policy"]["steps"], c.config["seed"])
        if key not in FINISHED_SCORES:
            queue.request_cancel(c.id)
            assert queue.mark_cancelled(c.id, owner)
            continue
        score = FINISHED_SCORES[key]
        curve = [Metric(st, "curve/normalized_score", score * st / CURVE_STEPS[-1]) for st in CURVE_STEPS]
        curve += [Metric(st, "critic/loss", 10.0 / st + c.config["seed"]) for st in CURVE_STEPS]
        result = RunResult(
            score, score / 2, 0.1, 0.0, 4, [score / 2] * 4, extra={"reused": ["dataset"] if c.config["seed"] else []}
        )
        assert queue.complete(c.id, owner, result, curve)
    return sweep_id


_DATA_SEEDS = itertools.count(5000)


def own_data_seed() -> int:
    """A data seed no other test of this session uses: a run of it shares no stage key (and so no
    progress file under the session's artifact root) with another test's runs."""
    return next(_DATA_SEEDS)


def write_progress(
    artifacts: Path, config: dict[str, Any], kind: str = "policy", age_s: float = 0.0, **fields: Any
) -> Path:
    """The progress file a running stage of ``kind`` writes beside its artifact (as
    higoc.pipeline.resume does), for the run of ``config``, last updated ``age_s`` ago."""
    import json

    from higoc.artifacts import progress_path, store_artifact_path
    from higoc.config import ExperimentConfig

    key = ExperimentConfig.model_validate(config).stage_keys()[kind]
    assert key is not None
    path = progress_path(store_artifact_path(artifacts, kind, key))
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"loop": 1, "step": 1200, "steps": 3000, "steps_per_s": 25.0, "eta_s": 72.0, "resumed_at": None}
    data.update(fields, updated=time.time() - age_s)
    path.write_text(json.dumps(data), encoding="utf-8")
    return path
