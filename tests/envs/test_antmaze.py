"""The AntMaze tasks on the real gymnasium-robotics AntMaze (MuJoCo): D4RL's maps, start and goal,
the observation's layout, the sparse reward and its ends, success where the ant stands."""

from __future__ import annotations

import numpy as np
import pytest

from higoc.config import TASKS
from higoc.envs.antmaze import ANTMAZES, CELL_M, AntMazeTask
from higoc.envs.tasks import make_task, task_info

R, G = "R", "G"
# D4RL's evaluation maps (d4rl/locomotion/maze_env.py: U_MAZE_TEST, BIG_MAZE_TEST,
# HARDEST_MAZE_TEST): R the start, G the goal
D4RL_MAPS: dict[str, list[list[object]]] = {
    "antmaze-umaze": [
        [1, 1, 1, 1, 1],
        [1, R, 0, 0, 1],
        [1, 1, 1, 0, 1],
        [1, G, 0, 0, 1],
        [1, 1, 1, 1, 1],
    ],
    "antmaze-medium": [
        [1, 1, 1, 1, 1, 1, 1, 1],
        [1, R, 0, 1, 1, 0, 0, 1],
        [1, 0, 0, 1, 0, 0, 0, 1],
        [1, 1, 0, 0, 0, 1, 1, 1],
        [1, 0, 0, 1, 0, 0, 0, 1],
        [1, 0, 1, 0, 0, 1, 0, 1],
        [1, 0, 0, 0, 1, 0, G, 1],
        [1, 1, 1, 1, 1, 1, 1, 1],
    ],
    "antmaze-large": [
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
        [1, R, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
        [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
        [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
        [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
        [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
        [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
        [1, 0, 0, 1, 0, 0, 0, 1, 0, G, 0, 1],
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    ],
}


def _cell(m: list[list[object]], mark: str) -> tuple[int, int]:
    return next((i, j) for i, row in enumerate(m) for j, c in enumerate(row) if c == mark)


@pytest.fixture(scope="module", params=sorted(ANTMAZES))
def task(request: pytest.FixtureRequest) -> AntMazeTask:
    t = make_task(request.param)
    assert isinstance(t, AntMazeTask)
    yield t
    t.close()


def test_the_antmaze_tasks_are_config_tasks_of_their_own_kind() -> None:
    assert {n for n, k in TASKS.items() if k == "antmaze"} == set(ANTMAZES) == set(D4RL_MAPS)


def test_d4rls_maps_start_and_goal(task: AntMazeTask) -> None:
    d4rl = D4RL_MAPS[task.info.name]
    assert task.maze_map == [[1 if c == 1 else 0 for c in row] for row in d4rl]
    assert task.spec.start_cell == _cell(d4rl, R) and task.spec.goal_cell == _cell(d4rl, G)
    assert task.maze.maze_size_scaling == CELL_M
    info = task_info(task.info.name)
    assert (info.obs_dim, info.act_dim, info.step_period_s) == (31, 8, 0.05)
    assert info.max_episode_steps == (700 if task.info.name == "antmaze-umaze" else 1000)  # D4RL's


def test_reset_lays_out_position_ant_and_goal(task: AntMazeTask) -> None:
    obs = task.reset(3)
    ant = task.env.ant_env
    assert obs.dtype == np.float32 and obs.shape == (31,)
    np.testing.assert_allclose(obs[:2], ant.data.qpos[:2], rtol=1e-6)  # the torso's x, y
    np.testing.assert_allclose(obs[2:15], ant.data.qpos[2:], rtol=1e-6)  # z, quaternion, joints
    np.testing.assert_allclose(obs[15:29], ant.data.qvel, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(obs[29:], task.env.goal, rtol=1e-6)
    # the start and the goal in D4RL's cells, within the env's +-0.25 cell noise of their centres
    start, goal = task.cell_center(task.spec.start_cell), task.cell_center(task.spec.goal_cell)
    assert np.all(np.abs(obs[:2] - start) <= 0.25 * CELL_M + 1e-6)
    assert np.all(np.abs(obs[29:] - goal) <= 0.25 * CELL_M + 1e-6)
    assert task.cell_of(obs[:2]) == task.spec.start_cell and task.cell_of(obs[29:]) == task.spec.goal_cell
    # same seed, same episode; another seed, another start
    again = task.reset(3)
    np.testing.assert_array_equal(obs, again)
    assert not np.array_equal(obs[:2], task.reset(4)[:2])
    # d(s, g) on x, y only, in maze cells
    g = obs.copy()
    g[0] += 3 * CELL_M
    g[1] += 4 * CELL_M
    g[2:] += 5.0
    assert task.distance(obs, g) == pytest.approx(5.0, rel=1e-6)


def test_the_ant_teleported_to_the_goal_succeeds_and_far_away_does_not(task: AntMazeTask) -> None:
    obs = task.reset(0)
    ant = task.env.ant_env
    qpos, qvel = ant.data.qpos.copy(), np.zeros_like(ant.data.qvel)
    # far: where it started, walking nowhere
    step = task.step(np.zeros(8))
    assert (step.reward, step.success, step.terminated, step.truncated) == (0.0, False, False, False)
    # 0.2 m beside the goal (within the env's 0.45 m), through MuJoCo's own state
    qpos[:2] = obs[29:] + np.array([0.2, 0.0])
    there = task.set_ant_state(qpos, qvel)
    np.testing.assert_allclose(there[:2], qpos[:2], rtol=1e-6)
    step = task.step(np.zeros(8))
    assert (step.reward, step.success, step.terminated, step.truncated) == (1.0, True, True, False)
    assert not step.crashed
    # a cell away from the goal is no success
    task.reset(0)
    qpos[:2] = obs[29:] + np.array([0.0, 1.5])
    task.set_ant_state(qpos, qvel)
    step = task.step(np.zeros(8))
    assert (step.reward, step.success, step.terminated) == (0.0, False, False)


def test_an_episode_without_the_goal_ends_at_the_step_limit_with_return_0() -> None:
    task = make_task("antmaze-umaze")
    try:
        task.reset(1)
        rng = np.random.default_rng(0)
        ret, steps = 0.0, 0
        while True:
            step = task.step(rng.uniform(-1, 1, 8))
            ret += step.reward
            steps += 1
            if step.terminated or step.truncated:
                break
        # the random ant does not cross the U (8 m and two turns) in 35 s
        assert step.truncated and not step.terminated and not step.success
        assert steps == task.info.max_episode_steps == 700 and ret == 0.0
    finally:
        task.close()


def test_a_start_cell_other_than_the_tasks_keeps_the_goal() -> None:
    task = make_task("antmaze-medium")
    try:
        a = task.reset(5)
        b = task.reset(5, start_cell=(4, 5))
        np.testing.assert_array_equal(a[29:], b[29:])
        assert task.cell_of(b[:2]) == (4, 5)
        with pytest.raises(ValueError, match="start_cell: \\(0, 0\\) is a wall"):
            task.reset(5, start_cell=(0, 0))
    finally:
        task.close()


def test_the_pictures_read_an_antmazes_walls_in_metres(task: AntMazeTask) -> None:
    from higoc.viz import scene

    layout = scene.maze_layout(task)
    assert layout.cell == CELL_M
    rows, cols = np.asarray(task.maze_map).shape
    x0, x1, y0, y1 = layout.extent
    assert (x1 - x0, y1 - y0) == (cols * CELL_M, rows * CELL_M)
    centres = layout.free_cell_centers()
    assert len(centres) == len(task.free_cells()) and layout.is_free(centres).all()
    obs = task.reset(0)
    np.testing.assert_allclose(scene.positions(task.info.name, obs), obs[:2])
    assert not layout.is_free(task.cell_center((0, 0)))
