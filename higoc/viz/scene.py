"""What a picture of a task shows, read from observations: the agent's (ego's) position, the
goal's, and the scene's fixed geometry (a maze's walls, a road network's lanes).

Observations are higoc.envs.tasks' flat vectors: a maze's (x, y, vx, vy, gx, gy); a driving
task's rows of (presence, x, y, vx, vy, cos_h, sin_h), the ego's row first in world
coordinates, the others relative to it, x and y scaled by 1/100 m (the observation's
features_range).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from higoc.envs.driving import DrivingTask
from higoc.envs.mazes import MazeBase
from higoc.envs.tasks import Task, task_info

DRIVING_POSITION_SCALE = 100.0  # m per unit of an observation's x, y (features_range [-100, 100])
_ROW = 7  # features per vehicle row


def positions(task: str, obs: np.ndarray) -> np.ndarray:
    """The agent's x, y in metres (world frame) of observations (..., obs_dim) -> (..., 2)."""
    obs = np.asarray(obs, dtype=np.float64)
    if task_info(task).kind in ("maze", "antmaze"):
        return obs[..., 0:2]
    return obs[..., 1:3] * DRIVING_POSITION_SCALE


def with_position(task: str, obs: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Copies of ``obs`` (obs_dim,) with the agent's x, y set to each of ``xy`` (..., 2) -> (..., obs_dim)."""
    xy = np.asarray(xy, dtype=np.float64)
    out = np.broadcast_to(np.asarray(obs, dtype=np.float32), (*xy.shape[:-1], obs.shape[-1])).copy()
    if task_info(task).kind in ("maze", "antmaze"):
        out[..., 0:2] = xy
    else:
        out[..., 1:3] = xy / DRIVING_POSITION_SCALE
    return out


def others(task: str, obs: np.ndarray) -> np.ndarray:
    """A driving observation's other vehicles present: world x, y (n, 2); none in a maze."""
    if task_info(task).kind in ("maze", "antmaze"):
        return np.zeros((0, 2))
    rows = np.asarray(obs, dtype=np.float64)[: (len(obs) // _ROW) * _ROW].reshape(-1, _ROW)
    rows = rows[: task_vehicles(task)]
    ego = rows[0, 1:3]
    present = rows[1:, 0] > 0.5
    return (rows[1:][present, 1:3] + ego) * DRIVING_POSITION_SCALE


def task_vehicles(task: str) -> int:
    info = task_info(task)
    return (info.obs_dim - (3 if info.lane_features else 0)) // _ROW


@dataclass(frozen=True)
class MazeLayout:
    """A maze's walls: cell (i, j) is a wall where walls[i][j]; cells are ``cell`` m wide,
    row 0 at the top (largest y), as gymnasium-robotics lays them out."""

    walls: np.ndarray  # (rows, cols) bool
    cell: float
    x_min: float
    y_max: float

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """x_min, x_max, y_min, y_max in metres."""
        rows, cols = self.walls.shape
        return self.x_min, self.x_min + cols * self.cell, self.y_max - rows * self.cell, self.y_max

    def free_cell_centers(self) -> np.ndarray:
        i, j = np.nonzero(~self.walls)
        return np.stack([self.x_min + (j + 0.5) * self.cell, self.y_max - (i + 0.5) * self.cell], -1)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """Whether each point (..., 2) lies in a free cell."""
        xy = np.asarray(xy, dtype=np.float64)
        rows, cols = self.walls.shape
        j = np.clip(np.floor((xy[..., 0] - self.x_min) / self.cell).astype(int), 0, cols - 1)
        i = np.clip(np.floor((self.y_max - xy[..., 1]) / self.cell).astype(int), 0, rows - 1)
        return ~self.walls[i, j]


def maze_layout(env: Task) -> MazeLayout:
    assert isinstance(env, MazeBase)
    walls = np.asarray(env.maze_map, dtype=bool)
    cell = float(env.maze.maze_size_scaling)
    center = env.cell_center((0, 0))  # row 0, col 0
    return MazeLayout(walls, cell, float(center[0] - cell / 2), float(center[1] + cell / 2))


def lane_polylines(env: Task, spacing_m: float = 2.0) -> list[np.ndarray]:
    """The centre line of every lane of a driving task's road network, each (n, 2) world x, y."""
    assert isinstance(env, DrivingTask)
    lines = []
    graph = env.env.unwrapped.road.network.graph
    for starts in graph.values():
        for lanes in starts.values():
            for lane in lanes:
                s = np.linspace(0.0, float(lane.length), max(int(lane.length / spacing_m), 2))
                lines.append(np.array([lane.position(float(x), 0.0) for x in s]))
    return lines
