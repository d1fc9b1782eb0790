"""The task interface and registry: each name in higoc.config.TASKS, its static facts
(`TaskInfo`) and the environment `make_task` builds for it, all behind one interface.

Datasets, training and evaluation see only `Task` (flat float32 observations, actions in
[-1, 1]^act_dim, a distance d(s, g) for the TDM reward, collision and success flags), so the
algorithms never touch highway-env or gymnasium-robotics directly. The environments behind it:

- driving (highway-env's roundabout and intersection, continuous acceleration + steering at
  10 Hz, a 0.1 s step as in the paper): higoc.envs.driving, whose scenes are
  higoc.envs.scenes;
- navigation (gymnasium-robotics PointMaze UMaze, Medium, Large): higoc.envs.mazes.

Their observations, rewards, distances and ends are described (and measured) there. This
module imports neither simulator: reading a task's facts needs no environment.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from higoc.config import TASKS, TaskKind


@dataclass(frozen=True)
class TaskInfo:
    """Static facts about a task (no environment needed to read them)."""

    name: str
    kind: TaskKind
    obs_dim: int
    act_dim: int  # actions always in [-1, 1]^act_dim
    step_period_s: float  # seconds of simulated time per env step
    max_episode_steps: int
    distance_weights: tuple[float, ...]  # len obs_dim; d(s, g) = ||w * (s - g)||_2
    scene: str = ""  # the simulator scene it runs (a variant shares its scene); "" = name
    lane_features: bool = False  # the ego's lane-relative features appended (LANE_FEATURES)

    def __post_init__(self) -> None:
        if not self.scene:
            object.__setattr__(self, "scene", self.name)


@dataclass
class Step:
    """One env step as the rest of higoc sees it."""

    obs: np.ndarray  # float32 (obs_dim,)
    reward: float
    terminated: bool  # the MDP ended (crash, or a maze goal reached): no bootstrap
    truncated: bool  # time limit
    crashed: bool  # a collision, or leaving the road (which the driving tasks count as one)
    success: bool
    off_road: bool = False  # the crash was leaving the road (driving; never in a maze)


class TaskError(ValueError):
    """An unknown task name or an action of the wrong shape."""


# ------------------------------------------------------------------------------------------
# static task facts

DRIVING_FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
N_FEATURES = len(DRIVING_FEATURES)
# appended after the vehicle rows by the "-lane" variants: the ego's lateral offset from its
# lane's centre (by the lane's half width, clipped to [-2, 2]), the sine of its heading
# against the lane's, and the sine of the lane's heading 10 m ahead against the ego's (the
# bend to come). In the plain scenes a policy must infer all three from x, y scaled by 100 m.
LANE_FEATURES = ("lat_off", "sin_heading_off", "sin_bend_10m")
ROUNDABOUT_VEHICLES = 5
INTERSECTION_VEHICLES = 8
POLICY_HZ = 10


def _driving_weights(vehicles: int, speed_range: float, extra: int = 0) -> tuple[float, ...]:
    """Weights on the ego row's x, y (normalised by 100 m) and vx, vy (by ``speed_range``)
    such that d = 1 means 10 m off in position or 5 m/s off in velocity: the same order as
    the per-step env reward (0..1), so beta = 1 weighs goal reaching and driving alike.
    ``extra`` appended features (LANE_FEATURES) weigh 0."""
    w = np.zeros(vehicles * N_FEATURES + extra)
    w[1:3] = 100.0 / 10.0
    w[3:5] = speed_range / 5.0
    return tuple(float(v) for v in w)


def _maze_weights() -> tuple[float, ...]:
    return (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)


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

_INFOS: dict[str, TaskInfo] = {
    "roundabout": TaskInfo(
        name="roundabout",
        kind="driving",
        obs_dim=ROUNDABOUT_VEHICLES * N_FEATURES,
        act_dim=2,
        step_period_s=1.0 / POLICY_HZ,
        max_episode_steps=11 * POLICY_HZ,
        distance_weights=_driving_weights(ROUNDABOUT_VEHICLES, 15.0),
    ),
    # the same scene, episodes and behaviour policies as "roundabout", with LANE_FEATURES
    "roundabout-lane": TaskInfo(
        name="roundabout-lane",
        kind="driving",
        obs_dim=ROUNDABOUT_VEHICLES * N_FEATURES + len(LANE_FEATURES),
        act_dim=2,
        step_period_s=1.0 / POLICY_HZ,
        max_episode_steps=11 * POLICY_HZ,
        distance_weights=_driving_weights(ROUNDABOUT_VEHICLES, 15.0, len(LANE_FEATURES)),
        scene="roundabout",
        lane_features=True,
    ),
    "intersection": TaskInfo(
        name="intersection",
        kind="driving",
        obs_dim=INTERSECTION_VEHICLES * N_FEATURES,
        act_dim=2,
        step_period_s=1.0 / POLICY_HZ,
        max_episode_steps=20 * POLICY_HZ,
        distance_weights=_driving_weights(INTERSECTION_VEHICLES, 20.0),
    ),
    **{
        name: TaskInfo(
            name=name,
            kind="maze",
            obs_dim=6,
            act_dim=2,
            step_period_s=0.01,
            max_episode_steps=spec.max_episode_steps,
            distance_weights=_maze_weights(),
        )
        for name, spec in MAZES.items()
    },
}
assert set(_INFOS) == set(TASKS), "higoc.config.TASKS and higoc.envs.tasks disagree"


def task_info(name: str) -> TaskInfo:
    """Static facts of a task; raises TaskError naming the known tasks."""
    try:
        return _INFOS[name]
    except KeyError:
        raise TaskError(f"task: unknown task {name!r}; known tasks: {', '.join(sorted(_INFOS))}") from None


def weighted_distance(s: np.ndarray, g: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The task metric d(s, g) = ||w * (s - g)||_2 over the last axis (paper 4.A: "a distance
    function specified in tasks"; the weights pick the dimensions that count, xy in a maze):
    (..., obs_dim) -> (...). The one definition: tasks and the goal sampler both call it."""
    diff = (np.asarray(s, dtype=np.float32) - np.asarray(g, dtype=np.float32)) * weights
    return np.sqrt(np.sum(diff * diff, axis=-1))


