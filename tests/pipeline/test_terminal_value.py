"""HiGoC with a terminal value (planner.terminal_value) through `higoc run`'s chain (run_local):
its evaluation reads the flat CQL run's policy artifact as its task critic, built once by that
run and reused by key, and trains nothing HiGoC did not train already."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from higoc import pipeline
from higoc.artifacts import ArtifactError, local_artifact_path
from higoc.config import ExperimentConfig

TASK = "pointmaze-umaze"


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _cfg(**kw: Any) -> ExperimentConfig:
    base: dict[str, Any] = {
        "task": TASK,
        "preset": "smoke",
        "seed": 0,
        "evaluation": {"episodes": 1},
        "policy": {"steps": 12, "metrics_every": 5},
        "goal_model_train": {"steps": 12},
    }
    base.update(kw)
    return ExperimentConfig.model_validate(base)


def _metrics(workdir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def test_the_terminal_value_reads_the_cql_runs_policy_and_trains_nothing_new(tmp_path: Path) -> None:
    cql, higoc = _cfg(algo="cql"), _cfg(goal_period=4, horizon=2)
    with_tv = _cfg(goal_period=4, horizon=2, planner={"terminal_value": 1.0})
    flat = pipeline.run_local(cql, tmp_path, progress=False)
    assert flat["built"] == ["dataset", "policy", "evaluation"]
    plain = pipeline.run_local(higoc, tmp_path, progress=False)
    assert plain["built"] == ["goal_model", "policy", "evaluation"]
    critic_path = local_artifact_path(tmp_path, "policy", cql.policy_key())
    critic_stamp = critic_path.stat().st_mtime_ns
    policy_stamp = local_artifact_path(tmp_path, "policy", higoc.policy_key()).stat().st_mtime_ns

    out = pipeline.run_local(with_tv, tmp_path, progress=False)
    # HiGoC's policy and goal model and the CQL run's policy (its task critic) are reused as they are
    assert out["built"] == ["evaluation"]
    assert out["stage_keys"]["task_critic"] == cql.policy_key()
    assert {k: out["stage_keys"][k] for k in ("dataset", "goal_model", "policy")} == {
        k: plain["stage_keys"][k] for k in ("dataset", "goal_model", "policy")
    }
    assert out["stage_keys"]["evaluation"] != plain["stage_keys"]["evaluation"]
    assert critic_path.stat().st_mtime_ns == critic_stamp
    assert local_artifact_path(tmp_path, "policy", higoc.policy_key()).stat().st_mtime_ns == policy_stamp
    # the evaluation planned with the terminal term and reports its mean V_task(g_H)
    evaluation = [m for m in _metrics(tmp_path) if m["stage"] == "evaluation"]
    reported = [m["value"] for m in evaluation if m["name"] == "planner/terminal_value"]
    assert len(reported) == 1 and reported[0] == reported[0]  # one, finite (not NaN)
    assert sum(m["name"] == "planner/plans" for m in evaluation) == 2  # the plain HiGoC evaluation, and this one
    # the agent's task critic is the CQL run's networks
    agent = pipeline.load_agent(
        with_tv,
        local_artifact_path(tmp_path, "goal_model", with_tv.goal_model_key() or ""),
        local_artifact_path(tmp_path, "policy", with_tv.policy_key()),
        task_critic_path=critic_path,
    )
    assert agent.planner.terminal is not None and agent.planner.terminal.weight == 1.0  # type: ignore[attr-defined]
    assert agent.planner.kernel is None  # type: ignore[attr-defined]


def test_a_missing_task_critic_is_built_under_the_cql_runs_key(tmp_path: Path) -> None:
    with_tv = _cfg(goal_period=4, horizon=2, planner={"terminal_value": 0.5})
    out = pipeline.run_local(with_tv, tmp_path, progress=False)
    assert out["built"] == ["dataset", "goal_model", "policy", "task_critic", "evaluation"]
    cql = _cfg(algo="cql")
    assert local_artifact_path(tmp_path, "policy", cql.policy_key()).is_file()
    # and the CQL run finds it there: it trains nothing either
    assert pipeline.run_local(cql, tmp_path, progress=False)["built"] == ["evaluation"]


def test_the_evaluation_refuses_a_task_critic_that_is_not_the_cql_runs_policy(tmp_path: Path) -> None:
    with_tv = _cfg(goal_period=4, horizon=2, planner={"terminal_value": 1.0})
    pipeline.run_local(_cfg(goal_period=4, horizon=2), tmp_path, progress=False)
    gm = local_artifact_path(tmp_path, "goal_model", with_tv.goal_model_key() or "")
    pol = local_artifact_path(tmp_path, "policy", with_tv.policy_key())
    with pytest.raises(ArtifactError, match="is not the task critic's"):
        pipeline.load_agent(with_tv, gm, pol, task_critic_path=pol)  # HiGoC's own policy
    with pytest.raises(ValueError, match="task_critic_path"):
        pipeline.load_agent(with_tv, gm, pol)
