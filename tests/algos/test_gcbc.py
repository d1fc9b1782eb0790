"""GCBC's data (higoc.algos.gcbc): each sampled step's goal is the position of a later state of
its own trajectory, uniform over the steps left; the goal's normalisation is the position's;
and the config refuses it on a task whose observation holds no goal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from higoc import pipeline
from higoc.algos.gcbc import HindsightGoalSampler, goal_normalizer, position_dims
from higoc.algos.nets import Normalizer
from higoc.config import ExperimentConfig
from higoc.envs.tasks import task_info


def two_episodes() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """pointmaze's layout (x, y, vx, vy, gx, gy): episode 0 of 4 steps at x = 0..4, episode 1
    of 3 steps at x = 100..103; y = 10 x; the recorded goal (9, 9) everywhere."""
    xs = [np.arange(5.0), 100.0 + np.arange(4.0)]
    obs, nxt = [], []
    for x in xs:
        states = np.stack([x, 10 * x, np.zeros_like(x), np.zeros_like(x), np.full_like(x, 9), np.full_like(x, 9)], 1)
        obs.append(states[:-1])
        nxt.append(states[1:])
    o, n = np.concatenate(obs).astype(np.float32), np.concatenate(nxt).astype(np.float32)
    actions = np.arange(len(o) * 2, dtype=np.float32).reshape(-1, 2)
    return o, n, actions, np.array([0, 4, 7])


def test_the_goal_is_a_later_position_of_the_same_trajectory_uniform_over_the_steps_left() -> None:
    o, n, a, starts = two_episodes()
    sampler = HindsightGoalSampler(o, n, a, starts, (4, 5), (0, 1))
    obs, act = sampler.sample(20_000, np.random.default_rng(0))
    t = (act[:, 0] / 2).astype(int)  # each row's step, from its action
    np.testing.assert_array_equal(obs[:, :4], o[t, :4])  # the state itself untouched
    gx, gy = obs[:, 4], obs[:, 5]
    np.testing.assert_array_equal(gy, 10 * gx)  # a real state's position, x and y together
    offset = gx - o[t, 0]  # h, in steps: x grows by 1 a step
    episode = (t >= 4).astype(int)
    last = np.where(episode == 0, 4.0, 103.0)
    assert (offset >= 1).all() and (gx <= last).all()  # later, never past its own end
    # uniform over 1..steps left: step 0 of episode 0 has 4 futures, each about a quarter
    first = t == 0
    counts = np.bincount(offset[first].astype(int), minlength=5)[1:]
    assert counts.sum() > 2_000 and np.all(np.abs(counts / counts.sum() - 0.25) < 0.03), counts
    # the last step of an episode: its own next state only
    assert np.all(offset[t == 6] == 1.0) and np.all(offset[t == 3] == 1.0)


def test_the_goal_dimensions_take_the_positions_statistics() -> None:
    base = Normalizer(6, np.array([1, 2, 0, 0, 9, 9], np.float32), np.array([3, 4, 1, 1, 0, 0], np.float32))
    norm = goal_normalizer(base, (4, 5), (0, 1))
    assert norm.mean.tolist() == [1, 2, 0, 0, 1, 2] and norm.std.tolist() == [3, 4, 1, 1, 3, 4]
    assert base.std[4].item() == pytest.approx(1e-2)  # the original keeps its own (the 1e-2 floor)
    x = torch.tensor([[4.0, 6.0, 0, 0, 4.0, 6.0]])
    assert norm(x)[0, 4:].tolist() == norm(x)[0, :2].tolist() == [1.0, 1.0]


def test_the_mazes_say_where_their_goal_is() -> None:
    for task, dims in [("pointmaze-umaze", (4, 5)), ("antmaze-medium", (29, 30))]:
        info = task_info(task)
        assert info.goal_dims == dims and position_dims(info.distance_weights) == (0, 1)
    assert task_info("roundabout").goal_dims == ()


def test_a_task_without_a_goal_is_refused_naming_the_field() -> None:
    with pytest.raises(ValidationError, match="algo: gcbc is commanded by the goal a maze's observation holds"):
        ExperimentConfig(task="roundabout", preset="smoke", algo="gcbc")
    cfg = ExperimentConfig(task="pointmaze-umaze", preset="smoke", algo="gcbc")
    assert cfg.policy_key() != ExperimentConfig(task="pointmaze-umaze", preset="smoke", algo="bc").policy_key()


def test_a_trained_policy_keeps_the_goal_normalisation(tmp_path: Path) -> None:
    cfg = ExperimentConfig.model_validate(
        {
            "task": "pointmaze-umaze",
            "preset": "smoke",
            "algo": "gcbc",
            "data": {"behaviour": "diverse", "episodes": 2},
            "policy": {"steps": 4, "metrics_every": 2},
            "evaluation": {"episodes": 1},
        }
    )
    data = tmp_path / "d.npz"
    pipeline.build_dataset(cfg, data)
    pol = tmp_path / "p.pt"
    pipeline.build_policy(cfg, data, None, pol)
    bc = pipeline.load_policy(pol).bc
    assert bc is not None
    assert bc.normalizer.mean[4:].tolist() == bc.normalizer.mean[:2].tolist()
    assert bc.normalizer.std[4:].tolist() == bc.normalizer.std[:2].tolist() and bc.normalizer.std[4] > 0.1
    result = pipeline.run_evaluation(cfg, data, None, pol)
    assert result["episodes"] == 1 and np.isfinite(result["normalized_score"])
