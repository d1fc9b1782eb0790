"""The dispatcher and stage cache on the session's real local Ray and a real SQLite store,
with fast stand-in stages (worker_fakes.FakePipeline): sharing, reuse, rebuilds, retries,
cancellation (a Ray worker killed mid-task: tests/workers/test_faults.py)."""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pytest
import ray
from worker_fakes import FakePipeline
from workers_support import FAST, REPO, Api, Store, drain, smoke, wait_for

from higoc.config import ExperimentConfig
from service.sweeps import expand
from workers.dispatcher import Dispatcher, DispatcherSettings
from workers.stage_cache import plan_run

pytestmark = pytest.mark.usefixtures("ray_session")

TABLE1 = REPO / "examples" / "sweeps" / "table1.json"  # the paper's Table I as a sweep


def builds(store: Store) -> Counter[str]:
    log = store.markers / "builds.log"
    lines = log.read_text().splitlines() if log.exists() else []
    return Counter(line.split()[0] for line in lines)


def make(store: Store, delay_s: float = 0.2, **settings: float) -> Dispatcher:
    s = DispatcherSettings(**{**FAST.__dict__, **settings})
    return Dispatcher(store.queue, store.artifacts, s, pipeline=FakePipeline(str(store.markers), delay_s))


def test_stages_are_shared_recorded_and_reused_across_sweeps(store: Store) -> None:
    grid = [smoke(horizon=h, seed=s) for h in (1, 3) for s in (0, 1)]
    ids = store.add_sweep(grid)
    runs = drain(make(store), store, ids)
    assert {r.status for r in runs.values()} == {"succeeded"}
    # one dataset for all; goal model and policy per seed (H changes only evaluation)
    assert builds(store) == Counter(dataset=1, goal_model=2, policy=2, evaluation=4)
    results = store.results(ids)
    assert all(len(v) == 1 for v in results.values())
    by_cell = {(runs[i].horizon, runs[i].seed): results[i][0].normalized_score for i in ids}
    assert by_cell == {(1, 0): 1.0, (3, 0): 3.0, (1, 1): 11.0, (3, 1): 13.0}
    # every run is marked as a user of the artifacts of its chain
    for i in ids:
        cfg = ExperimentConfig.model_validate(runs[i].config)
        for kind, key in plan_run(cfg).stages:
            info = store.queue.find_artifact(kind, key)
            assert info is not None and Path(info.path).exists()
            assert Path(info.path).parent == store.artifacts.resolve() / kind

    # the same cells in a new sweep, a new dispatcher: nothing is built again
    again = store.add_sweep(grid, name="again")
    runs2 = drain(make(store), store, again)
    assert {r.status for r in runs2.values()} == {"succeeded"}
    assert builds(store) == Counter(dataset=1, goal_model=2, policy=2, evaluation=4)
    res2 = store.results(again)
    assert sorted(r[0].normalized_score for r in res2.values()) == sorted(by_cell.values())
    assert all(r[0].extra["reused"] == ["dataset", "goal_model", "policy", "evaluation"] for r in res2.values())


def test_missing_or_corrupt_artifact_is_rebuilt(store: Store) -> None:
    ids = store.add_sweep([smoke(horizon=1, seed=0)])
    drain(make(store), store, ids)
    cfg = ExperimentConfig.model_validate(store.runs(ids)[ids[0]].config)
    policy = store.queue.find_artifact("policy", cfg.policy_key())
    dataset = store.queue.find_artifact("dataset", cfg.dataset_key())
    assert policy is not None and dataset is not None
    Path(policy.path).write_text("{not json")  # corrupt
    os.remove(dataset.path)  # missing
    # a new horizon needs the policy (and, through it, the dataset) again
    ids2 = store.add_sweep([smoke(horizon=5, seed=0)], name="h5")
    runs = drain(make(store), store, ids2)
    assert runs[ids2[0]].status == "succeeded"
    assert builds(store) == Counter(dataset=2, goal_model=1, policy=2, evaluation=2)
    assert json.loads(Path(policy.path).read_text())["kind"] == "policy"


def test_application_error_is_retried_then_failed_with_traceback(store: Store) -> None:
    ids = store.add_sweep([smoke(label="raise", seed=7), smoke(label="ok", seed=8)], max_attempts=2)
    runs = drain(make(store), store, ids)
    bad, good = runs[ids[0]], runs[ids[1]]
    assert bad.status == "failed" and bad.attempts == 2
    assert "Traceback" in (bad.error or "") and "planned failure in the policy stage (seed 7)" in bad.error
    assert good.status == "succeeded" and good.attempts == 1
    assert builds(store)["policy"] == 2 + 1  # two tries of the bad one, one of the good one
    assert store.results(ids)[ids[0]] == []


