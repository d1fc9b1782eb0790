"""Relabelling invariants of GoalSampler (DESIGN.md, "The algorithm, made precise")."""

from __future__ import annotations

import numpy as np
import pytest

from higoc.data.datasets import Dataset
from higoc.data.sampler import GoalSampler, TransitionSampler

W = (0.0, 0.0, 1.0, 1.0)  # distance over the (x, y) columns
# future_goal_prob and crash_penalty, where a test does not vary them, are the config's defaults
# (higoc.config.HIERARCHICAL_DEFAULTS: 0.2 and 0.0), passed as every caller passes them


def _episode_of(ds: Dataset, rows: np.ndarray) -> np.ndarray:
    return np.searchsorted(ds.episode_starts, rows, side="right") - 1


def test_goals_come_from_the_same_trajectory_future(synthetic: Dataset) -> None:
    N = 5
    s = GoalSampler(synthetic, W, goal_period=N, beta=2.0, goal_noise_prob=0.0, future_goal_prob=0.2, crash_penalty=0.0)
    b = s.sample(20_000, np.random.default_rng(0))
    ends = synthetic.episode_starts[_episode_of(synthetic, b.indices) + 1]
    # goal's own (episode, time) columns: same episode, strictly later than s_t
    np.testing.assert_array_equal(b.goals[:, 0], b.observations[:, 0])
    assert np.all(b.goals[:, 1] > b.observations[:, 1])
    np.testing.assert_array_equal(b.goals, synthetic.next_observations[b.goal_indices])
    assert np.all((b.steps_left >= 1) & (b.steps_left <= N))
    terminates = synthetic.terminals[ends - 1]
    # k is clipped to the end of a timed-out trajectory; a terminated one keeps k (absorbing)
    assert np.all((b.indices + b.steps_left <= ends)[~terminates])
    assert np.any((b.indices + b.steps_left > ends)[terminates])
    k_state = np.minimum(b.indices + b.steps_left, ends) - 1
    assert np.all(b.goal_indices >= k_state)
    assert np.all(b.goal_indices < ends)
    exact = b.goal_indices == k_state
    # mostly exactly k steps ahead (0.8 by default, plus later draws that land on it)
    assert 0.8 <= exact.mean() <= 0.9
    # far from the end k is uniform in 1..N
    free = b.indices + N <= ends
    counts = np.bincount(b.steps_left[free], minlength=N + 1)[1:]
    assert counts.min() / counts.max() > 0.85
    assert b.steps_left.dtype == np.int64 and b.dones.dtype == np.float32
    assert b.goals.dtype == np.float32 and b.rewards.dtype == np.float32


