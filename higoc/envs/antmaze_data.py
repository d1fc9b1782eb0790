"""AntMaze data made the way D4RL made its antmaze datasets: a goal-reaching ant (trained by SAC
in open space, higoc.envs.ant) steered through the maze by waypoints from the maze's cell graph
(data.behaviour "diverse", "play" and "directed" on the antmaze tasks).

D4RL (Fu et al. 2020, Sec. 5; its scripts/generation/generate_ant_maze_datasets.py and
locomotion/maze_env.py's create_navigation_policy) recorded the ant's goal-reaching policy
commanded to a waypoint: the next cell on a BFS path over the free cells from the ant's cell
to the commanded goal's cell, or the goal itself once the ant is in the goal's cell; its
actions with Gaussian noise 0.2 (``--noisy``), in 1,000-step trajectories. Here:

- Controller: `AntWaypointAgent`. Each step: the ant's cell from its x, y; the waypoint (the
  next cell's centre on the BFS path, higoc.envs.mazes.MazeBase.shortest_path, or the goal
  point in the goal's cell); the goal-reaching policy's action on the ant's proprioception and
  the waypoint relative to it (higoc.envs.ant.policy_observation, exactly the observation it
  was trained on), plus N(0, ACTION_NOISE^2) noise, clipped to [-1, 1]. The policy is any
  function of that 29-d observation (the SAC actor's mean, in higoc.pipeline.behaviour); the
  follower knows nothing of it. Reached (within COMMAND_RADIUS_M of the goal point) or not
  reached within the task's step limit, it commands the next goal, never the cell it stands in
  (unless it has only one).
- "diverse": goals uniform over the maze's free cells, from random starts; "play": goals
  uniform over higoc.envs.undirected.PLAY_GOALS[task] (D4RL's hand-picked "G" cells, never the
  task's goal), from random starts. Starts as PointMaze's undirected data: a cell drawn from
  the reset seed among the free cells farther than one cell (Chebyshev) from the task's start
  (higoc.envs.undirected.start_cells), so no trajectory starts at the task's start on purpose.
  The commanded goal point is its cell's centre plus uniform +-0.25 cell (+-1 m) noise, the
  env's own goal noise.
- "directed" (D4RL's antmaze-umaze): from the task's start (its noise as at evaluation) to the
  task's own goal point, commanded again and again once reached: the ant stays about it for
  the rest of the trajectory.
- Trajectories of higoc.envs.undirected.EPISODE_STEPS = 1,000 steps (D4RL's timeouts), each
  ending in a timeout; what the file records is the task's (higoc.envs.undirected's reading):
  its 31-d observations with the task's goal, never the commanded one; its sparse reward (1
  on a step within 0.45 m of the task's goal, D4RL's convention); no terminal at the goal
  (D4RL's files run on too); success sticky (the goal passed so far).

The datasets' headers (higoc.data.datasets.collect_antmaze_dataset) say how much they cover
and how often they pass the goal, and which ant made them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from higoc.envs.ant import ARRIVE_RADIUS_M, policy_observation
from higoc.envs.antmaze import AntMazeTask
from higoc.envs.base import Task
from higoc.envs.undirected import EPISODE_STEPS, GOAL_NOISE, UndirectedMaze, commanded_goals

Cell = tuple[int, int]
# the goal-reaching policy: its 29-d observation (higoc.envs.ant) -> an action in [-1, 1]^8
AntPolicy = Callable[[np.ndarray], np.ndarray]

ANT_BEHAVIOURS: tuple[str, ...] = ("diverse", "play", "directed")
ACTION_NOISE = 0.2  # D4RL's generate_ant_maze_datasets.py --noisy
COMMAND_RADIUS_M = ARRIVE_RADIUS_M  # a commanded goal is reached where the policy's episodes end

_WORDS = {
    "diverse": "goal-reaching ant (SAC) on BFS waypoints, commanded to uniformly random free cells from random starts",
    "play": "goal-reaching ant (SAC) on BFS waypoints, commanded to a few hand-picked cells (never the task goal) "
    "from random starts",
    "directed": "goal-reaching ant (SAC) on BFS waypoints, commanded from the task's start to its goal",
}


def describe(behaviour: str, noise_std: float = ACTION_NOISE, episode_steps: int = EPISODE_STEPS) -> str:
    """DatasetMeta.behaviour in words."""
    return f"{behaviour}: {_WORDS[behaviour]}, action noise {noise_std:g}, {episode_steps}-step trajectories"


class AntWaypointAgent:
    """The goal-reaching ``policy`` steered through ``task``'s maze by BFS waypoints to goals it
    picks from ``goals`` (module docstring). ``task_goal``: command the task's own goal point
    (the observation's last two entries) instead of a noisy cell centre. ``commanded`` lists
    every commanded goal cell since construction, in order; ``waypoints`` is the last one aimed
    at (x, y)."""

    def __init__(
        self,
        task: AntMazeTask,
        policy: AntPolicy,
        rng: np.random.Generator,
        goals: list[Cell],
        *,
        goal_timeout: int,
        noise_std: float = ACTION_NOISE,
        task_goal: bool = False,
    ) -> None:
        if not goals:
            raise ValueError("goals: at least one commanded goal cell")
        self.task = task
        self.policy = policy
        self.rng = rng
        self.goals = list(goals)
        self.goal_timeout = int(goal_timeout)
        self.noise_std = float(noise_std)
        self.task_goal = task_goal
        self.commanded: list[Cell] = []
        self.goal_cell: Cell = self.goals[0]
        self.goal_point = task.cell_center(self.goal_cell)
        self.waypoint = self.goal_point
        self._since = 0
        self._paths: dict[tuple[Cell, Cell], list[Cell]] = {}

    def reset(self, obs: np.ndarray) -> None:
        self._command(self.task.cell_of(obs[0:2].astype(np.float64)), obs)

    def _command(self, here: Cell, obs: np.ndarray) -> None:
        choices = [c for c in self.goals if c != here] or self.goals
        self.goal_cell = choices[int(self.rng.integers(len(choices)))]
        if self.task_goal:
            self.goal_point = obs[-2:].astype(np.float64)
        else:
            noise = self.rng.uniform(-GOAL_NOISE, GOAL_NOISE, 2) * self.task.maze.maze_size_scaling
            self.goal_point = self.task.cell_center(self.goal_cell) + noise
        self.commanded.append(self.goal_cell)
        self._since = 0

    def _path(self, here: Cell, goal: Cell) -> list[Cell]:
        key = (here, goal)
        path = self._paths.get(key)
        if path is None:
            path = self._paths[key] = self.task.shortest_path(here, goal)
        return path

    def next_waypoint(self, xy: np.ndarray) -> np.ndarray:
        """D4RL's: the goal point in the goal's cell, else the centre of the next cell on the BFS
        path to it."""
        here = self.task.cell_of(xy)
        path = self._path(here, self.goal_cell)
        if here == self.goal_cell or len(path) < 2:
            return self.goal_point
        return self.task.cell_center(path[1])

    def act(self, obs: np.ndarray) -> np.ndarray:
        xy = obs[0:2].astype(np.float64)
        reached = float(np.hypot(*(xy - self.goal_point))) <= COMMAND_RADIUS_M
        if reached or self._since >= self.goal_timeout:
            self._command(self.task.cell_of(xy), obs)
        self._since += 1
        self.waypoint = self.next_waypoint(xy)
        action = np.asarray(self.policy(policy_observation(obs[2:29], xy, self.waypoint)), dtype=np.float64)
        if self.noise_std > 0:
            action = action + self.rng.normal(0.0, self.noise_std, action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def make_ant_undirected(
    task: Task,
    behaviour: str,
    policy: AntPolicy,
    seed: int,
    episode_steps: int = EPISODE_STEPS,
    noise_std: float = ACTION_NOISE,
) -> tuple[UndirectedMaze, AntWaypointAgent]:
    """The episodes (``episode_steps`` long; random starts for diverse and play, the task's start
    for directed) and the controller of ``behaviour`` on an antmaze task; the controller's
    randomness (goals, their noise, the action noise) comes from ``seed``."""
    if not isinstance(task, AntMazeTask):
        raise ValueError(f"behaviour {behaviour!r}: ant waypoint data is for antmaze tasks, not {task.info.name!r}")
    if behaviour not in ANT_BEHAVIOURS:
        raise ValueError(f"behaviour: antmaze data is {', '.join(ANT_BEHAVIOURS)}, got {behaviour!r}")
    rng = np.random.default_rng(seed)
    timeout = task.info.max_episode_steps
    if behaviour == "directed":
        runner = UndirectedMaze(task, episode_steps, starts=[task.spec.start_cell])
        agent = AntWaypointAgent(
            task, policy, rng, [task.spec.goal_cell], goal_timeout=timeout, noise_std=noise_std, task_goal=True
        )
        return runner, agent
    goals = commanded_goals(task, behaviour)
    agent = AntWaypointAgent(task, policy, rng, goals, goal_timeout=timeout, noise_std=noise_std)
    return UndirectedMaze(task, episode_steps), agent
