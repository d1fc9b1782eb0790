"""Every task: flat float32 observations, actions in [-1, 1], same seed -> same episode."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from higoc.config import TASKS
from higoc.envs.tasks import TaskError, make_task, task_info


def _rollout(name: str, seed: int, steps: int) -> tuple[list[np.ndarray], list[float]]:
    task = make_task(name)
    rng = np.random.default_rng(123)  # same action sequence for every call
    try:
        obs = [task.reset(seed)]
        rewards = []
        for _ in range(steps):
            step = task.step(rng.uniform(-1, 1, task.info.act_dim))
            obs.append(step.obs)
            rewards.append(step.reward)
            if step.terminated or step.truncated:
                break
    finally:
        task.close()
    return obs, rewards


@pytest.mark.parametrize("name", sorted(TASKS))
def test_same_seed_same_episode(name: str) -> None:
    steps = 12 if TASKS[name] == "driving" else 60
    obs_a, rew_a = _rollout(name, 7, steps)
    obs_b, rew_b = _rollout(name, 7, steps)
    assert len(obs_a) == len(obs_b) > 1
    for a, b in zip(obs_a, obs_b, strict=True):
        np.testing.assert_array_equal(a, b)
    assert rew_a == rew_b
    obs_c, _ = _rollout(name, 8, 1)
    assert not np.array_equal(obs_a[0], obs_c[0]), "a different seed should give a different start"
    info = task_info(name)
    assert obs_a[0].dtype == np.float32 and obs_a[0].shape == (info.obs_dim,)
    assert len(info.distance_weights) == info.obs_dim
    assert np.all(np.abs(np.stack(obs_a)) <= 20.0), "observations should be roughly unit scale"


def test_maze_fixed_start_goal_and_distance() -> None:
    task = make_task("pointmaze-umaze")
    try:
        a, b = task.reset(0), task.reset(1)
        # start and goal cells are fixed; only the env's +-0.25 cell noise differs
        assert task.cell_of(a[:2]) == task.cell_of(b[:2]) == (3, 1)
        assert task.cell_of(a[4:6]) == task.cell_of(b[4:6]) == (1, 1)
        s = np.stack([a, b])
        g = s + np.array([3.0, 4.0, 9.0, 9.0, 9.0, 9.0], dtype=np.float32)
        np.testing.assert_allclose(task.distance(s, g), [5.0, 5.0], rtol=1e-6)  # xy only
        with pytest.raises(TaskError, match="action"):
            task.step(np.zeros(3))
        with pytest.raises(TaskError, match="action: must be finite"):
            task.step(np.array([0.0, np.nan]))
        step = task.step(np.array([5.0, -5.0]))  # clipped into [-1, 1], not an error
        assert step.obs.shape == (6,) and step.reward == -1.0 and not step.crashed
    finally:
        task.close()


def test_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(
        TaskError,
        match="known tasks: ant-goal, ant-goal-chain, antmaze-large, antmaze-medium, antmaze-umaze, intersection",
    ):
        make_task("antmaze-huge")


def test_driving_distance_is_ego_position_and_speed() -> None:
    task = make_task("roundabout")
    try:
        s = task.reset(0)
        g = s.copy()
        g[1] += 0.1  # the ego's x, normalised by 100 m: 10 m further
        assert task.distance(s, g) == pytest.approx(1.0, rel=1e-5)
        g = s.copy()
        g[3] += 5.0 / 15.0  # the ego's vx, normalised by 15 m/s: 5 m/s faster
        assert task.distance(s, g) == pytest.approx(1.0, rel=1e-5)
        g = s.copy()
        g[8:] += 0.5  # other vehicles' features do not count
        assert task.distance(s, g) == 0.0
        step = task.step(np.zeros(2))
        assert step.obs.shape == (35,) and 0.0 <= step.reward <= 1.0
    finally:
        task.close()


def _beyond_every_lane(ego: Any) -> float:
    """How far (m) the ego's centre is beyond the edge of the nearest lane it lies alongside."""
    from highway_env.vehicle.kinematics import Vehicle

    beyond = math.inf
    for tos in ego.road.network.graph.values():
        for lanes in tos.values():
            for lane in lanes:
                lon, lat = lane.local_coordinates(ego.position)
                if -Vehicle.LENGTH <= lon < lane.length + Vehicle.LENGTH:
                    beyond = min(beyond, abs(lat) - lane.width_at(lon) / 2)
    return beyond


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_leaving_the_road_ends_the_episode_as_a_collision(name: str) -> None:
    from higoc.envs.driving import OFF_ROAD_MARGIN

    task = make_task(name)
    try:
        task.reset(0)
        beyond: list[float] = []
        for _ in range(task.info.max_episode_steps):
            step = task.step(np.array([0.5, 1.0]))  # speed up, full lock: off the road sideways
            ego = task.env.vehicle
            beyond.append(_beyond_every_lane(ego))
            if step.terminated or step.truncated:
                break
        # it ends early, as a collision, once the centre is past the edge by the margin ...
        assert step.terminated and step.crashed and not step.truncated and not step.success
        assert step.off_road  # told apart from hitting a vehicle (the evaluation's off_roads)
        assert len(beyond) < task.info.max_episode_steps
        assert not ego.crashed  # no vehicle was hit: the road was left
        assert beyond[-1] > OFF_ROAD_MARGIN
        # ... and not before: every earlier step was within it
        assert all(b <= OFF_ROAD_MARGIN for b in beyond[:-1])
        # off the road earns nothing (highway-env's on-road term, 0 past the edge)
        assert step.reward == 0.0
    finally:
        task.close()


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_off_the_road_is_judged_against_every_lane_by_position(name: str) -> None:
    """On another lane's pavement is on the road, whichever lane highway-env assigns the ego
    (its closest by position and heading); 20 m from every lane is off it."""
    from higoc.envs.driving import OFF_ROAD_MARGIN, off_road

    task = make_task(name)
    try:
        task.reset(0)
        ego = task.env.vehicle
        own = ego.lane
        others = [
            lane
            for tos in ego.road.network.graph.values()
            for lanes in tos.values()
            for lane in lanes
            if lane is not own
        ]
        # the centre of another lane, far from the ego's own
        far = max(others, key=lambda lane: float(np.linalg.norm(lane.position(lane.length / 2, 0.0) - ego.position)))
        ego.position = far.position(far.length / 2, 0.0)
        assert ego.lane is own and not own.on_lane(ego.position, margin=OFF_ROAD_MARGIN)
        assert not off_road(ego)
        # just inside the margin past either edge of that lane
        for side in (1.0, -1.0):
            edge = far.width_at(far.length / 2) / 2
            ego.position = far.position(far.length / 2, side * (edge + OFF_ROAD_MARGIN - 0.05))
            assert not off_road(ego)
        ego.position = np.array([1e3, 1e3])
        assert _beyond_every_lane(ego) > 20 and off_road(ego)
    finally:
        task.close()


