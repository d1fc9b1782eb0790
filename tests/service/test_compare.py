"""The paired comparison and the episode standard error on data whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from service.compare import (
    bootstrap_mean,
    episode_standard_error,
    iqm,
    paired_difference,
    paired_seed_difference,
    stratified_bootstrap_iqm,
)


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
    b = _cell([50, 60, 40, 55, 45], 100, 20.0, 0)
    same = _cell([50, 60, 40, 55, 45], 100, 20.0, 1)
    assert paired_difference(same, b, reps=2000).verdict == "cannot tell"
    worse = {s: [x - 15.0 for x in v] for s, v in same.items()}
    assert paired_difference(worse, b, reps=2000).verdict == "does not hold"


def test_fewer_than_five_seeds_call_nothing_whatever_the_interval() -> None:
    a = {s: [x + 10.0 for x in v] for s, v in _cell([50, 60, 40, 55], 100, 1.0, 1).items()}
    d = paired_difference(a, _cell([50, 60, 40, 55], 100, 1.0, 0), reps=500)
    assert d.low > 0 and d.seeds == 4 and d.verdict == "n = 4: too few seeds to call"
    assert paired_seed_difference({0: 3.0, 1: 4.0}, {0: 1.0, 1: 1.0}, reps=200).verdict == (
        "n = 2: too few seeds to call"
    )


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


def test_iqm_is_the_mean_of_the_middle_half() -> None:
    assert iqm([3.0, 1.0, 2.0]) == 2.0  # under 4 scores nothing is trimmed
    assert iqm([1.0, 2.0, 3.0, 100.0]) == 2.5  # one from each end of 4
    # 10 scores: int(2.5) = 2 dropped from each end, as scipy.stats.trim_mean(x, 0.25)
    assert iqm([float(x) for x in [9, 0, 8, 1, 7, 2, 6, 3, 5, 1000]]) == np.mean([2, 3, 5, 6, 7, 8])
    with pytest.raises(ValueError):
        iqm([])


def test_stratified_bootstrap_keeps_each_stratum_whole() -> None:
    # resampled within strata, every draw holds three 0s and three 100s: the IQM never moves;
    # a bootstrap over the pooled runs would draw e.g. six 0s and widen the interval
    est = stratified_bootstrap_iqm([[0.0, 0.0, 0.0], [100.0, 100.0, 100.0]], reps=500)
    assert est.point == 50.0 and est.low == 50.0 and est.high == 50.0 and est.n == 6
    wide = stratified_bootstrap_iqm([[0.0, 0.0, 0.0, 100.0, 100.0, 100.0]], reps=500)
    assert wide.low is not None and wide.high is not None and wide.low < 50.0 < wide.high
    single = stratified_bootstrap_iqm([[1.0], [3.0]])
    assert single.point == 2.0 and single.low is None


def test_seed_level_difference_agrees_with_the_episode_version() -> None:
    a = {0: 10.0, 1: 14.0, 2: 9.0, 3: 20.0, 5: 1.0}
    b = {0: 8.0, 1: 10.0, 2: 10.0, 3: 12.0}
    d = paired_seed_difference(a, b, reps=4000)
    e = paired_difference({s: [v] for s, v in a.items()}, {s: [v] for s, v in b.items()}, reps=4000)
    assert d.seeds == 4 and d.per_seed == (2.0, 4.0, -1.0, 8.0) and d.mean == e.mean == 3.25
    assert d.prob_improvement == 0.75
    assert min(d.per_seed) <= d.low < d.mean < d.high <= max(d.per_seed)
    assert abs(d.low - e.low) < 1.0 and abs(d.high - e.high) < 1.0


def test_bootstrap_mean_interval() -> None:
    ci = bootstrap_mean([80.0, 90.0, 100.0], reps=2000)
    assert ci.point == 90.0 and ci.low is not None and ci.high is not None
    assert 80.0 <= ci.low < 90.0 < ci.high <= 100.0
    assert bootstrap_mean([5.0]).low is None
