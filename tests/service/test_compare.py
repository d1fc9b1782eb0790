"""The paired comparison and the episode standard error on data whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from service.compare import episode_standard_error, paired_difference


def _cell(means: list[float], episodes: int, std: float, seed: int) -> dict[int, list[float]]:
    rng = np.random.default_rng(seed)
    return {s: list(m + std * rng.standard_normal(episodes)) for s, m in enumerate(means)}


def test_a_clear_gain_holds_and_its_interval_covers_the_truth() -> None:
    b = _cell([50, 60, 40, 55, 45], 100, 20.0, 0)
    a = {s: [x + 10.0 for x in v] for s, v in _cell([50, 60, 40, 55, 45], 100, 20.0, 1).items()}
    d = paired_difference(a, b, reps=2000)
    assert d.seeds == 5 and d.verdict == "holds" and d.prob_improvement == 1.0
    assert d.low < 10.0 < d.high and d.low > 0


def test_no_difference_cannot_tell_and_a_loss_does_not_hold() -> None:
    b = _cell([50, 60, 40], 100, 20.0, 0)
    same = _cell([50, 60, 40], 100, 20.0, 1)
    assert paired_difference(same, b, reps=2000).verdict == "cannot tell"
    worse = {s: [x - 15.0 for x in v] for s, v in same.items()}
    assert paired_difference(worse, b, reps=2000).verdict == "does not hold"


def test_pairing_uses_common_seeds_only_and_refuses_none() -> None:
    a = {0: [1.0, 2.0], 1: [3.0], 7: [100.0]}
    b = {0: [0.0, 1.0], 1: [1.0]}
    d = paired_difference(a, b, reps=200)
    assert d.seeds == 2 and d.per_seed == (1.0, 2.0) and d.mean == 1.5
    with pytest.raises(ValueError, match="no seed in common"):
        paired_difference({3: [1.0]}, b)


def test_episode_standard_error_shrinks_with_episodes_and_seeds() -> None:
    one = episode_standard_error(_cell([50.0], 100, 30.0, 0))
    assert one == pytest.approx(3.0, rel=0.2)
    three = episode_standard_error(_cell([50.0, 50.0, 50.0], 100, 30.0, 0))
    assert three == pytest.approx(30.0 / np.sqrt(300), rel=0.2)
    with pytest.raises(ValueError, match="no episodes"):
        episode_standard_error({})
