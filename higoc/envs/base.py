"""The task interface every task family implements, and what a family hands the registry.

`Task` (reset(seed) -> obs, step(action) -> `Step`), its static facts `TaskInfo`, the metric
`weighted_distance` and `TaskError` live here, below both the registry (higoc.envs.tasks) and
the families (higoc.envs.driving, higoc.envs.mazes, higoc.envs.antmaze, higoc.envs.ant). A
family module describes its tasks with a `TaskFamily` (the TaskInfo of each name and a
function that builds one) and imports nothing of the registry; the registry imports the
families and gathers their TaskFamily values. One way only (pyproject's import contract
"the task registry meets the task families one way").

Imports numpy only: no simulator, no other higoc module.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

# the config's task kinds (higoc.config.TaskKind) and the behaviour-only kind of the ant's SAC task
Kind = Literal["driving", "maze", "antmaze", "locomotion"]


@dataclass(frozen=True)
class TaskInfo:
    """Static facts about a task (no environment needed to read them)."""

    name: str
    kind: Kind
    obs_dim: int
    act_dim: int  # actions always in [-1, 1]^act_dim
    step_period_s: float  # seconds of simulated time per env step
    max_episode_steps: int
    distance_weights: tuple[float, ...]  # len obs_dim; d(s, g) = ||w * (s - g)||_2
    scene: str = ""  # the simulator scene it runs (a variant shares its scene); "" = name
    lane_features: bool = False  # the ego's lane-relative features appended (driving.LANE_FEATURES)
    # the observation's dimensions that hold the commanded goal's position (a maze's desired
    # goal), in the order of the position dimensions distance_weights picks; () = no goal in it
    goal_dims: tuple[int, ...] = ()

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
    crashed: bool  # a collision, leaving the road (driving), or the ant flipping over (ant-goal)
    success: bool
    off_road: bool = False  # the crash was leaving the road (driving; never in a maze)


class TaskError(ValueError):
    """An unknown task name or an action of the wrong shape."""


def weighted_distance(s: np.ndarray, g: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The task metric d(s, g) = ||w * (s - g)||_2 over the last axis (paper 4.A: "a distance
    function specified in tasks"; the weights pick the dimensions that count, xy in a maze):
    (..., obs_dim) -> (...). The one definition: tasks and the goal sampler both call it."""
    diff = (np.asarray(s, dtype=np.float32) - np.asarray(g, dtype=np.float32)) * weights
    return np.sqrt(np.sum(diff * diff, axis=-1))


class Task:
    """A task: reset(seed) -> obs, step(action) -> Step. Same seed, same episode."""

    info: TaskInfo
    env: Any  # the underlying environment (highway-env scene, unwrapped PointMaze or AntMaze)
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


@dataclass(frozen=True)
class TaskFamily:
    """What a family module hands the registry: the static facts of each of its task names and
    the function that builds one (``make(name, observation)``; ``observation`` picks a driving
    task's observation code and means nothing elsewhere). ``make`` imports the simulator."""

    infos: Mapping[str, TaskInfo]
    make: Callable[[str, str | None], Task]