def test_driving_on_after_arriving_at_the_intersection_is_not_leaving_the_road() -> None:
    """Past the exit road's end (100 m on) the nearest lane is the oncoming entry lane, beside
    which the ego would count as off the road; arrival is absorbing, so the episode runs on."""
    from higoc.envs.behaviour import make_behaviour
    from higoc.envs.driving import OFF_ROAD_MARGIN

    task = make_task("intersection")
    try:
        agent = make_behaviour(task, "expert", 0)
        obs = task.reset(0)
        agent.reset(obs)
        arrived_at, past_end = None, False
        for t in range(task.info.max_episode_steps):
            step = task.step(np.asarray(agent.act(obs), dtype=np.float32))
            obs = step.obs
            ego = task.env.vehicle
            if step.success and arrived_at is None:
                arrived_at = t
            past_end = past_end or not ego.lane.on_lane(ego.position, margin=OFF_ROAD_MARGIN)
            if step.terminated or step.truncated:
                break
        assert arrived_at is not None and arrived_at < t
        assert past_end, "the episode should have driven the ego past the exit road's end"
        assert step.truncated and not step.terminated and not step.crashed and step.success
        assert t == task.info.max_episode_steps - 1
    finally:
        task.close()


def test_the_lane_variant_is_the_same_roundabout_with_the_egos_lane_features() -> None:
    # same scene, same seeds, same behaviour: identical episodes, three features more
    from higoc.envs.behaviour import make_behaviour
    from higoc.envs.tasks import LANE_FEATURES

    plain, lane = make_task("roundabout"), make_task("roundabout-lane")
    assert lane.info.obs_dim == plain.info.obs_dim + len(LANE_FEATURES)
    assert lane.info.distance_weights[: plain.info.obs_dim] == plain.info.distance_weights
    assert lane.info.distance_weights[plain.info.obs_dim :] == (0.0,) * len(LANE_FEATURES)
    try:
        pa, pb = make_behaviour(plain, "medium", 3), make_behaviour(lane, "medium", 3)
        oa, ob = plain.reset(11), lane.reset(11)
        pa.reset(oa)
        pb.reset(ob)
        extra = []
        while True:
            assert np.array_equal(oa, ob[: plain.info.obs_dim])
            act = np.asarray(pa.act(oa), dtype=np.float32)
            assert np.array_equal(act, np.asarray(pb.act(ob), dtype=np.float32))
            sa, sb = plain.step(act), lane.step(act)
            assert (sa.reward, sa.terminated, sa.truncated) == (sb.reward, sb.terminated, sb.truncated)
            oa, ob = sa.obs, sb.obs
            extra.append(ob[plain.info.obs_dim :])
            if sa.terminated or sa.truncated:
                break
        extra_a = np.array(extra)
        assert len(extra_a) > 20
        assert np.all(np.abs(extra_a[:, 0]) <= 2.0) and np.all(np.abs(extra_a[:, 1:]) <= 1.0)
        # a lane-following driver keeps near its lane's centre and heading most of the time
        assert np.median(np.abs(extra_a[:, 0])) < 0.6 and np.median(np.abs(extra_a[:, 1])) < 0.2
        # and the bend ahead is not always zero: the features carry the road's shape
        assert np.abs(extra_a[:, 2]).max() > 0.1
    finally:
        plain.close()
        lane.close()


