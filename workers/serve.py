"""Process entry points of the workers layer: `higoc dispatcher` and `higoc serve`.

`dispatcher` joins Ray (RAY_ADDRESS, or a local loopback Ray) and works the queue until
SIGTERM/SIGINT. `serve` is the one-machine service: migrations, the API under uvicorn, a
dispatcher thread and a local Ray in one process; Ctrl-C stops all three. Either saves a study
while it runs where asked (``save``: workers.study_saver).
"""

from __future__ import annotations

import importlib
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from workers.ray_runtime import apply_ray_env
from workers.study_saver import SaveSettings, start_saver

log = logging.getLogger("higoc.serve")

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=level.upper(), format=LOG_FORMAT, stream=sys.stderr)


def load_pipeline(spec: str | None) -> Any:
    """`module:attribute` naming a Pipeline (object, class or factory); None -> higoc.pipeline."""
    from workers.tasks import RealPipeline

    if not spec:
        return RealPipeline()
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"--pipeline: expected module:attribute, got {spec!r}")
    obj = getattr(importlib.import_module(module_name), attr)
    # a class or a factory function is called; an object with build() is used as it is
    return obj() if isinstance(obj, type) or not hasattr(obj, "build") else obj


def make_dispatcher(
    database_url: str,
    artifacts: Path,
    lease_s: float = 60.0,
    max_runs: int | None = None,
    pipeline: str | None = None,
    retry_base_s: float = 5.0,
) -> Any:
    from service.queue import RunQueue
    from service.store import make_engine
    from workers.dispatcher import Dispatcher, DispatcherSettings

    settings = DispatcherSettings(lease_s=lease_s, max_runs=max_runs, retry_base_s=retry_base_s)
    queue = RunQueue(make_engine(database_url))
    return Dispatcher(queue, artifacts, settings, pipeline=load_pipeline(pipeline))


def run_dispatcher(
    num_cpus: int | None = None,
    lease_s: float = 60.0,
    max_runs: int | None = None,
    pipeline: str | None = None,
    retry_base_s: float = 5.0,
    upgrade_db: bool = True,
    save: SaveSettings | None = None,
) -> None:
    """`higoc dispatcher`: work the queue on Ray until SIGTERM or SIGINT; with ``save``, the
    study saved at its start, every interval and at its stop."""
    apply_ray_env()
    from service.settings import Settings
    from service.store import upgrade
    from workers import ray_runtime

    settings = Settings()
    if upgrade_db:
        upgrade(settings.database_url)
    saver = start_saver(settings.database_url, settings.artifacts, save)
    conn = ray_runtime.connect(num_cpus=num_cpus)
    log.info(
        "Ray: %s, %d CPU(s); database %s; artifacts %s",
        conn.address or f"local ({conn.gcs_address})",
        conn.num_cpus,
        settings.database_shown,
        settings.artifacts.resolve(),
    )
    dispatcher = make_dispatcher(settings.database_url, settings.artifacts, lease_s, max_runs, pipeline, retry_base_s)
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        log.info("signal %d: no more claims; exiting", signum)
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        dispatcher.run(stop)
    finally:
        ray_runtime.shutdown()
        if saver is not None:
            saver.stop()


def run_serve(
    host: str = "127.0.0.1",
    port: int = 8000,
    num_cpus: int | None = None,
    lease_s: float = 60.0,
    log_level: str = "info",
    save: SaveSettings | None = None,
) -> None:
    """`higoc serve`: migrations, API, dispatcher and local Ray together; Ctrl-C stops all. With
    ``save``, the study saved at the start, every interval and after the dispatcher stopped."""
    apply_ray_env()
    import uvicorn

    from service.app import create_app
    from service.cli import is_loopback
    from service.server import server_config
    from service.settings import Settings
    from service.store import upgrade
    from workers import ray_runtime

    settings = Settings()
    if settings.token is None and not is_loopback(host):
        raise ValueError(f"--host: {host} is not a loopback address; set HIGOC_API_TOKEN to listen on it")
    upgrade(settings.database_url)
    saver = start_saver(settings.database_url, settings.artifacts, save)
    conn = ray_runtime.connect(num_cpus=num_cpus)
    dispatcher = make_dispatcher(settings.database_url, settings.artifacts, lease_s)
    stop = threading.Event()
    worker = threading.Thread(target=dispatcher.run, args=(stop,), name="dispatcher", daemon=True)
    worker.start()
    log.info(
        "serving http://%s:%d (dashboard at /ui, API docs at /docs); Ray %s with %d CPU(s); database %s; artifacts %s",
        host,
        port,
        conn.address or "local",
        conn.num_cpus,
        settings.database_shown,
        settings.artifacts.resolve(),
    )
    server = uvicorn.Server(server_config(create_app(settings), settings, host=host, port=port, log_level="warning"))
    try:
        server.run()  # returns on SIGINT / SIGTERM (uvicorn's own handlers)
    finally:
        stop.set()
        worker.join(timeout=30)
        ray_runtime.shutdown()
        if saver is not None:
            saver.stop()
        log.info("stopped API, dispatcher and Ray")