# ------------------------------------------------------------------------------------------
# the Task interface


class Task:
    """A task: reset(seed) -> obs, step(action) -> Step. Same seed, same episode."""

    info: TaskInfo
    env: Any  # the underlying environment (highway-env scene, unwrapped PointMaze)
    observation: str  # the code that computes observations (higoc.envs.driving.observation_impl)

    def __init__(self, info: TaskInfo) -> None:
        self.info = info
        self._weights = np.asarray(info.distance_weights, dtype=np.float32)
        self._t = 0

    def reset(self, seed: int) -> np.ndarray:
        raise NotImplementedError

    def step(self, action: np.ndarray) -> Step:
        raise NotImplementedError

    def distance(self, s: np.ndarray, g: np.ndarray) -> np.ndarray:
        return weighted_distance(s, g, self._weights)

    def close(self) -> None:
        pass

    def _check_action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action)
        if a.dtype.kind != "f":
            a = a.astype(np.float64)
        if a.shape != (self.info.act_dim,):
            if a.size != self.info.act_dim:
                raise TaskError(f"action: expected shape ({self.info.act_dim},), got {np.shape(action)}")
            a = a.reshape(-1)
        # plain-float checks: numpy's isfinite/clip cost more than a maze step's physics
        values = a.tolist()
        for v in values:
            if not -1.0 <= v <= 1.0:  # NaN fails this too
                break
        else:
            return a
        if not all(math.isfinite(v) for v in values):
            raise TaskError(f"action: must be finite, got {values}")
        return np.clip(a, -1.0, 1.0)

    def __enter__(self) -> Task:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_task(name: str, observation: str | None = None) -> Task:
    """Build a fresh task by name (one of higoc.config.TASKS). ``observation`` picks a driving
    task's observation code (see `higoc.envs.driving.observation_impl`); mazes have one. The
    simulator is imported here, on first use, so reading the registry stays cheap."""
    info = task_info(name)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    if info.kind == "driving":
        from higoc.envs.driving import DrivingTask

        return DrivingTask(name, observation)
    from higoc.envs.mazes import MazeTask

    return MazeTask(name)
