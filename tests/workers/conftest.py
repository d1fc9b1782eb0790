"""Fixtures of the workers tests: ONE local Ray for the session (loopback, 2 CPUs, files under
a short temp dir), a fresh migrated SQLite store per test, and helpers to queue runs and to
drive a dispatcher until the queue is drained."""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # worker_fakes, for subprocesses too

import ray  # noqa: E402
from sqlalchemy import select  # noqa: E402
from sqlalchemy.orm import Session  # noqa: E402

from service.queue import RunQueue  # noqa: E402
from service.records import create_sweep  # noqa: E402
from service.store import Result, Run, make_engine, upgrade  # noqa: E402
from service.sweeps import expand  # noqa: E402
from workers import ray_runtime  # noqa: E402
from workers.dispatcher import Dispatcher, DispatcherSettings  # noqa: E402

WORKERS_TEST_DIR = Path(__file__).resolve().parent
REPO = WORKERS_TEST_DIR.parent.parent


@pytest.fixture(scope="session")
def short_tmp() -> Iterator[Path]:
    """A short absolute dir (Ray's unix socket paths must stay under 107 characters)."""
    path = Path(tempfile.mkdtemp(prefix="hgw-", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="session")
def ray_session(short_tmp: Path) -> Iterator[ray_runtime.RayConnection]:
    os.environ.pop("RAY_ADDRESS", None)
    conn = ray_runtime.connect(num_cpus=2, temp_dir=short_tmp / "ray")
    yield conn
    ray_runtime.shutdown()


@dataclass
class Store:
    url: str
    queue: RunQueue
    artifacts: Path
    markers: Path
    root: Path

    def engine(self) -> Any:
        return self.queue._engine

    def add_sweep(self, configs: list[dict[str, Any]], name: str = "t", max_attempts: int = 3) -> list[int]:
        """Queue one run per config, stored as the API stores a sweep; returns their ids."""
        cells = [cell for raw in configs for cell in expand(raw, {}, max_runs=10)]
        _, ids, _ = create_sweep(self.engine(), name, {"configs": configs}, cells, None, max_attempts)
        return list(ids)

    def runs(self, ids: list[int]) -> dict[int, Run]:
        with Session(self.engine()) as s:
            return {r.id: r for r in s.scalars(select(Run).where(Run.id.in_(ids)))}

    def results(self, ids: list[int]) -> dict[int, list[Result]]:
        with Session(self.engine()) as s:
            out: dict[int, list[Result]] = {i: [] for i in ids}
            for r in s.scalars(select(Result).where(Result.run_id.in_(ids))):
                out[r.run_id].append(r)
            return out


@pytest.fixture
def store(tmp_path: Path) -> Store:
    url = f"sqlite:///{tmp_path / 'higoc.db'}"
    upgrade(url)
    return Store(url, RunQueue(make_engine(url)), tmp_path / "artifacts", tmp_path / "markers", tmp_path)


FAST = DispatcherSettings(lease_s=6.0, poll_s=0.1, reclaim_every_s=0.5, retry_base_s=0.2)


def drain(dispatcher: Dispatcher, store: Store, ids: list[int], timeout_s: float = 90.0) -> dict[int, Run]:
    """Step `dispatcher` until every run in `ids` is finished; returns the runs."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        dispatcher.step()
        runs = store.runs(ids)
        if all(r.status in ("succeeded", "failed", "cancelled") for r in runs.values()):
            return runs
    raise AssertionError(f"runs not finished in {timeout_s} s: {[(r.id, r.status) for r in store.runs(ids).values()]}")


def run_in_thread(dispatcher: Dispatcher) -> tuple[threading.Event, threading.Thread]:
    stop = threading.Event()
    t = threading.Thread(target=dispatcher.run, args=(stop,), daemon=True)
    t.start()
    return stop, t


def wait_for(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def smoke(**fields: Any) -> dict[str, Any]:
    return {"task": "roundabout", "preset": "smoke", **fields}


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Api:
    base: str  # http://127.0.0.1:<port>/api/v1
    store: Store

    def client(self) -> Any:
        import httpx

        return httpx.Client(base_url=self.base, timeout=30.0)


@pytest.fixture
def api(store: Store) -> Iterator[Api]:
    """The real REST app under uvicorn on 127.0.0.1, over this test's SQLite store."""
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    settings = Settings(database_url=store.url, artifacts=store.artifacts, api_token=None)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    wait_for(lambda: server.started, 30, "uvicorn to start")
    yield Api(f"http://127.0.0.1:{port}/api/v1", store)
    server.should_exit = True
    t.join(timeout=10)


def dispatcher_env(store: Store, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        HIGOC_DATABASE_URL=store.url,
        HIGOC_ARTIFACTS=str(store.artifacts),
        HIGOC_FAKE_MARKERS=str(store.markers),
        PYTHONPATH=os.pathsep.join([str(WORKERS_TEST_DIR), str(REPO)]),
        PYTHONUNBUFFERED="1",
    )
    env.update(extra)
    return env


def start_dispatcher(store: Store, log_name: str, args: list[str], **env: str) -> Any:
    """`higoc dispatcher ARGS` as a subprocess of its own process group, output to a log."""
    import subprocess

    log = open(store.root / log_name, "wb")
    return subprocess.Popen(
        [sys.executable, "-m", "workers.cli", "dispatcher", *args],
        cwd=str(store.root), env=dispatcher_env(store, **env), stdout=log, stderr=subprocess.STDOUT,
        start_new_session=True,
    )
