"""The goal-reaching ant's task (gymnasium Ant-v5, real MuJoCo): its goals, its observation, its
reward for progress, its ends (arrival, flip, time), and that its ant is AntMaze's ant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from higoc.config import ANT_GOAL_TASK, TASKS
from higoc.envs import ant as antmod
from higoc.envs.ant import (
    ARRIVE_RADIUS_M,
    EPISODE_STEPS,
    GOAL_DISTANCE_M,
    GOAL_OBS_MAX_M,
    REACH_RADIUS_M,
    AntGoalTask,
    policy_observation,
    relative_goal,
)
from higoc.envs.tasks import make_task, task_info


@pytest.fixture(scope="module")
def task() -> AntGoalTask:
    t = make_task(ANT_GOAL_TASK)
    assert isinstance(t, AntGoalTask)
    yield t
    t.close()


def _quat_yaw(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def test_the_ant_goal_task_is_a_behaviour_task_no_config_names() -> None:
    assert ANT_GOAL_TASK not in TASKS and ANT_GOAL_TASK == antmod.ANT_GOAL_TASK
    info = task_info(ANT_GOAL_TASK)
    assert (info.kind, info.obs_dim, info.act_dim, info.max_episode_steps) == ("locomotion", 29, 8, EPISODE_STEPS)


def test_goals_lie_a_few_metres_away_in_every_direction(task: AntGoalTask) -> None:
    dists, angles = [], []
    for seed in range(200):
        obs = task.reset(seed)
        rel = task.goal - task.xy
        dists.append(float(np.hypot(*rel)))
        angles.append(math.atan2(rel[1], rel[0]))
        # the observation's goal is the same vector in the ant's heading frame
        assert float(np.hypot(*obs[27:])) == pytest.approx(dists[-1], rel=1e-4)
    lo, hi = GOAL_DISTANCE_M
    assert lo - 0.2 <= min(dists) and max(dists) <= hi + 0.2  # the reset noise moves the ant 0.1 m at most
    assert np.mean(dists) == pytest.approx((lo + hi) / 2, abs=0.3)
    counts, _ = np.histogram(angles, bins=4, range=(-math.pi, math.pi))
    assert counts.min() >= 30  # every quadrant, about 50 each
    # same seed, same goal and start; another seed, another goal
    a = task.reset(7).copy()
    goal = task.goal.copy()
    np.testing.assert_array_equal(a, task.reset(7))
    np.testing.assert_array_equal(goal, task.goal)
    task.reset(8)
    assert not np.allclose(goal, task.goal)


def test_the_goal_is_seen_in_the_ants_heading_frame() -> None:
    proprio = np.zeros(27)
    proprio[1:5] = _quat_yaw(math.pi / 2)  # facing +y
    ahead = relative_goal(proprio, np.array([1.0, 1.0]), np.array([1.0, 4.0]))  # 3 m along +y
    np.testing.assert_allclose(ahead, [3.0, 0.0], atol=1e-6)  # straight ahead
    proprio[1:5] = _quat_yaw(0.0)
    left = relative_goal(proprio, np.array([1.0, 1.0]), np.array([1.0, 4.0]))
    np.testing.assert_allclose(left, [0.0, 3.0], atol=1e-6)  # to its left
    far = relative_goal(proprio, np.zeros(2), np.array([30.0, 0.0]))
    np.testing.assert_allclose(far, [GOAL_OBS_MAX_M, 0.0], atol=1e-6)  # clipped, the direction kept
    obs = policy_observation(proprio, np.zeros(2), np.array([0.0, -2.0]))
    assert obs.dtype == np.float32 and obs.shape == (29,)
    np.testing.assert_allclose(obs[27:], [0.0, -2.0], atol=1e-6)


def test_the_reward_is_progress_towards_the_goal_and_arrival_ends_the_episode(task: AntGoalTask) -> None:
    task.reset(0)
    env = task.env
    qpos, qvel = env.data.qpos.copy(), np.zeros(env.model.nv)
    start = task.xy
    d0 = float(np.hypot(*(task.goal - start)))
    step = task.step(np.zeros(8))
    d1 = float(np.hypot(*(task.goal - task.xy)))
    assert step.reward == pytest.approx((d0 - d1) / antmod.STEP_PERIOD_S, rel=1e-6)
    assert not (step.terminated or step.truncated or step.crashed or step.success)
    # teleported 1.5 m from the goal (within the success bar, outside arrival): a success, going on
    unit = (task.goal - start) / d0
    qpos[:2] = task.goal - 1.5 * unit
    env.set_state(qpos, qvel)
    task._dist = 1.5
    step = task.step(np.zeros(8))
    assert step.success and not step.terminated and REACH_RADIUS_M > 1.4
    # moved 1.1 m back out: still a success (sticky), and the step paid minus its progress
    qpos[:2] = task.goal - 2.6 * unit
    env.set_state(qpos, qvel)
    before = task._dist
    step = task.step(np.zeros(8))
    assert step.success and step.reward < 0
    assert step.reward == pytest.approx((before - task._dist) / antmod.STEP_PERIOD_S, rel=1e-6)
    # at the goal: arrival ends the episode, reached
    qpos[:2] = task.goal - 0.3 * unit
    env.set_state(qpos, qvel)
    step = task.step(np.zeros(8))
    assert step.terminated and step.success and not step.crashed and ARRIVE_RADIUS_M >= 0.3


def test_a_flip_ends_the_episode_as_a_crash_and_no_success(task: AntGoalTask) -> None:
    task.reset(1)
    env = task.env
    qpos, qvel = env.data.qpos.copy(), np.zeros(env.model.nv)
    qpos[:2] = task.goal - np.array([1.0, 0.0])  # within the bar ...
    qpos[2] = 0.6
    qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # ... on its back (180 degrees about x)
    env.set_state(qpos, qvel)
    step = task.step(np.zeros(8))
    assert step.crashed and step.terminated and not step.success and not step.truncated


def test_an_episode_runs_out_at_its_step_limit(task: AntGoalTask) -> None:
    task.reset(2)
    steps = 0
    while True:
        step = task.step(np.zeros(8))  # lying still: no progress, no flip
        steps += 1
        if step.terminated or step.truncated:
            break
    assert steps == EPISODE_STEPS and step.truncated and not step.terminated and not step.success


def test_its_ant_is_antmazes_ant_a_step_from_the_same_state_is_the_same_step() -> None:
    """Ant-v5 as built here and the ant gymnasium-robotics' AntMaze wraps: the same model, frame
    skip and observation, so the policy trained on the plane walks the same in the maze."""
    plane, maze = make_task(ANT_GOAL_TASK), make_task("antmaze-medium")
    try:
        assert isinstance(plane, AntGoalTask)
        plane.reset(0)
        obs = maze.reset(0)
        inner = maze.env.ant_env
        assert plane.env.frame_skip == inner.frame_skip == 5 and plane.env.dt == inner.dt == 0.05
        assert plane.env.model.nq == inner.model.nq and plane.env.model.nu == inner.model.nu
        np.testing.assert_array_equal(plane.env.model.actuator_gear, inner.model.actuator_gear)
        rng = np.random.default_rng(0)
        qpos = inner.data.qpos.copy()
        qpos[:2] = maze.cell_center(maze.spec.start_cell)  # 2 m from every wall
        qvel = 0.1 * rng.standard_normal(inner.model.nv)
        for env in (plane.env, inner):
            env.set_state(qpos, qvel)
            env.data.qacc_warmstart[:] = 0.0  # the solver's warm start: each env's history
        for _ in range(20):  # 1 s: the legs reach no wall
            a = rng.uniform(-1, 1, 8)
            plane.env.step(a)
            maze.step(a)
            np.testing.assert_array_equal(plane.env.data.qpos, inner.data.qpos)
            np.testing.assert_array_equal(plane.env.data.qvel, inner.data.qvel)
            assert inner.data.ncon == plane.env.data.ncon  # the floor's contacts only
        assert maze.cell_of(inner.data.qpos[:2]) == maze.cell_of(obs[:2])
    finally:
        plane.close()
        maze.close()


def test_the_chained_task_commands_the_next_goal_on_arrival_and_runs_a_thousand_steps() -> None:
    from higoc.config import ANT_GOAL_CHAIN_TASK

    assert ANT_GOAL_CHAIN_TASK not in TASKS and ANT_GOAL_CHAIN_TASK == antmod.ANT_GOAL_CHAIN_TASK
    info = task_info(ANT_GOAL_CHAIN_TASK)
    assert (info.kind, info.obs_dim, info.max_episode_steps) == ("locomotion", 29, antmod.CHAIN_EPISODE_STEPS)
    chain = make_task(ANT_GOAL_CHAIN_TASK)
    single = make_task(ANT_GOAL_TASK)
    assert isinstance(chain, AntGoalTask) and isinstance(single, AntGoalTask)
    try:
        # the same seed: the same ant and the same first goal as the task of one goal an episode
        np.testing.assert_array_equal(chain.reset(3), single.reset(3))
        first = chain.goal.copy()
        env = chain.env
        qpos, qvel = env.data.qpos.copy(), np.zeros(env.model.nv)
        unit = (first - chain.xy) / np.hypot(*(first - chain.xy))
        qpos[:2] = first - 0.3 * unit  # arrived
        env.set_state(qpos, qvel)
        before = chain._dist
        step = chain.step(np.zeros(8))
        # paid for the progress onto the goal, then sent on: not ended, a new goal 3-7 m on,
        # seen in the observation, and a success so far
        after = float(np.hypot(*(first - chain.xy)))
        assert after <= ARRIVE_RADIUS_M
        assert step.reward == pytest.approx((before - after) / antmod.STEP_PERIOD_S, rel=1e-6)
        assert not (step.terminated or step.truncated) and step.success
        assert not np.allclose(chain.goal, first)
        assert GOAL_DISTANCE_M[0] - 0.01 <= np.hypot(*(chain.goal - chain.xy)) <= GOAL_DISTANCE_M[1] + 0.01
        np.testing.assert_allclose(step.obs[-2:], relative_goal(step.obs[:27], chain.xy, chain.goal), atol=1e-5)
        # progress is measured towards the new goal from here: no jump in the next step's reward
        step = chain.step(np.zeros(8))
        assert abs(step.reward) < 1.0
        # the single task ends there instead
        single.reset(3)
        single.env.set_state(qpos, qvel)
        assert single.step(np.zeros(8)).terminated
        # lying still it runs to 1,000 steps, a success that stays one
        steps = 2
        while not (step.terminated or step.truncated):
            step = chain.step(np.zeros(8))
            steps += 1
        assert steps == antmod.CHAIN_EPISODE_STEPS and step.truncated and step.success
    finally:
        chain.close()
        single.close()
