"""Policy stages trained in batches (DispatcherSettings.batch_policies, StageCache.acquire_batch)
on the session's real local Ray (2 CPUs) and a real SQLite store: the seeds of a cell go to
one Ray task with a return per member, each member's artifact, key, curve and result as if
built alone; a member that fails fails alone; a batch is cancelled only when no run waits on
any of its members; and with the real science a batch writes stacked policies."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
import ray
import torch
from sqlalchemy import select
from sqlalchemy.orm import Session
from worker_fakes import BatchingFakePipeline
from workers_support import FAST, Store, drain, smoke, wait_for

from higoc import kernels
from higoc.config import PRESETS, ExperimentConfig
from higoc.kernels.onednn import FastEnsembleCritic
from service.store import MetricRow
from workers.dispatcher import Dispatcher, DispatcherSettings

pytestmark = pytest.mark.usefixtures("ray_session")


def log_lines(store: Store) -> list[list[str]]:
    log = store.markers / "builds.log"
    return [line.split() for line in log.read_text().splitlines()] if log.exists() else []


def make(store: Store, delay_s: float = 0.2, **settings: object) -> Dispatcher:
    s = DispatcherSettings(**{**FAST.__dict__, **settings})  # type: ignore[arg-type]
    return Dispatcher(store.queue, store.artifacts, s, pipeline=BatchingFakePipeline(str(store.markers), delay_s))


def test_a_cells_seeds_train_in_batches_and_runs_finish_as_alone(store: Store) -> None:
    # 4 seeds x 2 horizons: 4 policy keys of one batch key, each shared by two runs
    grid = [smoke(algo="cql", seed=s, horizon=h) for s in range(4) for h in (1, 3)]
    grid = [{k: v for k, v in g.items() if k != "horizon"} | {"label": f"h{g['horizon']}"} for g in grid]
    ids = store.add_sweep(grid)
    d = make(store)
    assert d.batching and d.capacity() == 2 * 5  # a full batch for each of the 2 CPUs
    runs = drain(d, store, ids)
    assert {r.status for r in runs.values()} == {"succeeded"}
    lines = log_lines(store)
    kinds = Counter(line[0] for line in lines)
    assert kinds["policy"] == 4  # one build per policy key
    # two CPUs: the 4 members go as two batches of two, not one batch of 4 on one CPU
    assert sorted(int(line[1]) for line in lines if line[0] == "policy-batch") == [2, 2]
    results = store.results(ids)
    for i in ids:
        cfg = ExperimentConfig.model_validate(runs[i].config)
        (res,) = results[i]
        assert res.normalized_score == 10.0 * cfg.seed  # the stand-in's score of that seed
        policy = store.queue.find_artifact("policy", cfg.policy_key())
        assert policy is not None and Path(policy.path).exists()
        assert Path(policy.path).with_name(Path(policy.path).name + ".metrics.json").exists()
        assert res.extra["stage_keys"]["policy"] == cfg.policy_key()


def test_a_member_that_diverges_fails_alone_and_at_once(store: Store) -> None:
    grid = [smoke(algo="cql", seed=s, label="diverge" if s == 1 else "ok") for s in range(3)]
    # the label is not in the policy key or the batch key: one batch of three, split for 2 CPUs
    ids = store.add_sweep(grid, max_attempts=3)
    runs = drain(make(store, batch_policies=5), store, ids)
    by_seed = {ExperimentConfig.model_validate(r.config).seed: r for r in runs.values()}
    assert by_seed[1].status == "failed" and by_seed[1].attempts == 1
    assert "diverged at step 17" in (by_seed[1].error or "")
    assert by_seed[0].status == by_seed[2].status == "succeeded"
    assert any(line[0] == "policy-batch" for line in log_lines(store))


def test_one_policy_per_task_when_batching_is_off(store: Store) -> None:
    ids = store.add_sweep([smoke(algo="cql", seed=s) for s in range(3)])
    d = make(store, batch_policies=1)
    assert not d.batching
    runs = drain(d, store, ids)
    assert {r.status for r in runs.values()} == {"succeeded"}
    assert not any(line[0] == "policy-batch" for line in log_lines(store))


def test_a_batch_is_cancelled_only_when_no_run_waits_on_it(store: Store) -> None:
    ids = store.add_sweep([smoke(algo="cql", seed=s, label="hang") for s in range(4)])
    d = make(store)
    wait_for(lambda: (d.step(), (store.markers / "hang-0.pid").exists())[1], 60, "a batch to start")
    by_seed = {ExperimentConfig.model_validate(store.runs(ids)[i].config).seed: i for i in ids}
    key0 = ExperimentConfig.model_validate(store.runs(ids)[by_seed[0]].config).policy_key()
    build = d.cache.in_flight[("policy", key0)]
    assert build.batch is not None and len(build.batch) == 2
    other = next(b for b in build.batch if b is not build)
    (other_run,) = other.users
    (own_run,) = build.users
    store.queue.request_cancel(own_run)
    d.step()
    assert store.runs(ids)[own_run].status == "cancelled"
    assert ("policy", key0) in d.cache.in_flight  # its batch goes on for the other member's run
    assert not ray.wait([build.ref], timeout=1.0)[0]
    store.queue.request_cancel(other_run)
    d.step()
    assert ("policy", key0) not in d.cache.in_flight and ("policy", other.key) not in d.cache.in_flight
    with pytest.raises((ray.exceptions.TaskCancelledError, ray.exceptions.RayTaskError)):
        ray.get(build.ref, timeout=20)
    for i in set(ids) - {own_run, other_run}:
        store.queue.request_cancel(i)
    for _ in range(10):
        d.step()
    assert {r.status for r in store.runs(ids).values()} == {"cancelled"}


def test_real_science_trains_a_batch_of_stacked_policies(store: Store) -> None:
    """The real pipeline: 3 CQL seeds on 2 CPUs go as a batch of two and one alone; the batch's
    checkpoints say their critic was the stacked one, the lone one's says pytorch."""
    ids = store.add_sweep([smoke(algo="cql", seed=s) for s in range(3)])
    s = DispatcherSettings(lease_s=30.0, poll_s=0.2, reclaim_every_s=1.0, retry_base_s=0.5)
    runs = drain(Dispatcher(store.queue, store.artifacts, s), store, ids, timeout_s=240)
    assert {r.status for r in runs.values()} == {"succeeded"}, [r.error for r in runs.values()]
    paths = []
    for i in ids:
        cfg = ExperimentConfig.model_validate(runs[i].config)
        info = store.queue.find_artifact("policy", cfg.policy_key())
        assert info is not None
        paths.append(info.path)
    critic_paths = sorted(torch.load(p, weights_only=True)["critic_path"] for p in paths)
    hidden = PRESETS[("smoke", "driving")]["policy"]["hidden_dim"]
    alone = kernels.critic_path("float32", FastEnsembleCritic(4, 2, hidden, 1), 2)
    assert critic_paths == sorted([alone, kernels.stacked_critic_path(hidden), kernels.stacked_critic_path(hidden)])