def test_a_failed_runs_cause_shows_first_without_colour_codes(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ray's traceback of a stage that raised starts with a coloured "ray::..." line below the
    dispatcher's "stage policy KEY failed:": the run's error is stored without the colour
    codes, and the API's run and runs list and `higoc runs show` give the exception's own line
    first, the last attempt's."""
    from typer.testing import CliRunner

    from workers.cli import app

    store = api.store
    ids = store.add_sweep([smoke(label="raise", seed=7)], max_attempts=2)
    (run,) = drain(make(store), store, ids).values()
    cause = "RuntimeError: planned failure in the policy stage (seed 7)"
    assert run.status == "failed" and run.error is not None
    assert "ray::" in run.error and "\x1b" not in run.error  # Ray's header, its colours stripped
    assert run.error.startswith("stage policy ") and "[attempt 2] stage policy " in run.error
    with api.client() as c:
        shown = c.get(f"/runs/{run.id}").json()
        (listed,) = c.get("/runs", params={"sweep_id": run.sweep_id}).json()["items"]
    assert shown["cause"] == listed["cause"] == cause
    assert shown["error"] == listed["error"] == run.error

    monkeypatch.setenv("HIGOC_URL", api.base.removesuffix("/api/v1"))
    out = CliRunner().invoke(app, ["runs", "show", str(run.id)])
    assert out.exit_code == 0, out.output
    lines = out.output.splitlines()
    assert lines[1] == f"error: {cause}"  # right below the status line, before the tracebacks
    assert lines.index(f"error: {cause}") < min(
        i for i, line in enumerate(lines) if "Traceback" in line or "ray::" in line
    )
    assert "\x1b" not in out.output

    # a row stored before the codes were stripped reads back plain too
    from sqlalchemy import update

    from service.store import Run

    with store.engine().begin() as conn:
        conn.execute(
            update(Run)
            .where(Run.id == run.id)
            .values(
                error='stage x failed:\n\x1b[36mray::t()\x1b[39m\n  File "f", line 1\nValueError: \x1b[31mboom\x1b[0m'
            )
        )
    with api.client() as c:
        shown = c.get(f"/runs/{run.id}").json()
    assert shown["cause"] == "ValueError: boom" and "\x1b" not in shown["error"]


def test_diverged_training_fails_at_once_without_retries(store: Store) -> None:
    ids = store.add_sweep([smoke(label="diverge", seed=3)], max_attempts=3)
    runs = drain(make(store), store, ids)
    run = runs[ids[0]]
    assert run.status == "failed" and run.attempts == 1
    assert "diverged at step 17" in (run.error or "")
    assert builds(store)["policy"] == 1
    assert store.results(ids)[ids[0]] == []


def test_cancel_stops_own_tasks_not_shared_ones(store: Store) -> None:
    # two runs share one policy (label and horizon are not in the policy key); it hangs
    ids = store.add_sweep([smoke(label="hang", horizon=1, seed=3), smoke(label="hang", horizon=3, seed=3)])
    d = make(store)
    wait_for(lambda: (d.step(), (store.markers / "hang-3.pid").exists())[1], 60, "the policy to start")
    cfg = ExperimentConfig.model_validate(store.runs(ids)[ids[0]].config)
    build = d.cache.in_flight[("policy", cfg.policy_key())]
    assert build.users == set(ids)

    assert store.queue.request_cancel(ids[0]) == "running"
    d.step()
    assert store.runs(ids)[ids[0]].status == "cancelled"
    assert ("policy", cfg.policy_key()) in d.cache.in_flight  # the other run still needs it
    assert not ray.wait([build.ref], timeout=1.0)[0]  # still running

    store.queue.request_cancel(ids[1])
    d.step()
    assert store.runs(ids)[ids[1]].status == "cancelled"
    assert d.cache.in_flight == {}
    with pytest.raises((ray.exceptions.TaskCancelledError, ray.exceptions.RayTaskError)):
        ray.get(build.ref, timeout=20)
    for _ in range(10):
        d.step()
    assert {r.status for r in store.runs(ids).values()} == {"cancelled"}
    assert store.results(ids) == {ids[0]: [], ids[1]: []}


def test_table1_trains_one_policy_per_policy_key(store: Store) -> None:
    request = json.loads(TABLE1.read_text())
    cells = expand(request["base"], request["grid"], max_runs=1000)
    assert len(cells) == 190
    policy_keys = {c.config.policy_key() for c in cells}
    assert len(policy_keys) == 70
    # the horizon never causes training: cells differing only by H share every key but the last
    by_policy = Counter(c.config.policy_key() for c in cells)
    # 40 hierarchical policies serve H = 1, 3, 5, 7 each; the 10 CQL, 10 BC and 10 IQL policies one run each
    assert Counter(by_policy.values()) == Counter({4: 40, 1: 30})

    # the stage cache's own dedup on all 190 runs at once, with instant stand-in stages
    ids = store.add_sweep([c.config.to_dict() for c in cells], name="table1")
    d = make(store, delay_s=0.0, max_runs=200)
    runs = drain(d, store, ids, timeout_s=180)
    assert {r.status for r in runs.values()} == {"succeeded"}
    got = builds(store)
    assert got["policy"] == 70
    assert got["dataset"] == 2
    assert got["goal_model"] == len({c.config.goal_model_key() for c in cells} - {None})
    assert got["evaluation"] == 190


def test_a_shrunken_cluster_gives_back_the_runs_it_cannot_run(store: Store) -> None:
    """When the capacity falls below the runs held (a node left the cluster), the newest runs
    with no finished stage go back to the queue at once, their attempts not counted, instead of
    waiting for CPUs that are gone; every run then finishes exactly once."""
    import dataclasses

    ids = store.add_sweep([smoke(label="shed", seed=s) for s in range(4)])
    d = make(store, delay_s=1.0, max_runs=4)
    d.step()
    assert sorted(d.live) == ids and all(not r.outputs for r in d.live.values())
    d.settings = dataclasses.replace(d.settings, max_runs=2)  # the cluster now fits two
    d.step()
    assert sorted(d.live) == ids[:2]
    runs = store.runs(ids)
    assert [runs[i].status for i in ids] == ["running", "running", "queued", "queued"]
    assert [runs[i].attempts for i in ids[2:]] == [0, 0]
    done = drain(d, store, ids)
    assert {r.status for r in done.values()} == {"succeeded"}
    assert all(len(v) == 1 for v in store.results(ids).values())
    assert [done[i].attempts for i in ids] == [1, 1, 1, 1]
