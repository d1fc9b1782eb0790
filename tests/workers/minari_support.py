"""Minari datasets made here, never downloaded: episodes of gymnasium-robotics' real PointMaze
recorded step by step and written with minari.create_dataset_from_buffers (imported by name by
the Minari tests: tests/data/test_minari.py and tests/workers/test_minari_runs.py)."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from higoc.config.minari_root import ROOT_ENV


@dataclass(frozen=True)
class Episode:
    """How one recorded episode ends: ``steps`` at most; "run" ends at the goal (a termination)
    or at ``steps`` with a truncation, "cut" stops at ``steps`` with neither flag set."""

    steps: int
    end: str = "run"


@dataclass
class Recorded:
    """What was written, as the env gave it: per episode, the dict observations (T + 1 rows),
    actions, rewards, terminations and truncations."""

    path: Path
    observations: list[dict[str, np.ndarray]]
    actions: list[np.ndarray]
    rewards: list[np.ndarray]
    terminations: list[np.ndarray]
    truncations: list[np.ndarray]


def record_pointmaze(
    dataset_id: str,
    root: Path,
    episodes: list[Episode],
    env_id: str = "PointMaze_UMaze-v3",
    ref_scores: tuple[float, float] | None = None,
    seed: int = 0,
) -> Recorded:
    """Record ``episodes`` on the real ``env_id`` (continuing_task False: the env terminates at
    its goal; its own sparse reward, 1 there and 0 elsewhere) and write them as Minari dataset
    ``dataset_id`` under ``root``. On PointMaze_UMaze-v3 the pointmaze-umaze task's start and goal
    cells and its scripted expert (higoc.envs.behaviour) act; elsewhere uniform random actions."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    from higoc.envs.behaviour import make_behaviour
    from higoc.envs.mazes import MazeTask

    task = MazeTask("pointmaze-umaze")
    if env_id == "PointMaze_UMaze-v3":
        env, options = task.env, dict(task._options)
        agent: Any = make_behaviour(task, "expert", seed)
    else:
        env = gym.make(env_id, continuing_task=False, reset_target=False).unwrapped
        options, agent = None, None
    rng = np.random.default_rng(seed)
    out = Recorded(root / dataset_id, [], [], [], [], [])
    buffers = []
    try:
        for i, ep in enumerate(episodes):
            obs, info = env.reset(seed=seed * 1000 + i, options=options)
            if agent is not None:
                agent.reset(task._flat(obs))
            seen, acts, rews, terms, truncs = [obs], [], [], [], []
            success = [bool(info.get("success", False))]
            for t in range(ep.steps):
                if agent is not None:
                    a = np.clip(np.asarray(agent.act(task._flat(obs)), dtype=np.float32), -1.0, 1.0)
                else:
                    a = rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
                obs, r, terminated, _, info = env.step(a)
                last = t == ep.steps - 1
                seen.append(obs)
                acts.append(a)
                rews.append(float(r))
                terms.append(bool(terminated))
                truncs.append(bool(last and not terminated and ep.end == "run"))
                success.append(bool(info["success"]))
                if terminated:
                    break
            obs_d = {k: np.stack([o[k] for o in seen]) for k in seen[0]}
            fields = (np.stack(acts), np.asarray(rews), np.asarray(terms), np.asarray(truncs))
            buffers.append(
                EpisodeBuffer(
                    observations=obs_d,
                    actions=fields[0],
                    rewards=fields[1],
                    terminations=fields[2],
                    truncations=fields[3],
                    infos={"success": np.asarray(success)},
                )
            )
            out.observations.append(obs_d)
            out.actions.append(fields[0])
            out.rewards.append(fields[1])
            out.terminations.append(fields[2])
            out.truncations.append(fields[3])
    finally:
        task.close()
        env.close()
    before = os.environ.get(ROOT_ENV)
    os.environ[ROOT_ENV] = str(root)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=gym.spec(env_id),
                algorithm_name="scripted waypoint expert" if agent is not None else "uniform random",
                author="higoc tests",
                ref_min_score=None if ref_scores is None else ref_scores[0],
                ref_max_score=None if ref_scores is None else ref_scores[1],
            )
    finally:
        if before is None:
            os.environ.pop(ROOT_ENV, None)
        else:
            os.environ[ROOT_ENV] = before
    return out
