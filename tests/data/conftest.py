"""Fixtures of the science tests: small hand-built datasets whose rows say where they are."""

from __future__ import annotations

import numpy as np
import pytest

from higoc.data.datasets import FORMAT_VERSION, Dataset, DatasetMeta


def make_synthetic(lengths: list[int], terminal_at_end: list[bool], obs_dim: int = 4) -> Dataset:
    """Episode e has lengths[e] rows. observations[t] = (e, j, x, y): episode, time index in it
    and a position that moves (j, 2j); next_observations[t] is the same at j + 1, so a goal's
    episode and time can be read off the goal itself. Rewards are 0.5 per step."""
    obs, nxt, term, tout = [], [], [], []
    for e, (n, is_term) in enumerate(zip(lengths, terminal_at_end, strict=True)):
        for j in range(n):
            obs.append([e, j, j, 2 * j][:obs_dim])
            nxt.append([e, j + 1, j + 1, 2 * (j + 1)][:obs_dim])
            term.append(is_term and j == n - 1)
            tout.append((not is_term) and j == n - 1)
    T = len(obs)
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    meta = DatasetMeta(
        task="pointmaze-umaze",
        quality="expert",
        behaviour="synthetic",
        episodes=len(lengths),
        seed=0,
        format_version=FORMAT_VERSION,
        random_return=0.0,
        expert_return=1.0,
        behaviour_return=0.0,
        behaviour_collision_rate=0.0,
        behaviour_success_rate=0.0,
    )
    return Dataset(
        observations=np.asarray(obs, dtype=np.float32),
        actions=np.zeros((T, 2), dtype=np.float32),
        rewards=np.full(T, 0.5, dtype=np.float32),
        next_observations=np.asarray(nxt, dtype=np.float32),
        terminals=np.asarray(term, dtype=bool),
        timeouts=np.asarray(tout, dtype=bool),
        collisions=np.asarray(term, dtype=bool),
        episode_starts=starts,
        meta=meta,
    )


@pytest.fixture
def synthetic() -> Dataset:
    # episodes of 30, 3 (shorter than N), 17 (ends in a crash) and 25 steps
    return make_synthetic([30, 3, 17, 25], [False, False, True, False])
