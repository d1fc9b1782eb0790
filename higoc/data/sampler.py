"""Goal-conditioned relabelling of an offline dataset (paper 4.B.1-4.B.2, Alg. 1).

The low-level learners (goal-conditioned CQL, IRIS's goal-conditioned BC, the goal models)
draw their batches here; the sampler knows the dataset's trajectories, the task's distance
and the goal period, and nothing about networks (the goal model enters as a hook).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from higoc.data.datasets import Dataset
from higoc.envs.tasks import weighted_distance

PerturbFn = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]
"""perturb(goals (B, obs_dim), contexts (B, obs_dim), rng) -> perturbed goals (B, obs_dim)."""


def tdm_reward(distance: np.ndarray, segment_ends: np.ndarray, crash_charge: np.ndarray) -> np.ndarray:
    """r_TDM(s_tau, g_t, tau) = -delta(tau = t) d(s_tau, g_t), the TDM reward of paper 4.A.

    ``distance`` is d(s_{t+1}, g) (B,), ``segment_ends`` 1 where the segment ends at this step
    (k == 1, or the episode terminated: delta(tau = t)), ``crash_charge`` the fixed charge of a
    transition that ends its episode in a crash (crash_penalty, else 0). -> (B,) float32, <= 0.
    """
    return np.where(segment_ends > 0, -(distance + crash_charge), 0.0).astype(np.float32)


def relabelled_reward(env_rewards: np.ndarray, tdm_rewards: np.ndarray, beta: float) -> np.ndarray:
    """r_g = r_env + beta * r_TDM, the relabelled reward of paper eq. (5). -> (B,) float32."""
    return (env_rewards + beta * tdm_rewards).astype(np.float32)


def scaled_reward(env_rewards: np.ndarray, scale: float, shift: float) -> np.ndarray:
    """scale * r_env + shift (PolicySettings.reward_scale / reward_shift; CORL's reward_scale and
    reward_bias of algorithms/offline/cql.py's modify_reward). -> (B,) float32."""
    return (scale * env_rewards + shift).astype(np.float32)


@dataclass(frozen=True)
class GoalBatch:
    """A relabelled batch for the augmented goal-reaching MDP. B = batch size."""

    observations: np.ndarray  # (B, obs_dim) float32, s_t
    actions: np.ndarray  # (B, act_dim) float32, a_t
    next_observations: np.ndarray  # (B, obs_dim) float32, s_{t+1}
    goals: np.ndarray  # (B, obs_dim) float32, g (perturbed where `perturbed`)
    steps_left: np.ndarray  # (B,) int64, k in 1..N (TDM's tau) at s_t
    rewards: np.ndarray  # (B,) float32, env_rewards + beta * tdm_rewards
    env_rewards: np.ndarray  # (B,) float32, r_env(s_t, a_t)
    tdm_rewards: np.ndarray  # (B,) float32, -d(s_{t+1}, g) where done, else 0
    dones: np.ndarray  # (B,) float32, 1 where k == 1 or the episode terminated at t
    perturbed: np.ndarray  # (B,) bool, the goal went through the perturbation hook
    indices: np.ndarray  # (B,) int64, t (row of the dataset)
    goal_indices: np.ndarray  # (B,) int64, u: the goal is next_observations[u] before perturbation


@dataclass(frozen=True)
class TransitionBatch:
    """A flat batch for CQL on the env reward: no goals."""

    observations: np.ndarray  # (B, obs_dim) float32
    actions: np.ndarray  # (B, act_dim) float32
    rewards: np.ndarray  # (B,) float32, r_env
    next_observations: np.ndarray  # (B, obs_dim) float32
    dones: np.ndarray  # (B,) float32, 1 where the episode terminated (not on time-outs)


class GoalPairs(NamedTuple):
    """(s_t, s_{t+N}) pairs of consecutive sub-goals for the goal model (paper 4.A)."""

    contexts: np.ndarray  # (B, obs_dim) float32, g_i = s_t
    goals: np.ndarray  # (B, obs_dim) float32, g_{i+1} = s_{t+N}


class TransitionSampler:
    """Plain transitions (`sample_transitions`: the flat learners' and IRIS's task value's) and
    (s_t, s_{t+N}) goal pairs (`sample_goal_pairs`: the goal model's) from a dataset. Reads the
    dataset and the goal period N only (None where the config has none: then no pairs), none of
    the relabelling knobs; `GoalSampler` adds those. All randomness comes from the Generator
    passed to each call."""

    def __init__(self, dataset: Dataset, goal_period: int | None) -> None:
        if goal_period is not None and int(goal_period) < 1:
            raise ValueError(f"goal_period: must be >= 1, got {goal_period}")
        self._index(dataset, None if goal_period is None else int(goal_period))

    def _index(self, dataset: Dataset, goal_period: int | None) -> None:
        """Per-row trajectory bounds and flags, and the rows that have a goal pair."""
        self.dataset = dataset
        self._pairs_period = goal_period
        starts = dataset.episode_starts
        lengths = np.diff(starts)  # (E,)
        T = dataset.num_transitions
        # per row: its trajectory's [start, end)
        self.row_start = np.repeat(starts[:-1], lengths).astype(np.int64)  # (T,)
        self.row_end = np.repeat(starts[1:], lengths).astype(np.int64)  # (T,)
        self._dones_env = dataset.terminals.astype(np.float32)
        # rows where the episode ends in a crash (a terminal row with the collision flag)
        self._crash_end = (dataset.terminals & dataset.collisions).astype(np.float32)
        # per row: its trajectory ends in a terminal state (absorbing), not a time-out
        self._row_terminates = np.repeat(dataset.terminals[starts[1:] - 1], lengths)  # (T,)
        # rows from which s_{t+N} exists in the same trajectory (for goal pairs)
        if goal_period is not None:
            self._pair_rows = np.nonzero(np.arange(T) + goal_period <= self.row_end)[0]

    @property
    def num_transitions(self) -> int:
        return self.dataset.num_transitions

    def sample_transitions(self, batch_size: int, rng: np.random.Generator) -> TransitionBatch:
        """Flat transitions for CQL on r_env; done = the episode terminated (not timeouts)."""
        ds = self.dataset
        t = rng.integers(0, ds.num_transitions, size=batch_size)
        return TransitionBatch(
            observations=ds.observations[t],
            actions=ds.actions[t],
            rewards=ds.rewards[t].astype(np.float32),
            next_observations=ds.next_observations[t],
            dones=self._dones_env[t],
        )

    def sample_goal_pairs(self, batch_size: int, rng: np.random.Generator) -> GoalPairs:
        """(s_t, s_{t+N}) from the same trajectory, t uniform over rows where s_{t+N} exists.

        If no trajectory is longer than N - 1 steps, s_{t+N} is clipped to the trajectory's
        last state.
        """
        n = self._pairs_period
        if n is None:
            raise ValueError("sample_goal_pairs: this sampler has no goal period N")
        ds = self.dataset
        if self._pair_rows.size > 0:
            t = self._pair_rows[rng.integers(0, self._pair_rows.size, size=batch_size)]
            g = t + n - 1
        else:
            t = rng.integers(0, ds.num_transitions, size=batch_size)
            g = self.row_end[t] - 1
        return GoalPairs(contexts=ds.observations[t], goals=ds.next_observations[g])


class GoalSampler(TransitionSampler):
    """Samples (s, a, s', g, k, r, done) from a dataset, relabelled with goals from the future.

    Reads: ``dataset`` (observations, actions, rewards, next_observations, terminals,
    episode_starts), the task's ``distance_weights`` (d(s, g) = ||w * (s - g)||_2),
    ``goal_period`` N, ``beta``, ``goal_noise_prob`` eta, ``future_goal_prob``,
    ``crash_penalty`` (with the dataset's collisions) and the optional ``perturb`` hook, each
    required: their defaults are the config's (higoc.config.presets.HIERARCHICAL_DEFAULTS). All
    randomness comes from the Generator passed to each call. Its base, `TransitionSampler`, draws
    plain transitions and goal pairs alone, reading the dataset and N and nothing else.

    Notation: the dataset's row t holds (s_t, a_t, r_t, s_{t+1}); the state reached k steps
    after row t is s_{t+k} = next_observations[t + k - 1]. For each sample:

    1. t uniform over all rows; its trajectory is [start, end).
    2. k uniform in 1..N. Near a trajectory's end (t + k > end):
       - a time-out (truncated) trajectory: k = end - t, the goal is its last state, reached
         in exactly k steps (near the end, small k is more likely);
       - a terminated trajectory (a crash, a maze goal): k stays as drawn and the goal is the
         terminal state. The terminal state is absorbing: every later "state" is s_term,
         so the distance after k steps is d(s_term, g), which step 5 charges.
       Either way a goal never lies past the trajectory's last state.
    3. Goal mixture: with probability 1 - future_goal_prob (the config's default: 0.8) the goal
       is exactly the state k steps ahead, u = min(t + k, end) - 1 (reachable in k steps); with
       probability future_goal_prob (default 0.2) it is a uniformly later state of the same
       trajectory, u uniform in [t + k - 1, end - 1] (teaches "how close can I get in k
       steps" to a goal that is further). The goal is next_observations[u].
    4. Perturbation (paper 4.B.2): with probability eta per sample, g <- perturb(g, c, rng),
       c = the state N steps before the goal in the same trajectory, s_{u+1-N} (clipped to the
       trajectory's start), the goal model's context. Without a hook, eta must be 0.
    5. Reward (paper eq. 5, `relabelled_reward`): r = r_env + beta * r_TDM, with `tdm_reward`
       r_TDM = -d(s_{t+1}, g) where done,
       0 elsewhere; done where k == 1 (the segment ends: no bootstrap past it, the learner
       bootstraps at k - 1 otherwise) or where the episode terminated at t (a crash, or a
       maze goal reached): the TDM term is charged there against the terminal state, so an
       early crash cannot dodge the goal penalty. The TDM reward is computed against the
       perturbed goal, so values at goals the data never reached go down.
       For a goal relabelled from the data that charge is 0: every goal of a crashing
       trajectory lies at or before its crash, and the goals at the crash are the crash state
       itself. ``crash_penalty`` (the config's default: 0) adds a fixed charge on the transition that ends
       its episode in a crash: r_TDM = -(d(s_{t+1}, g) + crash_penalty). (The env reward
       already charges a crash on the driving tasks: the per-step reward, 0.83-1, stops.)
    """

    def __init__(
        self,
        dataset: Dataset,
        distance_weights: tuple[float, ...] | np.ndarray,
        goal_period: int,
        beta: float,
        goal_noise_prob: float,
        future_goal_prob: float,
        crash_penalty: float,
        perturb: PerturbFn | None = None,
    ) -> None:
        obs_dim = dataset.observations.shape[1]
        w = np.asarray(distance_weights, dtype=np.float32)
        if w.shape != (obs_dim,):
            raise ValueError(f"distance_weights: expected {obs_dim} weights, got shape {w.shape}")
        if int(goal_period) < 1:
            raise ValueError(f"goal_period: must be >= 1, got {goal_period}")
        if beta < 0:
            raise ValueError(f"beta: must be >= 0, got {beta}")
        if not 0.0 <= goal_noise_prob <= 1.0:
            raise ValueError(f"goal_noise_prob: must be in [0, 1], got {goal_noise_prob}")
        if not 0.0 <= future_goal_prob <= 1.0:
            raise ValueError(f"future_goal_prob: must be in [0, 1], got {future_goal_prob}")
        if crash_penalty < 0:
            raise ValueError(f"crash_penalty: must be >= 0, got {crash_penalty}")
        if goal_noise_prob > 0 and perturb is None:
            raise ValueError("perturb: a perturbation hook is required when goal_noise_prob > 0")
        super().__init__(dataset, int(goal_period))
        self.goal_period = int(goal_period)
        self.weights = w
        self.beta = float(beta)
        self.goal_noise_prob = float(goal_noise_prob)
        self.future_goal_prob = float(future_goal_prob)
        self.perturb = perturb
        self.crash_penalty = float(crash_penalty)

    def distance(self, s: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The task's d(s, g) (higoc.envs.tasks.weighted_distance): (B, obs_dim) -> (B,)."""
        return weighted_distance(s, g, self.weights)

    def sample(self, batch_size: int, rng: np.random.Generator) -> GoalBatch:
        """A relabelled batch: the steps 1-5 of the class docstring, in that order of draws."""
        ds = self.dataset
        t, k = self._rows_and_steps(batch_size, rng)
        u = self._goal_rows(t, k, rng)
        goals = ds.next_observations[u].copy()  # (B, obs_dim)
        goals, perturbed = self._perturbed(goals, u, self.row_start[t], rng)
        next_obs = ds.next_observations[t]
        dones = np.maximum((k == 1).astype(np.float32), self._dones_env[t])  # (B,)
        tdm = tdm_reward(self.distance(next_obs, goals), dones, self.crash_penalty * self._crash_end[t])
        env_r = ds.rewards[t].astype(np.float32)
        return GoalBatch(
            observations=ds.observations[t],
            actions=ds.actions[t],
            next_observations=next_obs,
            goals=goals.astype(np.float32),
            steps_left=k.astype(np.int64),
            rewards=relabelled_reward(env_r, tdm, self.beta),
            env_rewards=env_r,
            tdm_rewards=tdm,
            dones=dones.astype(np.float32),
            perturbed=perturbed,
            indices=t.astype(np.int64),
            goal_indices=u.astype(np.int64),
        )

    def _rows_and_steps(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Steps 1-2: rows t (B,) and steps left k (B,) in 1..N, clipped at a time-out's end."""
        t = rng.integers(0, self.dataset.num_transitions, size=batch_size)  # (B,)
        k = rng.integers(1, self.goal_period + 1, size=batch_size)
        k = np.where(self._row_terminates[t], k, np.minimum(k, self.row_end[t] - t))
        return t, k

    def _goal_rows(self, t: np.ndarray, k: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Step 3, the goal mixture: u (B,), the goal is next_observations[u]."""
        end = self.row_end[t]
        u = np.minimum(t + k, end) - 1
        later = rng.random(t.shape[0]) < self.future_goal_prob
        if np.any(later):
            lo, hi = u[later], end[later] - 1
            u[later] = lo + np.floor(rng.random(lo.shape[0]) * (hi - lo + 1)).astype(np.int64)
        return u

    def _perturbed(
        self, goals: np.ndarray, u: np.ndarray, start: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step 4: with probability eta per sample, g <- perturb(g, s_{u+1-N}, rng) (paper 4.B.2).
        -> (goals (B, obs_dim), perturbed (B,) bool)"""
        n = len(goals)
        perturbed = np.zeros(n, dtype=bool)
        if self.goal_noise_prob <= 0:
            return goals, perturbed
        perturbed = rng.random(n) < self.goal_noise_prob
        if np.any(perturbed):
            assert self.perturb is not None
            ctx_rows = np.maximum(u[perturbed] + 1 - self.goal_period, start[perturbed])
            contexts = self.dataset.observations[ctx_rows]  # (P, obs_dim)
            new = np.asarray(self.perturb(goals[perturbed], contexts, rng), dtype=np.float32)
            if new.shape != goals[perturbed].shape:
                raise ValueError(f"perturb: returned shape {new.shape}, expected {goals[perturbed].shape}")
            goals[perturbed] = new
        return goals, perturbed
