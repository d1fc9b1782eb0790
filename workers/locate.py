"""RUN of `higoc render` and `higoc plot value-map | subgoals` as a service run id: its config
from the store, its stage artifacts where the store recorded them, its media folder under the
artifact root (HIGOC_ARTIFACTS), where the dashboard's run page finds the pictures. A path is
a `higoc run` work directory (higoc.cli.render.local_locator)."""

from __future__ import annotations

from pathlib import Path

from higoc.cli.render import local_locator
from higoc.config import ExperimentConfig
from higoc.viz.runs import RunFiles, RunNotFound, service_run


def locate_run(run: str) -> RunFiles:
    if not run.isdigit() or Path(run).exists():
        return local_locator(run)
    from service import records
    from service.errors import NotFound
    from service.queue import RunQueue
    from service.settings import Settings
    from service.store import make_engine

    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        try:
            detail = records.run_detail(engine, int(run))
        except NotFound as exc:
            raise RunNotFound(f"run {run}: not in the store at {settings.database_shown}") from exc
        cfg = ExperimentConfig.model_validate(detail["config"])
        queue = RunQueue(engine)
        paths: dict[str, Path | None] = {}
        for name, (kind, key, _) in cfg.stage_artifacts().items():
            info = queue.find_artifact(kind, key)
            paths[name] = Path(info.path) if info is not None else None
        return service_run(cfg, settings.artifacts, paths)
    finally:
        engine.dispose()
