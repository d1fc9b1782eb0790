"""Fixtures of the workers tests: ONE local Ray for the session (loopback, 2 CPUs, files under
a short temp dir), a fresh migrated SQLite store per test, the real API under uvicorn."""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
# workers_support and worker_fakes are imported by name, here and in dispatcher subprocesses
sys.path.insert(0, str(Path(__file__).resolve().parent))

from workers_support import Api, Store, free_port, wait_for  # noqa: E402

from service.queue import RunQueue  # noqa: E402
from service.store import make_engine, upgrade  # noqa: E402
from workers import ray_runtime  # noqa: E402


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


@pytest.fixture
def store(tmp_path: Path) -> Store:
    url = f"sqlite:///{tmp_path / 'higoc.db'}"
    upgrade(url)
    return Store(url, RunQueue(make_engine(url)), tmp_path / "artifacts", tmp_path / "markers", tmp_path)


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
