"""higoc.envs.highway_fast's replacements give highway-env's own answers, bit for bit.

Both implementations of each driving task are stepped side by side with the same actions (from
the behaviour policies, which drive into the junctions, conflicts and crashes where the lane
lookup and the right-of-way check matter, and from random actions, which leave the road);
every observation, reward, flag and every vehicle's state must be equal.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from higoc.data.datasets import collect_dataset
from higoc.envs.behaviour import make_behaviour
from higoc.envs.driving import observation_impl
from higoc.envs.tasks import TaskError, make_task


def _vehicles(task: Any) -> list[tuple[Any, ...]]:
    road = task.env.road
    return [
        (v.position.tolist(), float(v.heading), float(v.speed), v.lane_index, bool(v.crashed)) for v in road.vehicles
    ]


@pytest.mark.parametrize(
    ("name", "quality", "seeds"),
    [
        ("roundabout", "expert", (0, 1)),
        ("roundabout", "medium", (2, 3)),
        ("roundabout", "random", (4, 5, 6)),
        ("intersection", "medium", (0, 5)),
        ("intersection", "expert", (1,)),
        ("intersection", "random", (2, 3)),
    ],
)
def test_numpy_and_highway_env_run_the_same_episodes(name: str, quality: str, seeds: tuple[int, ...]) -> None:
    fast, ref = make_task(name, "numpy"), make_task(name, "highway-env")
    assert type(fast.env.observation_type).__name__ == "ArrayKinematics"
    assert type(ref.env.observation_type).__name__ == "KinematicObservation"
    agent = make_behaviour(ref, quality, 11)
    steps = crashes = 0
    try:
        for seed in seeds:
            obs_f, obs_r = fast.reset(seed), ref.reset(seed)
            np.testing.assert_array_equal(obs_f, obs_r)
            assert _vehicles(fast) == _vehicles(ref)
            agent.reset(obs_r)
            while True:
                action = np.asarray(agent.act(obs_r), dtype=np.float32)
                sf, sr = fast.step(action), ref.step(action)
                steps += 1
                assert sf.obs.dtype == sr.obs.dtype == np.float32
                np.testing.assert_array_equal(sf.obs, sr.obs, err_msg=f"seed {seed} step {steps}")
                assert (sf.reward, sf.terminated, sf.truncated, sf.crashed, sf.success) == (
                    sr.reward,
                    sr.terminated,
                    sr.truncated,
                    sr.crashed,
                    sr.success,
                )
                assert _vehicles(fast) == _vehicles(ref), f"seed {seed} step {steps}"
                obs_r = sr.obs
                if sr.terminated or sr.truncated:
                    crashes += sr.crashed
                    break
    finally:
        fast.close()
        ref.close()
    assert steps > (4 if quality == "random" else 40) * len(seeds)
    if quality == "random":
        assert crashes > 0, "random driving should leave the road or hit something"


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_lane_lookup_matches_highway_env_everywhere(name: str) -> None:
    """Random positions over the map and beyond it, random headings and none; and the
    positions of every lane's centre line, where neighbouring lanes tie."""
    task = make_task(name, "numpy")
    try:
        task.reset(0)
        net = task.env.road.network
        lookup = net.get_closest_lane_index.__self__
        original = lookup.original
        rng = np.random.default_rng(0)
        lanes = lookup.lanes
        centre = [lane.position(s, 0.0) for lane in lanes for s in np.linspace(0.0, lane.length, 5)]
        points = np.concatenate(
            [
                rng.uniform(-160, 160, (1500, 2)),
                np.asarray(centre),
                np.asarray(centre) + rng.normal(0, 2.0, (len(centre), 2)),
            ]
        )
        checked = 0
        for p in points:
            for heading in (None, float(rng.uniform(-np.pi, np.pi))):
                assert lookup.closest(p, heading) == original(p, heading), (p, heading)
                checked += 1
        assert checked > 3000
        assert 0 < len(lookup.lanes)
        # the bound is a bound: never above the distance it stands in for
        bounds = lookup.lower_bounds(points[0])
        for lane, b in zip(lanes, bounds, strict=True):
            assert b <= lane.distance(points[0]) + 1e-9
    finally:
        task.close()


def test_observation_choice_is_recorded_and_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    assert observation_impl() == "numpy"
    monkeypatch.setenv("HIGOC_OBSERVATION", "highway-env")
    assert observation_impl() == "highway-env"
    assert make_task("roundabout").observation == "highway-env"
    ds = collect_dataset("roundabout", "expert", episodes=1, seed=0, reference_episodes=1, behaviour="scripted")
    assert ds.meta.observation == "highway-env"
    monkeypatch.setenv("HIGOC_OBSERVATION", "pandas")
    with pytest.raises(TaskError, match="observation: must be one of numpy, highway-env, got 'pandas'"):
        make_task("roundabout")
    monkeypatch.delenv("HIGOC_OBSERVATION")
    assert (
        collect_dataset(
            "roundabout", "expert", episodes=1, seed=0, reference_episodes=1, behaviour="scripted"
        ).meta.observation
        == "numpy"
    )
    assert make_task("pointmaze-umaze").observation == "gymnasium-robotics"
