"""Goal-conditioned behaviour cloning commanded by the task's goal (issue 36, item 3: the check
that imitation fails on AntMaze's undirected data, as D4RL's and the IQL paper's GCBC baselines
show it). A maze's observation holds the goal it commands (higoc.envs.base.TaskInfo.goal_dims:
the maze's desired goal); in undirected data that goal is the task's, the same in every step,
and says nothing about where the trajectory goes. GCBC trains behaviour cloning on the data with
those dimensions relabelled in hindsight: each sampled step's goal is the position of a state
later in its own trajectory, uniform over the steps left (the future-state relabelling of
goal-conditioned imitation, Ghosh et al. 2019; Emmons et al. 2021), and at evaluation it acts on
the observation as the env gives it, the task's goal in those dimensions. Its network and loss
are BC's (higoc.algos.bc); what differs is the data it sees and the goal dimensions'
normalisation (the position's statistics: the recorded goal is constant in the data).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from higoc.algos.nets import Normalizer


def position_dims(distance_weights: Sequence[float]) -> tuple[int, ...]:
    """The dimensions of a state's position: those the task's distance weighs (x, y in a maze)."""
    return tuple(i for i, w in enumerate(distance_weights) if w != 0.0)


class HindsightGoalSampler:
    """(s_t with its goal dimensions set to the position of s_{t+h}, a_t), h uniform in 1..the
    steps left in s_t's trajectory (s_{t+h} = next_observations[t+h-1], at most the trajectory's
    last next state). Never another trajectory's state."""

    def __init__(
        self,
        observations: np.ndarray,
        next_observations: np.ndarray,
        actions: np.ndarray,
        episode_starts: np.ndarray,
        goal_dims: Sequence[int],
        position: Sequence[int],
    ) -> None:
        if len(goal_dims) != len(position) or not goal_dims:
            raise ValueError(f"goal_dims {tuple(goal_dims)} and position dims {tuple(position)}: one goal per position")
        self.obs = np.asarray(observations, dtype=np.float32)
        self.next_obs = np.asarray(next_observations, dtype=np.float32)
        self.actions = np.asarray(actions, dtype=np.float32)
        starts = np.asarray(episode_starts, dtype=np.int64)
        self.episode_end = np.repeat(starts[1:] - 1, np.diff(starts))  # each step's episode's last index
        self.goal_dims = np.asarray(goal_dims, dtype=np.int64)
        self.position = np.asarray(position, dtype=np.int64)

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        t = rng.integers(0, len(self.obs), size=batch_size)
        left = self.episode_end[t] - t + 1  # next states s_{t+1} .. s_{end+1}
        j = t + np.minimum((rng.random(batch_size) * left).astype(np.int64), left - 1)
        obs = self.obs[t].copy()
        obs[:, self.goal_dims] = self.next_obs[j][:, self.position]
        return obs, self.actions[t]


def goal_normalizer(normalizer: Normalizer, goal_dims: Sequence[int], position: Sequence[int]) -> Normalizer:
    """The dataset's normaliser with the goal dimensions given the position's statistics: the
    goal recorded in undirected data is the task's, constant, and its own statistics (std at the
    1e-2 floor) would blow a relabelled goal metres away up a hundredfold."""
    mean, std = normalizer.mean.clone(), normalizer.std.clone()
    g, p = torch.as_tensor(list(goal_dims)), torch.as_tensor(list(position))
    mean[g], std[g] = mean[p], std[p]
    return Normalizer(int(mean.shape[0]), mean.numpy(), std.numpy())