# the scripted experts' mean speeds over 20 episodes (reset seeds 0..19): 7.85 m/s at the
# roundabout, 7.21 at the intersection; the reward must pay speed below them
_BELOW_EXPERT_SPEEDS = (0.0, 1.0, 2.5, 4.0, 5.5, 7.0)


def _rewards_at_speed(task: Any, speed: float, steps: int = 3) -> list[float]:
    """Reset, set the ego's speed, drive straight on at that speed (no acceleration, no
    steering: a plain Vehicle keeps its speed) and return the env's own rewards."""
    task.reset(0)
    rewards = []
    for _ in range(steps):
        task.env.vehicle.speed = speed
        step = task.step(np.zeros(2))
        assert not step.crashed and not step.terminated
        rewards.append(step.reward)
    return rewards


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_the_driving_reward_rises_with_speed_and_a_stopped_car_earns_less(name: str) -> None:
    task = make_task(name)
    try:
        per_speed = [float(np.mean(_rewards_at_speed(task, v))) for v in _BELOW_EXPERT_SPEEDS]
        # strictly rising below the expert's mean speed, by a visible step each time
        assert all(b - a > 0.02 for a, b in zip(per_speed, per_speed[1:], strict=False)), per_speed
        stopped, moving = per_speed[0], per_speed[-1]
        assert moving - stopped > 0.25, per_speed
        if name == "roundabout":
            limit = task.env.vehicle.lane.speed_limit
            assert limit == 20.0  # highway-env's lane default, on every lane of the scene
            # on_road * (1 - crashed) * (1 + 3 f) / 4, f = speed / limit in [0, 1]
            expected = [(1 + 3 * v / limit) / 4 for v in _BELOW_EXPERT_SPEEDS]
            np.testing.assert_allclose(per_speed, expected, atol=1e-6)
            # up to the limit, and not beyond it; reversing pays as standing still
            at_limit = _rewards_at_speed(task, limit)
            assert at_limit == pytest.approx([1.0] * 3)
            assert _rewards_at_speed(task, 30.0) == pytest.approx([1.0] * 3)
            assert _rewards_at_speed(task, -3.0) == pytest.approx([0.25] * 3)
        else:
            # 0.5 * speed / 9 m/s before arriving: standing still earns nothing
            np.testing.assert_allclose(per_speed, [0.5 * v / 9.0 for v in _BELOW_EXPERT_SPEEDS], atol=1e-6)
    finally:
        task.close()


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_a_crash_earns_nothing_whatever_the_speed(name: str) -> None:
    task = make_task(name)
    try:
        task.reset(0)
        ego = task.env.vehicle
        other = next(v for v in task.env.road.vehicles if v is not ego)
        other.position = ego.position + 2.0 * np.array([math.cos(ego.heading), math.sin(ego.heading)])
        other.heading = ego.heading
        other.speed = 0.0
        ego.speed = 15.0
        step = task.step(np.zeros(2))
        assert step.crashed and step.terminated and ego.crashed
        assert step.reward == 0.0
    finally:
        task.close()


@pytest.mark.parametrize(
    ("name", "quality"), [("roundabout", "expert"), ("roundabout", "medium"), ("roundabout", "random")]
)
def test_the_roundabout_reward_per_step_lies_in_0_1(name: str, quality: str) -> None:
    from higoc.envs.behaviour import make_behaviour

    task = make_task(name)
    try:
        agent = make_behaviour(task, quality, 0)
        rewards: list[float] = []
        driving: list[bool] = []  # on the road and not crashed after the step
        for seed in range(3):
            obs = task.reset(seed)
            agent.reset(obs)
            while True:
                step = task.step(np.asarray(agent.act(obs), dtype=np.float32))
                obs = step.obs
                rewards.append(step.reward)
                ego = task.env.vehicle
                driving.append(bool(ego.on_road) and not ego.crashed)
                if step.terminated or step.truncated:
                    break
        r, ok = np.array(rewards), np.array(driving)
        assert np.all((r >= 0.0) & (r <= 1.0))
        # a step on the road, uncrashed, pays at least the standstill's 1/4; any other nothing
        assert np.all(r[ok] >= 0.25 - 1e-9) and np.all(r[~ok] == 0.0)
        if quality == "random":
            assert not ok.all()  # the random driver crashes or leaves the road
    finally:
        task.close()


@pytest.mark.parametrize("observation", ["numpy", "highway-env"])
def test_the_intersection_drives_higocs_vehicles_found_by_their_dotted_path(observation: str) -> None:
    # highway-env resolves `other_vehicles_type` itself: the scene classes are module-level
    from higoc.envs import scenes

    expected = scenes.IntersectionIDMMemo if observation == "numpy" else scenes.IntersectionIDM
    task = make_task("intersection", observation)
    try:
        task.reset(0)
        others = [v for v in task.env.road.vehicles if v is not task.env.vehicle]
        assert others and all(type(v) is expected for v in others)
        assert type(task.env) is scenes.SCENES["intersection"]
    finally:
        task.close()
