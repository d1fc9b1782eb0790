"""A study saved mid-way on one machine and loaded on another (service/study.py): the
dispatcher there, on the session's real local Ray with the fast stand-in stages, runs only the
run that was unfinished, reusing every imported stage."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from worker_fakes import FakePipeline
from workers_support import FAST, Store, drain, smoke

from service.queue import RunQueue
from service.store import make_engine, upgrade
from service.study import load_study, save_study
from workers.dispatcher import Dispatcher

pytestmark = pytest.mark.usefixtures("ray_session")


def builds(markers: Path) -> Counter[str]:
    log = markers / "builds.log"
    lines = log.read_text().splitlines() if log.exists() else []
    return Counter(line.split()[0] for line in lines)


def test_the_loaded_study_runs_only_what_was_unfinished(store: Store, tmp_path: Path) -> None:
    ids = store.add_sweep([smoke(horizon=h, seed=s) for s in (0, 1) for h in (1, 3)])
    # another machine holds all four; it gives three back and keeps the last one leased
    claimed = store.queue.claim("elsewhere", 600, limit=4)
    assert [c.id for c in claimed] == ids
    for rid in ids[:3]:
        store.queue.release(rid, "elsewhere")
    source = Dispatcher(store.queue, store.artifacts, FAST, pipeline=FakePipeline(str(store.markers), 0.05))
    drain(source, store, ids[:3])
    assert builds(store.markers) == Counter(dataset=1, goal_model=2, policy=2, evaluation=3)
    sweep_id = int(store.runs(ids)[ids[0]].sweep_id or 0)
    save_study(store.engine(), store.artifacts, tmp_path / "bundle", [sweep_id], with_policies=True)

    url = f"sqlite:///{tmp_path / 'target.db'}"
    upgrade(url)
    target = Store(url, RunQueue(make_engine(url)), tmp_path / "t-artifacts", tmp_path / "t-markers", tmp_path)
    loaded = load_study(target.engine(), target.artifacts, tmp_path / "bundle")
    mapped = [loaded.run_ids[r] for r in ids]
    assert loaded.requeued == [mapped[3]]
    runs = drain(
        Dispatcher(target.queue, target.artifacts, FAST, pipeline=FakePipeline(str(target.markers), 0.05)),
        target,
        mapped,
    )
    assert {r.status for r in runs.values()} == {"succeeded"}
    # the dataset, both goal models and policies came with the bundle: one evaluation is all
    assert builds(target.markers) == Counter(evaluation=1)
    results = target.results(mapped)
    assert [results[m][0].normalized_score for m in mapped] == [1.0, 3.0, 11.0, 13.0]
    target.engine().dispose()