def test_goal_models_swept_with_a_learning_curve_train_in_batches_sharing_seeds(
    store: Store, caplog: pytest.LogCaptureFixture
) -> None:
    """Issue 33: goal_model [cvae, vae] x seed [0, 1] with a learning curve (policy.eval_every
    250 of 500 steps there, 20 of 40 here) on the roundabout, the standard preset cut to a tiny
    budget, through the real pipeline. Its four
    policies are one batch key; cut in two for the 2 CPUs in claim order (seed first), each
    batch holds a CVAE and a VAE member of one seed, which was refused ("members of one batch
    must have distinct seeds"). Every run succeeds, each policy stacked, with its own artifact,
    stage key and learning curve."""
    tiny = {
        "task": "roundabout",
        "preset": "standard",
        "algo": "higoc",
        "data": {"episodes": 4, "reference_episodes": 2},
        "goal_model_train": {"steps": 20, "hidden_dim": 32, "batch_size": 64},
        "policy": {
            "steps": 40,
            "eval_every": 20,
            "eval_episodes": 1,
            "hidden_dim": 16,
            "batch_size": 16,
            "n_action_samples": 2,
            "metrics_every": 20,
        },
        "planner": {"population": 8, "elites": 2, "iterations": 1},
        "evaluation": {"episodes": 1},
    }
    grid = [tiny | {"seed": s, "goal_model": g} for s in (0, 1) for g in ("cvae", "vae")]
    cfgs = [ExperimentConfig.model_validate(c) for c in grid]
    assert len({c.policy_batch_key() for c in cfgs}) == 1 and len({c.policy_key() for c in cfgs}) == 4
    ids = store.add_sweep(grid, max_attempts=1)
    s = DispatcherSettings(lease_s=30.0, poll_s=0.2, reclaim_every_s=1.0, retry_base_s=0.5)
    with caplog.at_level("INFO", logger="higoc.stages"):
        runs = drain(Dispatcher(store.queue, store.artifacts, s), store, ids, timeout_s=240)
    assert {r.status for r in runs.values()} == {"succeeded"}, [r.error for r in runs.values()]
    seed_of = {i: ExperimentConfig.model_validate(runs[i].config).seed for i in ids}
    batches = [
        [int(r) for r in m.split(" for runs ")[1].split(",")]
        for m in caplog.messages
        if m.startswith("build policy x") and " for runs " in m
    ]
    assert batches and any(len({seed_of[r] for r in b}) < len(b) for b in batches), batches
    results = store.results(ids)
    for i in ids:
        cfg = ExperimentConfig.model_validate(runs[i].config)
        policy = store.queue.find_artifact("policy", cfg.policy_key())
        assert policy is not None
        ckpt = torch.load(policy.path, weights_only=True)
        assert ckpt["critic_path"] == kernels.stacked_critic_path(16) and ckpt["policy_key"] == cfg.policy_key()
        (res,) = results[i]
        assert res.extra["stage_keys"] == cfg.stage_keys()
        with Session(store.engine()) as session:
            steps = session.scalars(
                select(MetricRow.step)
                .where(MetricRow.run_id == i, MetricRow.name == "curve/normalized_score")
                .order_by(MetricRow.step)
            ).all()
        assert list(steps) == [20, 40]  # its own curve, evaluated through its own goal model


