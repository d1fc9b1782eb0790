"""HiGoC with a terminal value (planner.terminal_value) through the real dispatcher on the
session's local Ray and a real SQLite store: its evaluation waits on the task critic, the
policy stage of the flat CQL run beside it, found by that stage's key (built once for both,
batched or alone, or reused from an earlier sweep), and no extra policy is trained."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session
from worker_fakes import BatchingFakePipeline
from workers_support import FAST, Store, drain, smoke

from higoc.config import ExperimentConfig
from service.store import MetricRow
from workers.dispatcher import Dispatcher, DispatcherSettings
from workers.stage_cache import plan_run

pytestmark = pytest.mark.usefixtures("ray_session")

TV = {"goal_period": 4, "horizon": 2, "planner": {"terminal_value": 1.0}}


def _fake(store: Store, **settings: object) -> Dispatcher:
    s = DispatcherSettings(**{**FAST.__dict__, **settings})  # type: ignore[arg-type]
    return Dispatcher(store.queue, store.artifacts, s, pipeline=BatchingFakePipeline(str(store.markers), 0.2))


def _built(store: Store, kind: str) -> Counter[str]:
    log = store.markers / "builds.log"
    return Counter(line.split()[1] for line in log.read_text().splitlines() if line.split()[0] == kind)


def _config(store: Store, run_id: int) -> ExperimentConfig:
    return ExperimentConfig.model_validate(store.runs([run_id])[run_id].config)


def test_the_plan_waits_on_the_cql_runs_policy_as_the_task_critic() -> None:
    cfg = ExperimentConfig.model_validate(smoke(**TV))
    plan = plan_run(cfg)
    cql = ExperimentConfig.model_validate(smoke(algo="cql"))
    assert [name for name, _ in plan.stages] == ["dataset", "goal_model", "policy", "task_critic", "evaluation"]
    assert dict(plan.stages)["task_critic"] == cql.policy_key()
    assert plan.kind("task_critic") == "policy" and plan.kind("policy") == "policy"
    assert plan.configs["task_critic"].to_dict() == cql.to_dict() | {"label": "task critic"}
    assert plan.inputs["evaluation"] == ("dataset", "goal_model", "policy", "task_critic")
    assert plan.names("policy", cql.policy_key()) == ["task_critic"]
    assert plan.names("policy", cfg.policy_key()) == ["policy"]
    plain = plan_run(ExperimentConfig.model_validate(smoke(goal_period=4, horizon=2)))
    assert "task_critic" not in dict(plain.stages) and not plain.configs and not plain.kinds


@pytest.mark.parametrize("batch_policies", [1, 5])
def test_one_sweep_builds_each_policy_once_and_the_evaluation_reads_the_cql_runs(
    store: Store, batch_policies: int
) -> None:
    grid = [smoke(algo="cql", seed=s) for s in (0, 1)] + [smoke(seed=s, **TV) for s in (0, 1)]
    ids = store.add_sweep(grid)
    runs = drain(_fake(store, batch_policies=batch_policies), store, ids)
    assert {r.status for r in runs.values()} == {"succeeded"}, [r.error for r in runs.values()]
    cfgs = {i: _config(store, i) for i in ids}
    # four policies in all, each built once: the CQL runs' are the HiGoC runs' task critics
    expected = {c.policy_key() for c in cfgs.values()}
    assert set(_built(store, "policy")) == expected and set(_built(store, "policy").values()) == {1}
    results = store.results(ids)
    for i, cfg in cfgs.items():
        if cfg.algo != "higoc":
            assert "task_critic" not in results[i][0].extra["stage_keys"]
            continue
        critic_key = cfg.task_critic_key()
        assert critic_key is not None and critic_key in expected
        assert results[i][0].extra["stage_keys"]["task_critic"] == critic_key
        info = store.queue.find_artifact("policy", critic_key)
        assert info is not None
        inputs = json.loads((store.markers / f"inputs-{cfg.evaluation_key()}.json").read_text())
        assert inputs["task_critic"] == info.path
        own = store.queue.find_artifact("policy", cfg.policy_key())
        assert own is not None and inputs["policy"] == own.path != info.path


def test_a_later_sweep_reuses_the_task_critic_an_earlier_one_built(store: Store) -> None:
    first = store.add_sweep([smoke(algo="cql", seed=0)], name="cql")
    assert {r.status for r in drain(_fake(store), store, first).values()} == {"succeeded"}
    cql_key = _config(store, first[0]).policy_key()
    (later,) = store.add_sweep([smoke(seed=0, **TV)], name="higoc+v_t")
    runs = drain(_fake(store), store, [later])
    assert runs[later].status == "succeeded", runs[later].error
    assert _built(store, "policy")[cql_key] == 1  # the earlier sweep's build, not a second one
    assert sum(_built(store, "policy").values()) == 2  # and HiGoC's own
    (result,) = store.results([later])[later]
    assert "task_critic" in result.extra["reused"] and result.extra["stage_keys"]["task_critic"] == cql_key


def test_real_science_evaluates_higoc_with_the_cql_runs_critic(store: Store) -> None:
    """The real pipeline: a CQL run and a HiGoC+V_T run of one seed; two policies trained, the
    HiGoC evaluation plans with the CQL run's critic and reports planner/terminal_value."""
    tiny: dict[str, Any] = {
        "task": "pointmaze-umaze",
        "preset": "smoke",
        "policy": {"steps": 12, "metrics_every": 5},
        "goal_model_train": {"steps": 12},
        "evaluation": {"episodes": 1},
    }
    ids = store.add_sweep([tiny | {"algo": "cql"}, tiny | TV], max_attempts=1)
    s = DispatcherSettings(lease_s=30.0, poll_s=0.2, reclaim_every_s=1.0, retry_base_s=0.5)
    d = Dispatcher(store.queue, store.artifacts, s)
    runs = drain(d, store, ids, timeout_s=300)
    assert {r.status for r in runs.values()} == {"succeeded"}, [r.error for r in runs.values()]
    assert d.cache.builds_submitted["policy"] == 2
    higoc_id = next(i for i in ids if _config(store, i).algo == "higoc")
    cfg = _config(store, higoc_id)
    (result,) = store.results([higoc_id])[higoc_id]
    assert (
        result.extra["stage_keys"]["task_critic"]
        == ExperimentConfig.model_validate(tiny | {"algo": "cql"}).policy_key()
    )
    assert Path(str(store.queue.find_artifact("policy", cfg.task_critic_key() or "").path)).is_file()
    with Session(store.engine()) as session:
        names = set(session.scalars(select(MetricRow.name).where(MetricRow.run_id == higoc_id)))
    assert "planner/terminal_value" in names
