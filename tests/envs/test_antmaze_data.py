"""AntMaze data D4RL's way (higoc.envs.antmaze_data) on the real AntMaze (MuJoCo): the BFS waypoint
follower reaches the cells it is commanded to, with a low-level policy of known behaviour in
place of the trained ant (the one test double: it walks the torso straight at the waypoint it
is shown, through MuJoCo's state); diverse and play never start at the task's start, play never
commands its goal, directed goes from the start to the goal; and a dataset survives its file."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from higoc.data.datasets import collect_antmaze_dataset, load_dataset, save_dataset
from higoc.envs.ant import yaw
from higoc.envs.antmaze import AntMazeTask
from higoc.envs.antmaze_data import COMMAND_RADIUS_M, AntWaypointAgent, make_ant_undirected
from higoc.envs.tasks import make_task
from higoc.envs.undirected import PLAY_GOALS, within

SPEED_M_PER_STEP = 0.15  # 3 m/s: a quick ant


def straight_walker(task: AntMazeTask) -> Callable[[np.ndarray], np.ndarray]:
    """A stand-in goal-reaching policy of known behaviour: it reads the waypoint from its 29-d
    observation (the goal in the ant's heading frame, as the trained ant sees it), turns it back
    into the world frame, and moves the torso SPEED_M_PER_STEP straight towards it (standing
    still), setting MuJoCo's state; its action is zero torque. So where the data's ant goes is
    the follower's doing alone."""
    ant = task.env.ant_env

    def policy(obs: np.ndarray) -> np.ndarray:
        assert obs.shape == (29,)
        h = yaw(obs[1:5])
        fx, fy = float(obs[27]), float(obs[28])
        world = np.array([math.cos(h) * fx - math.sin(h) * fy, math.sin(h) * fx + math.cos(h) * fy])
        dist = float(np.hypot(*world))
        qpos = ant.data.qpos.copy()
        if dist > 1e-9:
            qpos[:2] += world / dist * min(SPEED_M_PER_STEP, dist)
        ant.set_state(qpos, np.zeros(ant.model.nv))
        return np.zeros(8)

    return policy


def _length(task: AntMazeTask, path: list[tuple[int, int]]) -> float:
    """Metres from cell centre to cell centre along ``path``."""
    return sum(
        float(np.hypot(*(task.cell_center(a) - task.cell_center(b)))) for a, b in zip(path, path[1:], strict=False)
    )


@pytest.fixture(scope="module")
def medium() -> AntMazeTask:
    t = make_task("antmaze-medium")
    assert isinstance(t, AntMazeTask)
    yield t
    t.close()


def test_the_follower_walks_the_bfs_path_to_a_commanded_cell(medium: AntMazeTask) -> None:
    task = medium
    goal = (6, 6)  # from (1, 1): the far corner, 11 cells along the corridors with 6 turns
    agent = AntWaypointAgent(
        task, straight_walker(task), np.random.default_rng(0), [goal], goal_timeout=10_000, noise_std=0
    )
    obs = task.reset(0)  # the task's start (1, 1)
    agent.reset(obs)
    assert agent.commanded == [goal]
    path = task.shortest_path((1, 1), goal)
    assert len(path) == 11
    visited = [task.cell_of(obs[:2])]
    for t in range(2000):
        obs = task.step(agent.act(obs)).obs
        here = task.cell_of(obs[:2])
        assert task.maze_map[here[0]][here[1]] == 0, f"in a wall at step {t}"
        if here != visited[-1]:
            visited.append(here)
        if float(np.hypot(*(obs[:2] - agent.goal_point))) <= COMMAND_RADIUS_M:
            break
    else:
        pytest.fail(f"not reached in 2000 steps; visited {visited}")
    # through exactly the BFS path's cells, in order, and within a step of its length's walk
    assert visited == path
    assert task.cell_of(agent.goal_point) == goal
    length = _length(task, path)
    assert t < 1.3 * length / SPEED_M_PER_STEP
    # reached: the next step commands another goal (the only one there is, anew)
    agent.act(obs)
    assert agent.commanded == [goal, goal]


def test_diverse_and_play_never_start_at_the_tasks_start(medium: AntMazeTask) -> None:
    task = medium
    for behaviour in ("diverse", "play"):
        runner, _ = make_ant_undirected(task, behaviour, straight_walker(task), 0)
        assert task.spec.start_cell not in runner.starts
        assert all(not within(c, task.spec.start_cell) for c in runner.starts)
        starts = set()
        for seed in range(60):
            obs = runner.reset(seed)
            cell = task.cell_of(obs[:2])
            starts.add(cell)
            assert not within(cell, task.spec.start_cell), (behaviour, seed, cell)
            # the task's own goal in the observation, whatever the start
            assert task.cell_of(obs[29:]) == task.spec.goal_cell
        assert len(starts) >= 8  # spread over the maze


def test_play_commands_only_its_hand_picked_cells_never_the_goal(medium: AntMazeTask) -> None:
    task = medium
    runner, agent = make_ant_undirected(task, "play", straight_walker(task), 3, episode_steps=600)
    assert task.spec.goal_cell not in PLAY_GOALS["antmaze-medium"]
    for seed in range(3):
        obs = runner.reset(seed)
        agent.reset(obs)
        for _ in range(runner.info.max_episode_steps):
            step = runner.step(agent.act(obs))
            obs = step.obs
            assert not step.terminated
        assert step.truncated
    assert len(agent.commanded) >= 8  # reached one after another
    assert set(agent.commanded) <= set(PLAY_GOALS["antmaze-medium"])
    assert task.spec.goal_cell not in agent.commanded
    assert len(set(agent.commanded)) == len(PLAY_GOALS["antmaze-medium"])
    # diverse commands every kind of free cell, the goal's among them by chance
    _, diverse = make_ant_undirected(task, "diverse", straight_walker(task), 0)
    assert diverse.goals == task.free_cells()


def test_directed_goes_from_the_tasks_start_to_its_goal_and_stays() -> None:
    task = make_task("antmaze-umaze")
    try:
        runner, agent = make_ant_undirected(task, "directed", straight_walker(task), 0, episode_steps=400)
        obs = runner.reset(5)
        assert task.cell_of(obs[:2]) == task.spec.start_cell
        agent.reset(obs)
        np.testing.assert_allclose(agent.goal_point, obs[29:], rtol=1e-6)  # the task's own goal point
        rewards = []
        for _ in range(runner.info.max_episode_steps):
            step = runner.step(agent.act(obs))
            obs = step.obs
            rewards.append(step.reward)
        assert set(agent.commanded) == {task.spec.goal_cell}
        path = task.shortest_path(task.spec.start_cell, task.spec.goal_cell)  # round the U: 6 cells
        length = _length(task, path)
        first = rewards.index(1.0)  # reached, at about the walker's pace round the U
        assert len(path) == 7 and first < 1.3 * length / SPEED_M_PER_STEP
        assert step.success and not step.terminated
        assert np.mean(rewards[first:]) > 0.9  # it stays at the goal
    finally:
        task.close()


def test_an_antmaze_dataset_round_trips_and_its_header_says_what_it_covers(tmp_path: Path) -> None:
    task = make_task("antmaze-umaze")
    assert isinstance(task, AntMazeTask)
    try:
        ds = collect_antmaze_dataset(
            task, "play", straight_walker(task), 3, 0, episode_steps=300, source={"ant": "stub"}
        )
    finally:
        task.close()
    path = tmp_path / "play.npz"
    save_dataset(ds, path)
    back = load_dataset(path)
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "collisions"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name))
    np.testing.assert_array_equal(back.episode_starts, [0, 300, 600, 900])
    assert back.meta == ds.meta
    m = back.meta
    assert (m.task, m.quality, m.behaviour_source, m.episodes, m.transitions) == (
        "antmaze-umaze",
        "expert",
        "play",
        3,
        900,
    )
    assert (m.random_return, m.expert_return, m.reference_episodes) == (0.0, 1.0, 0)  # D4RL's references
    assert m.behaviour.startswith("play: goal-reaching ant")
    assert not back.terminals.any() and back.timeouts.sum() == 3  # 1 timeout per trajectory, no terminal
    # the task's sparse reward: 1 exactly on the steps that end within 0.45 m of its goal
    goal_dist = np.hypot(*(back.next_observations[:, :2] - back.next_observations[:, 29:]).T)
    np.testing.assert_array_equal(back.rewards == 1.0, goal_dist <= 0.45)
    assert set(np.unique(back.rewards)) <= {0.0, 1.0}
    # the header: no start within a cell of the task's, play never commands the goal, how much
    # of the maze and how often the goal were passed
    assert m.start_near_start_fraction == 0.0
    assert m.source["ant"] == "stub" and m.source["kind"] == "ant-waypoints"
    assert m.source["commanded_task_goal_share"] == 0.0 and m.source["commanded"] >= 6
    assert 0.3 < m.source["free_area_share"] <= 1.0
    assert m.goal_reached_fraction == pytest.approx(
        np.mean([back.rewards[a:b].max() for a, b in [(0, 300), (300, 600), (600, 900)]])
    )
    assert m.source["goal_step_share"] == pytest.approx(float(np.mean(back.rewards)))
    # the ant on its back, by the ant task's own test on the proprioceptive part (obs 2:29)
    from higoc.envs.ant import flipped

    on_back = np.array([flipped(o[2:29]) for o in back.observations])
    assert m.source["flipped_step_share"] == pytest.approx(float(on_back.mean()))
    per_trajectory = [on_back[a:b].any() for a, b in [(0, 300), (300, 600), (600, 900)]]
    assert m.source["flipped_trajectory_share"] == pytest.approx(float(np.mean(per_trajectory)))
    refs = m.references()
    assert "ref_max_score" in refs["expert"] and "ref_min_score" in refs["random"]
    # `higoc data inspect` reads it: the maze's free area in cells, D4RL's references
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(repo), "MUJOCO_GL": "egl"}
    out = subprocess.run(
        [sys.executable, "-m", "workers.cli", "data", "inspect", str(path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "maze cells' area" in out.stdout and "of the maze's 7 free cells" in out.stdout
    assert "ref_max_score" in out.stdout and "ref_min_score" in out.stdout