def test_runs_claimed_one_at_a_time_while_the_cpus_are_busy_still_train_as_one_batch(store: Store) -> None:
    """A cell's seeds freed one by one (the evaluations of the cell before finishing one at a
    time) wait for each other while every CPU is busy, and start as one batch once they fill
    it; a batch they cannot fill starts when a CPU is free."""
    # two hanging BC policies hold the session's 2 CPUs (a batch of two, split over them)
    hang = store.add_sweep([smoke(algo="bc", seed=s, label="hang") for s in range(2)], name="busy")
    d = make(store, batch_policies=3, max_runs=7)
    wait_for(lambda: (d.step(), all((store.markers / f"hang-{s}.pid").exists() for s in range(2)))[1], 60, "both CPUs")
    ids: list[int] = []
    for seed in range(3):  # CQL's seeds of one cell, queued one at a time
        ids += store.add_sweep([smoke(algo="cql", seed=seed)], name=f"cql-{seed}")
        wait_for(lambda n=len(ids): (d.step(), len(d.live) == 2 + n)[1], 30, f"seed {seed} claimed")
        keys = [ExperimentConfig.model_validate(store.runs([i])[i].config).policy_key() for i in ids]
        if seed < 2:  # waiting: no task of its own yet, the CPUs being busy
            assert sorted(r.id for r in d.waiting) == ids
            assert not any(("policy", k) in d.cache.in_flight for k in keys)
    assert d.waiting == []  # the third filled the batch: the cell's three as one task
    (batch,) = {id(d.cache.in_flight[("policy", k)].batch) for k in keys}
    assert len(d.cache.in_flight[("policy", keys[0])].members()) == 3
    # two more seeds cannot fill a batch: they wait until a CPU is free, then start
    more = store.add_sweep([smoke(algo="cql", seed=s) for s in (3, 4)], name="cql-rest")
    wait_for(lambda: (d.step(), len(d.waiting) == 2)[1], 30, "the two to wait")
    for i in hang:
        store.queue.request_cancel(i)
    runs = drain(d, store, ids + more)
    assert {r.status for r in runs.values()} == {"succeeded"}
    # the cell's three ran as one task; the two after it as one on the CPU the three left free
    assert [int(line[1]) for line in log_lines(store) if line[0] == "policy-batch"] == [3, 2]
    assert Counter(line[0] for line in log_lines(store))["policy"] == 2 + 3 + 2