def test_tdm_reward_only_where_the_segment_ends(synthetic: Dataset) -> None:
    beta = 2.0
    s = GoalSampler(
        synthetic, W, goal_period=4, beta=beta, goal_noise_prob=0.0, future_goal_prob=0.2, crash_penalty=0.0
    )
    b = s.sample(20_000, np.random.default_rng(1))
    terminal = synthetic.terminals[b.indices]
    expected_done = (b.steps_left == 1) | terminal
    np.testing.assert_array_equal(b.dones, expected_done.astype(np.float32))
    d = np.linalg.norm(b.next_observations[:, 2:] - b.goals[:, 2:], axis=1)
    np.testing.assert_allclose(b.tdm_rewards[expected_done], -d[expected_done], rtol=1e-6)
    assert np.all(b.tdm_rewards[~expected_done] == 0.0)
    np.testing.assert_allclose(b.rewards - b.env_rewards, beta * b.tdm_rewards, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(b.env_rewards, synthetic.rewards[b.indices])
    # exactly-k-ahead goals at k == 1 are the next state itself: zero distance
    at_next = (b.steps_left == 1) & (b.goal_indices == b.indices)
    assert at_next.any() and np.all(b.tdm_rewards[at_next] == 0.0)
    # a crash inside a segment (k > 1) is charged against the terminal state
    crash = terminal & (b.steps_left > 1)
    assert crash.any() and np.all(b.dones[crash] == 1.0)


def test_perturbation_rate_contexts_and_reward_against_perturbed_goal(synthetic: Dataset) -> None:
    N, eta = 4, 0.3
    seen: list[tuple[np.ndarray, np.ndarray]] = []

    def shift(goals: np.ndarray, contexts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        seen.append((goals.copy(), contexts.copy()))
        return goals + np.array([0, 0, 100.0, 0], dtype=np.float32)

    s = GoalSampler(
        synthetic,
        W,
        goal_period=N,
        beta=1.0,
        goal_noise_prob=eta,
        perturb=shift,
        future_goal_prob=0.2,
        crash_penalty=0.0,
    )
    b = s.sample(40_000, np.random.default_rng(2))
    assert abs(b.perturbed.mean() - eta) < 0.01
    orig = synthetic.next_observations[b.goal_indices]
    np.testing.assert_array_equal(b.goals[~b.perturbed], orig[~b.perturbed])
    np.testing.assert_array_equal(b.goals[b.perturbed, 2], orig[b.perturbed, 2] + 100.0)
    # contexts: the state N steps before the goal, same episode, clipped to its start
    goals_in, contexts = seen[0]
    assert np.all(contexts[:, 0] == goals_in[:, 0])
    np.testing.assert_array_equal(contexts[:, 1], np.maximum(goals_in[:, 1] - N, 0))
    # the TDM reward sees the perturbed goal
    done = b.dones > 0
    d = np.linalg.norm(b.next_observations[:, 2:] - b.goals[:, 2:], axis=1)
    np.testing.assert_allclose(b.tdm_rewards[done], -d[done], rtol=1e-5)
    assert np.all(b.tdm_rewards[done & b.perturbed] < -50.0)


def test_same_generator_same_batch_and_flat_and_pair_sampling(synthetic: Dataset) -> None:
    s = GoalSampler(synthetic, W, goal_period=6, beta=1.0, goal_noise_prob=0.0, future_goal_prob=0.2, crash_penalty=0.0)
    a = s.sample(256, np.random.default_rng(9))
    b = s.sample(256, np.random.default_rng(9))
    np.testing.assert_array_equal(a.goals, b.goals)
    np.testing.assert_array_equal(a.steps_left, b.steps_left)
    flat = s.sample_transitions(5000, np.random.default_rng(3))
    rows = np.flatnonzero(
        np.isin(synthetic.observations[:, :2].tolist(), flat.observations[:, :2].tolist()).all(axis=1)
    )
    assert rows.size > 0
    # done only at terminals: the crash ending episode 2, never at time-outs
    terminal_obs = synthetic.observations[synthetic.terminals]
    is_term = (flat.observations[:, None, :] == terminal_obs[None]).all(-1).any(-1)
    np.testing.assert_array_equal(flat.dones, is_term.astype(np.float32))
    ctx, goal = s.sample_goal_pairs(5000, np.random.default_rng(4))
    assert np.all(goal[:, 0] == ctx[:, 0]) and np.all(goal[:, 1] - ctx[:, 1] == 6)


def test_bad_arguments_are_named(synthetic: Dataset) -> None:
    with pytest.raises(ValueError, match="distance_weights"):
        GoalSampler(synthetic, (1.0, 1.0), 4, 1.0, 0.0, future_goal_prob=0.2, crash_penalty=0.0)
    with pytest.raises(ValueError, match="perturb"):
        GoalSampler(synthetic, W, 4, 1.0, 0.2, future_goal_prob=0.2, crash_penalty=0.0)
    with pytest.raises(ValueError, match="goal_period"):
        GoalSampler(synthetic, W, 0, 1.0, 0.0, future_goal_prob=0.2, crash_penalty=0.0)
    with pytest.raises(ValueError, match="goal_noise_prob"):
        GoalSampler(synthetic, W, 4, 1.0, 1.5, perturb=lambda g, c, r: g, future_goal_prob=0.2, crash_penalty=0.0)
    with pytest.raises(ValueError, match="crash_penalty"):
        GoalSampler(synthetic, W, 4, 1.0, 0.0, crash_penalty=-1.0, future_goal_prob=0.2)
    with pytest.raises(ValueError, match="future_goal_prob"):
        GoalSampler(synthetic, W, 4, 1.0, 0.0, future_goal_prob=1.5, crash_penalty=0.0)


@pytest.mark.parametrize("future_goal_prob", [0.0, 0.5, 1.0])
def test_future_goal_prob_sets_the_relabelling_mixture(synthetic: Dataset, future_goal_prob: float) -> None:
    s = GoalSampler(
        synthetic, W, goal_period=4, beta=1.0, goal_noise_prob=0.0, future_goal_prob=future_goal_prob, crash_penalty=0.0
    )
    b = s.sample(20_000, np.random.default_rng(5))
    ends = synthetic.episode_starts[_episode_of(synthetic, b.indices) + 1]
    k_state = np.minimum(b.indices + b.steps_left, ends) - 1
    beyond = b.goal_indices > k_state  # strictly later than the state k steps ahead
    # a later draw is uniform over the n = end - k_state candidates, the k-step state among
    # them, so it lies beyond it with probability (n - 1) / n
    n = ends - k_state
    expected = future_goal_prob * np.mean((n - 1) / n)
    assert abs(beyond.mean() - expected) < 0.015
    if future_goal_prob == 0.0:
        assert not beyond.any()
    assert np.all(b.goal_indices < ends)


def test_crash_penalty_charges_only_the_crash_transition(synthetic: Dataset) -> None:
    base = GoalSampler(
        synthetic, W, goal_period=4, beta=2.0, goal_noise_prob=0.0, future_goal_prob=0.2, crash_penalty=0.0
    )
    charged = GoalSampler(
        synthetic, W, goal_period=4, beta=2.0, goal_noise_prob=0.0, crash_penalty=3.0, future_goal_prob=0.2
    )
    b0 = base.sample(20_000, np.random.default_rng(6))
    b1 = charged.sample(20_000, np.random.default_rng(6))
    np.testing.assert_array_equal(b0.indices, b1.indices)
    crash_rows = synthetic.terminals[b1.indices] & synthetic.collisions[b1.indices]
    assert crash_rows.any()
    # with relabelled goals the distance charge at a crash is 0 (the goal is the crash state) ...
    np.testing.assert_array_equal(b0.tdm_rewards[crash_rows], 0.0)
    # ... and crash_penalty adds its fixed charge there, scaled by beta in the reward
    np.testing.assert_allclose(b1.tdm_rewards[crash_rows], -3.0)
    np.testing.assert_allclose(b1.rewards[crash_rows] - b0.rewards[crash_rows], -6.0)
    np.testing.assert_array_equal(b1.tdm_rewards[~crash_rows], b0.tdm_rewards[~crash_rows])


def test_the_reward_functions_of_the_paper() -> None:
    from higoc.data.sampler import relabelled_reward, tdm_reward

    d = np.array([2.0, 3.0, 0.5], dtype=np.float32)
    ends = np.array([1.0, 0.0, 1.0], dtype=np.float32)
    tdm = tdm_reward(d, ends, np.array([0.0, 0.0, 10.0], dtype=np.float32))
    np.testing.assert_array_equal(tdm, [-2.0, 0.0, -10.5])  # charged where the segment ends only
    np.testing.assert_array_equal(relabelled_reward(np.ones(3, dtype=np.float32), tdm, 0.5), [0.0, 1.0, -4.25])


def test_the_transition_sampler_draws_what_the_goal_sampler_draws_and_reads_no_relabelling_knob(
    synthetic: Dataset,
) -> None:
    full = GoalSampler(
        synthetic, W, goal_period=5, beta=1.0, goal_noise_prob=0.0, future_goal_prob=0.2, crash_penalty=0.0
    )
    plain = TransitionSampler(synthetic, goal_period=5)
    a, b = (
        full.sample_transitions(256, np.random.default_rng(3)),
        plain.sample_transitions(256, np.random.default_rng(3)),
    )
    for name in ("observations", "actions", "rewards", "next_observations", "dones"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    pa, pb = (
        full.sample_goal_pairs(256, np.random.default_rng(4)),
        plain.sample_goal_pairs(256, np.random.default_rng(4)),
    )
    np.testing.assert_array_equal(pa.contexts, pb.contexts)
    np.testing.assert_array_equal(pa.goals, pb.goals)
    assert not hasattr(plain, "sample")  # relabelled batches are the GoalSampler's alone
    flat = TransitionSampler(synthetic, goal_period=None)  # a flat config has no N
    flat.sample_transitions(8, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no goal period"):
        flat.sample_goal_pairs(8, np.random.default_rng(0))
    with pytest.raises(ValueError, match="goal_period"):
        TransitionSampler(synthetic, goal_period=0)
