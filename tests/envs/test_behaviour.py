"""The behaviour policies order as the datasets need: expert > medium > random."""

from __future__ import annotations

import numpy as np
import pytest

from higoc.envs.behaviour import make_behaviour
from higoc.envs.evaluation import evaluate
from higoc.envs.tasks import make_task


@pytest.mark.parametrize(("name", "episodes"), [("roundabout", 6), ("pointmaze-umaze", 10), ("pointmaze-medium", 10)])
def test_expert_beats_medium_beats_random(name: str, episodes: int) -> None:
    task = make_task(name)
    try:
        means = {
            q: evaluate(make_behaviour(task, q, 11), task, episodes, 5, 0.0, 1.0)
            for q in ("expert", "medium", "random")
        }
    finally:
        task.close()
    r = {q: res.mean_return for q, res in means.items()}
    span = r["expert"] - r["random"]
    assert span > 0
    # margins: medium sits clearly between the two (at least 3 % of the span from each)
    assert r["expert"] - r["medium"] > 0.03 * span, r
    assert r["medium"] - r["random"] > 0.03 * span, r
    if name.startswith("pointmaze"):
        assert means["expert"].success_rate == 1.0 and means["random"].success_rate == 0.0
    else:
        assert means["expert"].collision_rate <= 0.2


def test_unknown_quality_is_refused() -> None:
    task = make_task("pointmaze-umaze")
    try:
        with pytest.raises(ValueError, match="quality"):
            make_behaviour(task, "superb", 0)
        a = make_behaviour(task, "random", 3)
        b = make_behaviour(task, "random", 3)
        obs = task.reset(0)
        np.testing.assert_array_equal(a.act(obs), b.act(obs))
    finally:
        task.close()
