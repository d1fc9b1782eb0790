"""The navigation tasks: gymnasium-robotics PointMaze v3 (continuing_task=False, sparse reward)
behind the Task interface (higoc.envs.base; MAZES below names each maze's start and goal).

- ``pointmaze-umaze`` / ``-medium`` / ``-large``: fixed evaluation start and goal cells per
  maze (MAZES; the env adds its uniform +-0.25 cell noise to both, from the reset seed).
  Observation = concat(observation (x, y, vx, vy), desired_goal (gx, gy)): 6 dims, in maze
  units (1 unit = 1 cell), so the task goal is visible to a policy trained on these
  observations. The episode ends when the point is within 0.45 of the goal (success), as in
  D4RL's antmaze. Reward -1 per step, 0 on the step that reaches the goal: the return is
  minus the time to the goal (minus the step limit on failure). A 0/1 success reward would
  give every successful behaviour policy the same return (expert = medium), so the normalized
  score could not tell them apart; with this one it reads as "how much of the expert's
  speed-up over the random policy", and the success rate is reported beside it.
  d(s, g) weights xy only. ``MazeTask.reset(seed, start_cell)`` starts the same episode (the
  same goal) from another cell: undirected data (higoc.envs.undirected); evaluation never does.

gymnasium-robotics is imported when a `MazeTask` is built. `MazeBase` is what PointMaze and
AntMaze (higoc.envs.antmaze) share: the gymnasium-robotics maze env, its fixed start and goal
cells, and the cell graph the waypoint controllers plan on.
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from higoc.envs.base import Step, Task, TaskError, TaskFamily, TaskInfo


@dataclass(frozen=True)
class MazeSpec:
    env_id: str
    start_cell: tuple[int, int]
    goal_cell: tuple[int, int]
    max_episode_steps: int


# Start and goal in opposite corners, as D4RL's antmaze evaluation tasks; step limits about
# 2.5x the expert's path time (expert steps measured: see higoc.envs.behaviour).
MAZES: dict[str, MazeSpec] = {
    "pointmaze-umaze": MazeSpec("PointMaze_UMaze-v3", (3, 1), (1, 1), 300),
    "pointmaze-medium": MazeSpec("PointMaze_Medium-v3", (6, 1), (1, 6), 600),
    "pointmaze-large": MazeSpec("PointMaze_Large-v3", (7, 1), (1, 10), 800),
}

INFOS: dict[str, TaskInfo] = {
    name: TaskInfo(
        name=name,
        kind="maze",
        obs_dim=6,
        act_dim=2,
        step_period_s=0.01,
        max_episode_steps=spec.max_episode_steps,
        distance_weights=(1.0, 1.0, 0.0, 0.0, 0.0, 0.0),
        goal_dims=(4, 5),
    )
    for name, spec in MAZES.items()
}


def make_maze_env(env_id: str, **kwargs: Any) -> Any:
    """A gymnasium-robotics maze env (PointMaze or AntMaze), unwrapped: the time limit is ours,
    and gymnasium's checker wrappers cost more than a point's physics step."""
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    return gym.make(env_id, continuing_task=False, reset_target=False, **kwargs).unwrapped


class MazeBase(Task):
    """A gymnasium-robotics maze (its MazeEnv: PointMaze or AntMaze) with a fixed start and goal
    cell (``spec``), and the maze's geometry for waypoint controllers: cells, their centres, BFS
    paths. ``env`` is the raw env; subclasses say what a step and an observation are."""

    def __init__(self, info: TaskInfo, spec: MazeSpec, **env_kwargs: Any) -> None:
        super().__init__(info)
        self.observation = "gymnasium-robotics"
        self.spec = spec
        self.env: Any = make_maze_env(spec.env_id, **env_kwargs)
        self.maze = self.env.maze
        self.maze_map: list[list[int]] = [[1 if c == 1 else 0 for c in row] for row in self.maze.maze_map]
        self._options = {"reset_cell": np.array(spec.start_cell), "goal_cell": np.array(spec.goal_cell)}

    def reset(self, seed: int, start_cell: tuple[int, int] | None = None) -> np.ndarray:
        """The episode of ``seed``: the task's start cell, or ``start_cell`` (undirected data,
        higoc.envs.undirected). The goal is the task's either way, and the env draws its +-0.25
        cell noise for the goal before the start's, so a seed gives the same goal from any cell."""
        options = dict(self._options)
        if start_cell is not None:
            if self.maze_map[start_cell[0]][start_cell[1]] != 0:
                raise TaskError(f"start_cell: {start_cell} is a wall of {self.info.name}")
            options["reset_cell"] = np.array(start_cell)
        obs, _ = self.env.reset(seed=int(seed), options=options)
        self._t = 0
        return self._flat(obs)

    def _flat(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    # maze geometry, for the waypoint behaviour policies

    def cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        i, j = self.maze.cell_xy_to_rowcol(np.asarray(xy, dtype=np.float64))
        i = int(np.clip(i, 0, len(self.maze_map) - 1))
        j = int(np.clip(j, 0, len(self.maze_map[0]) - 1))
        return i, j

    def cell_center(self, cell: tuple[int, int]) -> np.ndarray:
        return np.asarray(self.maze.cell_rowcol_to_xy(np.array(cell)), dtype=np.float64)

    def free_cells(self) -> list[tuple[int, int]]:
        return [(i, j) for i, row in enumerate(self.maze_map) for j, c in enumerate(row) if c == 0]

    def shortest_path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
        """BFS over free cells (4-neighbour), start and goal included; [] if unreachable."""
        rows, cols = len(self.maze_map), len(self.maze_map[0])
        prev: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
        queue = deque([start])
        while queue:
            c = queue.popleft()
            if c == goal:
                break
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                n = (c[0] + di, c[1] + dj)
                if 0 <= n[0] < rows and 0 <= n[1] < cols and self.maze_map[n[0]][n[1]] == 0 and n not in prev:
                    prev[n] = c
                    queue.append(n)
        if goal not in prev:
            return []
        path = [goal]
        while (p := prev[path[-1]]) is not None:
            path.append(p)
        return path[::-1]

    def close(self) -> None:
        self.env.close()


class MazeTask(MazeBase):
    """A gymnasium-robotics PointMaze with a fixed start and goal (``env`` is the raw env)."""

    def __init__(self, name: str) -> None:
        super().__init__(INFOS[name], MAZES[name])

    def step(self, action: np.ndarray) -> Step:
        a = self._check_action(action)  # PointMaze's action space is already [-1, 1]^2
        obs, _, terminated, _, info = self.env.step(a)
        self._t += 1
        success = bool(info.get("success", False))
        terminated = bool(terminated)
        reward = 0.0 if success else -1.0
        truncated = (not terminated) and self._t >= self.info.max_episode_steps
        return Step(
            obs=self._flat(obs),
            reward=float(reward),
            terminated=terminated,
            truncated=truncated,
            crashed=False,
            success=success,
        )

    def _flat(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        # (x, y, vx, vy) ++ (gx, gy): (6,)
        out = np.empty(6, dtype=np.float32)
        out[:4] = obs["observation"]
        out[4:] = obs["desired_goal"]
        return out


FAMILY = TaskFamily(infos=INFOS, make=lambda name, observation: MazeTask(name))
