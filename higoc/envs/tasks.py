"""The task registry: each name in higoc.config.TASKS, its static facts (`TaskInfo`) and the
environment `make_task` builds for it, all behind one interface (higoc.envs.base).

Datasets, training and evaluation see only `Task` (flat float32 observations, actions in
[-1, 1]^act_dim, a distance d(s, g) for the TDM reward, collision and success flags), so the
algorithms never touch highway-env or gymnasium-robotics directly. The families behind it,
each a module that hands this registry a `TaskFamily` and never imports it back:

- driving (highway-env's roundabout and intersection, continuous acceleration + steering at
  10 Hz, a 0.1 s step as in the paper): higoc.envs.driving, whose scenes are
  higoc.envs.scenes;
- navigation (gymnasium-robotics PointMaze UMaze, Medium, Large): higoc.envs.mazes;
- the ant in a maze (gymnasium-robotics AntMaze on D4RL's antmaze maps): higoc.envs.antmaze;
- the ant in open space commanded to goals (gymnasium's Ant-v5), the task the ant policy of
  the AntMaze data is trained on by SAC: higoc.envs.ant. A behaviour task: no config names
  it (it is not in higoc.config.TASKS), the antmaze data's ant policy runs on it.

Their observations, rewards, distances and ends are described (and measured) there. The
families import their simulators when a task is built: reading a task's facts loads none.
The interface's names (Task, TaskInfo, Step, TaskError, weighted_distance) and the families'
constants callers have always read from here stay importable from this module.
"""

from __future__ import annotations

import os

from higoc.config import TASKS
from higoc.envs import ant, antmaze, driving, mazes
from higoc.envs.base import Step, Task, TaskError, TaskFamily, TaskInfo, weighted_distance
from higoc.envs.driving import (
    DRIVING_FEATURES,
    INTERSECTION_VEHICLES,
    LANE_FEATURES,
    N_FEATURES,
    POLICY_HZ,
    ROUNDABOUT_VEHICLES,
)
from higoc.envs.mazes import MAZES, MazeSpec

__all__ = [
    "DRIVING_FEATURES",
    "FAMILIES",
    "INTERSECTION_VEHICLES",
    "LANE_FEATURES",
    "MAZES",
    "N_FEATURES",
    "POLICY_HZ",
    "ROUNDABOUT_VEHICLES",
    "MazeSpec",
    "Step",
    "Task",
    "TaskError",
    "TaskFamily",
    "TaskInfo",
    "make_task",
    "task_info",
    "weighted_distance",
]

FAMILIES: tuple[TaskFamily, ...] = (driving.FAMILY, mazes.FAMILY, antmaze.FAMILY, ant.FAMILY)

_FAMILY_OF: dict[str, TaskFamily] = {}
for _family in FAMILIES:
    for _name in _family.infos:
        assert _name not in _FAMILY_OF, f"task {_name!r} registered by two families"
        _FAMILY_OF[_name] = _family
_INFOS: dict[str, TaskInfo] = {name: family.infos[name] for name, family in _FAMILY_OF.items()}

# every config task has a family, of the kind the config says; the rest are behaviour tasks
# (the SAC runs' environments), kind "locomotion", which no config names
assert set(TASKS) <= set(_INFOS), f"no task family for {sorted(set(TASKS) - set(_INFOS))}"
assert all(_INFOS[name].kind == kind for name, kind in TASKS.items()), "higoc.config.TASKS' kinds disagree"
assert all(info.kind == "locomotion" for name, info in _INFOS.items() if name not in TASKS)


def task_info(name: str) -> TaskInfo:
    """Static facts of a task; raises TaskError naming the known tasks."""
    try:
        return _INFOS[name]
    except KeyError:
        raise TaskError(f"task: unknown task {name!r}; known tasks: {', '.join(sorted(_INFOS))}") from None


def make_task(name: str, observation: str | None = None) -> Task:
    """Build a fresh task by name (one of higoc.config.TASKS, or a behaviour task).
    ``observation`` picks a driving task's observation code (see
    `higoc.envs.driving.observation_impl`); the other families have one. The family imports
    its simulator here, on first use, so reading the registry stays cheap."""
    task_info(name)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    return _FAMILY_OF[name].make(name, observation)
