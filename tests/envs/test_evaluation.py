"""The evaluation protocol and the normalized score of paper 5.A.4."""

from __future__ import annotations

import math

import numpy as np
import pytest

from higoc.envs.behaviour import make_behaviour
from higoc.envs.evaluation import episode_seed, evaluate, normalized_score
from higoc.envs.tasks import make_task


def test_normalized_score_formula() -> None:
    assert normalized_score(10.0, 10.0, 50.0) == 0.0
    assert normalized_score(50.0, 10.0, 50.0) == 100.0
    assert normalized_score(30.0, 10.0, 50.0) == pytest.approx(50.0)
    assert normalized_score(0.0, 10.0, 50.0) == pytest.approx(-25.0)
    # negative returns (mazes: minus the time to the goal)
    assert normalized_score(-200.0, -300.0, -100.0) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="expert_return"):
        normalized_score(1.0, 2.0, 2.0)


class _Still:
    def reset(self, obs: np.ndarray) -> None:
        self.resets = getattr(self, "resets", 0) + 1

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros(2, dtype=np.float32)


def test_evaluate_counts_and_seeds() -> None:
    agent = _Still()
    res = evaluate(agent, "pointmaze-umaze", episodes=3, seed=2, random_return=-300.0, expert_return=-100.0)
    assert agent.resets == 3
    assert res.episodes == 3 and len(res.returns) == 3 and res.env_steps == sum(res.lengths)
    assert res.returns == [-300.0] * 3  # never moves, never reaches the goal
    assert res.success_rate == 0.0 and res.collision_rate == 0.0
    assert res.normalized_score == pytest.approx(0.0)
    assert episode_seed(2, 1) == 2001
    d = res.to_dict()
    assert d["mean_return"] == -300.0 and set(res.metrics()) >= {"eval/normalized_score"}


def test_evaluate_is_reproducible_and_scores_the_expert_near_100() -> None:
    task = make_task("pointmaze-umaze")
    try:
        runs = [evaluate(make_behaviour(task, "medium", 4), task, 4, 1, -300.0, -120.0) for _ in range(2)]
        expert = evaluate(make_behaviour(task, "expert", 4), task, 4, 1, -300.0, -120.0)
    finally:
        task.close()
    assert runs[0].returns == runs[1].returns
    assert expert.success_rate == 1.0
    assert 90.0 < expert.normalized_score < 110.0
    assert not math.isnan(runs[0].normalized_score)


class _FullLock:
    """Speeds up at full steering lock: off the road sideways, hitting no vehicle."""

    def reset(self, obs: np.ndarray) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array([0.5, 1.0], dtype=np.float32)


def test_leaving_the_road_is_a_collision_and_counted_apart_as_off_road() -> None:
    res = evaluate(_FullLock(), "roundabout", episodes=2, seed=0, random_return=0.0, expert_return=1.0)
    assert res.crashes == [True, True] and res.off_roads == [True, True]
    assert res.collision_rate == 1.0 and res.off_road_rate == 1.0
    still = evaluate(_Still(), "pointmaze-umaze", episodes=2, seed=0, random_return=-300.0, expert_return=-100.0)
    assert still.off_roads == [False, False] and still.off_road_rate == 0.0
    assert {"off_roads", "off_road_rate"} <= set(res.to_dict())
