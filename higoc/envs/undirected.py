"""Undirected maze data, made the way D4RL made antmaze's: the waypoint controller commanded to
goals it picks itself, from random starts, in long trajectories (data.behaviour "diverse" and
"play"; higoc.envs.behaviour's start-to-goal controllers are "scripted").

D4RL (Fu et al. 2020, Sec. 5; its antmaze datasets) recorded a goal-reaching ant driven by a
waypoint planner: "diverse", commanded to random goals from random starts; "play", commanded
to a few hand-picked locations. No trajectory goes from the evaluation task's start to its goal
on purpose, so a learner that should solve the task must stitch segments of different
trajectories: that is where the paper's antmaze claims live. Here, on PointMaze:

- Controller: `CommandedGoalAgent`, higoc.envs.behaviour's MazeWaypointAgent (BFS over the
  free cells, PD towards the next cell's centre, straight at the goal point from the cell next
  to it) steered to a commanded goal point: a cell's centre plus uniform +-0.25 cell noise (the
  env's own goal noise). Reached (within GOAL_RADIUS = 0.45, the env's success radius) or not
  reached within the task's step limit (a safety net; the controller does not get stuck), it
  picks the next goal, never the cell it stands in.
- "diverse": each goal uniform over the maze's free cells. The task's goal cell is one of
  them, so some trajectories are commanded there by chance (1 / free cells per goal), as in
  D4RL's diverse data; nothing steers them there on purpose.
- "play": each goal uniform over PLAY_GOALS[task], a handful of hand-picked cells per maze
  (D4RL's own on medium and large) that never include the task's goal cell. The data reaches
  the goal region only by passing through it, overshooting a goal next to it, or starting in
  it.
- Starts: `UndirectedMaze` resets at a cell drawn uniformly (from the reset seed) among the
  free cells farther than one cell (Chebyshev) from the task's start cell, so no trajectory
  starts at the task's start on purpose. The goal region may be a start.
- Length: EPISODE_STEPS = 1000 steps per trajectory, D4RL's (its files: a timeout every 1000
  steps, 1M transitions). data.episodes trajectories: the standard preset's 100 make 100,000
  transitions, the paper preset's 1000 make D4RL's 1M.

Measured (`collect_dataset(task, "expert", 100, 0, 50, behaviour=...)`, 100,000 transitions
each, 50 reference episodes included; one process on a shared 2-core AMD EPYC, so CPU time):
2,500-3,200 transitions per CPU second (umaze 3,100, medium 2,900, large 2,500): about
35 s per standard dataset, 6-7 minutes for D4RL's 1M. Share of trajectories that pass within
the goal radius of the task's goal, and of steps there (none starts within a cell of its start):

    maze     diverse          play
    umaze    0.97 (8.5 %)     0.20 (0.4 %)
    medium   0.25 (0.5 %)     0.28 (0.7 %)
    large    0.26 (0.7 %)     0.30 (0.8 %)

What the file records is the TASK, as D4RL's antmaze files record the evaluation task's sparse
reward whatever the ant was commanded to:

- Observations: higoc.envs.tasks' (x, y, vx, vy, gx, gy), with (gx, gy) the task's goal (its
  per-reset noise as at evaluation), never the commanded goal: the data looks like the
  evaluation task's observations, and the commanded goal (D4RL's infos/goal) stays the
  controller's. A policy cannot read from the data where the controller meant to go.
- Rewards: the task's, -1 per step and 0 on a step that ends within 0.45 of the task's goal.
- Ends: reaching the task's goal does not end an undirected trajectory (D4RL's don't either);
  each runs its EPISODE_STEPS and ends in a timeout, so terminals are all False. D4RL also
  flagged the steps in the goal region as terminals and let the trajectory run on; our file's
  terminals end episodes, so the goal region stays in the data as reward-0 steps a learner may
  treat as absorbing (reward == 0 on a maze) if it wants D4RL's reading. The learners here
  bootstrap through it (GoalSampler: a time-out trajectory; flat CQL: no terminal).
- Step.success of `UndirectedMaze` is sticky (the task's goal reached so far in the
  trajectory), so a dataset's behaviour_success_rate is the share of trajectories that passed
  through the goal region.

Quality: "expert" = the controller as it is (deterministic PD; the randomness is in starts and
goals); "medium" = the same with scripted medium's noise (Gaussian action noise 0.5, 25 %
uniformly random actions). The dataset's reference scores stay the task's (random policy and
the scripted start-to-goal expert, higoc.data.datasets.reference_returns), as D4RL's antmaze
scores are normalised by fixed per-task references; the behaviour return of undirected data
is the sum of task rewards over 1000-step trajectories and scores no policy.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from higoc.envs.behaviour import MazeWaypointAgent
from higoc.envs.mazes import MazeBase, MazeTask
from higoc.envs.tasks import Step, Task

Cell = tuple[int, int]

UNDIRECTED_BEHAVIOURS: tuple[str, ...] = ("diverse", "play")
UNDIRECTED_QUALITIES: tuple[str, ...] = ("expert", "medium")
EPISODE_STEPS = 1000  # D4RL antmaze: a timeout every 1000 steps
GOAL_RADIUS = 0.45  # gymnasium-robotics' success radius, maze units
GOAL_NOISE = 0.25  # uniform noise on a commanded goal point, cells (the env's position noise)
START_EXCLUSION = 1  # no start within this many cells (Chebyshev) of the task's start cell

# Hand-picked commanded goals of "play", per maze (rows top to bottom, columns left to right, as
# higoc.envs.tasks.MAZES), never the task's goal cell (checked by `commanded_goals`). Medium and
# large start from D4RL's own: the "G" cells of its antmaze play-data maps
# (d4rl/locomotion/maze_env.py BIG_MAZE and HARDEST_MAZE, the same layouts as gymnasium-robotics'
# Medium and Large). D4RL's evaluation goal lies on the way to one of them (medium: its goal
# (6, 6) is the way into play goal (6, 5); large: (7, 9) is itself one); ours sit in other
# corners, so each set gains the one cell whose way in passes through the task's goal cell
# (medium (1, 5) from (2, 6), large (1, 9) from the right side), the same relation. D4RL has
# no umaze play data; ours are the U's corners and the cell before the goal's dead end.
PLAY_GOALS: dict[str, tuple[Cell, ...]] = {
    # task: start (3, 1) bottom arm's end, goal (1, 1) top arm's end (a dead end)
    "pointmaze-umaze": ((1, 2), (1, 3), (3, 3), (3, 1)),
    # task: start (6, 1) bottom left, goal (1, 6) top right; D4RL's BIG_MAZE + (1, 5)
    "pointmaze-medium": ((1, 5), (2, 6), (5, 1), (6, 5)),
    # task: start (7, 1) bottom left, goal (1, 10) top right; D4RL's HARDEST_MAZE + (1, 9)
    "pointmaze-large": ((1, 6), (1, 9), (3, 5), (3, 10), (5, 2), (7, 4), (7, 6), (7, 9)),
    # The antmaze tasks keep D4RL's own evaluation start (1, 1) and goal (higoc.envs.antmaze), so
    # their play goals are D4RL's "G" cells as they are, less the task's goal where D4RL's set
    # holds it (large: (7, 9)), which the dead end behind it stands in for (large (7, 10), reached
    # only through (7, 9): D4RL's medium relation, its play goal (6, 5) reached only through its
    # goal (6, 6)). umaze: the pointmaze-umaze set mirrored (its start and goal swap rows).
    # task: start (1, 1) top arm's end, goal (3, 1) bottom arm's end
    "antmaze-umaze": ((1, 1), (1, 3), (3, 3), (3, 2)),
    # task: start (1, 1), goal (6, 6); D4RL's BIG_MAZE
    "antmaze-medium": ((2, 6), (5, 1), (6, 5)),
    # task: start (1, 1), goal (7, 9); D4RL's HARDEST_MAZE without (7, 9), with (7, 10)
    "antmaze-large": ((1, 6), (3, 5), (3, 10), (5, 2), (7, 4), (7, 6), (7, 10)),
}

_BEHAVIOUR_WORDS = {
    "diverse": "BFS waypoint follower commanded to uniformly random free cells from random starts",
    "play": "BFS waypoint follower commanded to a few hand-picked cells (never the task goal) from random starts",
}
_QUALITY_WORDS = {"expert": "PD control", "medium": "noise 0.5, 25% random"}


def within(a: Cell, b: Cell, cells: int = START_EXCLUSION) -> bool:
    """``a`` lies within ``cells`` cells of ``b`` (Chebyshev: diagonal neighbours count)."""
    return max(abs(a[0] - b[0]), abs(a[1] - b[1])) <= cells


def free_cells(task: MazeBase) -> list[Cell]:
    return task.free_cells()


def start_cells(task: MazeBase) -> list[Cell]:
    """The cells an undirected trajectory may start in: free, not within START_EXCLUSION of the
    task's start cell."""
    return [c for c in free_cells(task) if not within(c, task.spec.start_cell)]


def commanded_goals(task: MazeBase, behaviour: str) -> list[Cell]:
    """The cells ``behaviour`` commands the controller to: every free cell (diverse) or
    PLAY_GOALS of the task (play)."""
    if behaviour == "diverse":
        return free_cells(task)
    if behaviour == "play":
        goals = list(PLAY_GOALS[task.info.name])
        free = set(free_cells(task))
        bad = [c for c in goals if c not in free or c == task.spec.goal_cell]
        if bad:
            raise ValueError(f"PLAY_GOALS[{task.info.name!r}]: {bad} are walls or the task's goal")
        return goals
    raise ValueError(f"behaviour: undirected data is {' or '.join(UNDIRECTED_BEHAVIOURS)}, got {behaviour!r}")


def describe(behaviour: str, quality: str) -> str:
    """DatasetMeta.behaviour in words."""
    return f"{behaviour}: {_BEHAVIOUR_WORDS[behaviour]}, {_QUALITY_WORDS[quality]}, {EPISODE_STEPS}-step trajectories"


class UndirectedMaze(Task):
    """A maze task whose episodes start at a random start cell and run ``episode_steps`` steps
    whatever happens: the task's observations and rewards, no termination at its goal, and a
    sticky success (the goal reached so far). ``env`` is the task's maze env (PointMaze, or
    AntMaze: higoc.envs.antmaze_data). ``starts``: the cells drawn from (default
    `start_cells`: none within START_EXCLUSION of the task's start)."""

    def __init__(self, task: MazeBase, episode_steps: int = EPISODE_STEPS, starts: list[Cell] | None = None) -> None:
        if episode_steps < 1:
            raise ValueError(f"episode_steps: must be >= 1, got {episode_steps}")
        super().__init__(replace(task.info, max_episode_steps=int(episode_steps)))
        self.task = task
        self.env = task.env
        self.observation = task.observation
        self.starts = list(starts) if starts is not None else start_cells(task)
        self.start_cell: Cell = self.starts[0]
        self._reached = False

    def reset(self, seed: int) -> np.ndarray:
        # the start cell from the reset seed alone: episode i starts where it does whatever
        # came before it
        rng = np.random.default_rng(int(seed))
        self.start_cell = self.starts[int(rng.integers(len(self.starts)))]
        self._t = 0
        self._reached = False
        return self.task.reset(seed, start_cell=self.start_cell)

    def step(self, action: np.ndarray) -> Step:
        step = self.task.step(action)  # the task's reward: 0 within the goal radius, else -1
        self._t += 1
        self._reached = self._reached or step.success
        return Step(
            obs=step.obs,
            reward=step.reward,
            terminated=False,
            truncated=self._t >= self.info.max_episode_steps,
            crashed=False,
            success=self._reached,
        )


class CommandedGoalAgent(MazeWaypointAgent):
    """The waypoint follower steered to goals it picks itself from ``goals`` (module docstring).
    ``commanded`` lists every commanded goal cell since construction, in order."""

    def __init__(
        self,
        task: MazeTask,
        rng: np.random.Generator,
        goals: list[Cell],
        *,
        goal_timeout: int,
        noise_std: float = 0.0,
        epsilon: float = 0.0,
    ) -> None:
        super().__init__(task, rng, noise_std=noise_std, epsilon=epsilon)
        if not goals:
            raise ValueError("goals: at least one commanded goal cell")
        self.goals = list(goals)
        self.goal_timeout = int(goal_timeout)
        self.commanded: list[Cell] = []
        self.goal_cell: Cell = self.goals[0]
        self.goal_point = task.cell_center(self.goal_cell)
        self._since = 0
        self._paths: dict[tuple[Cell, Cell], list[Cell]] = {}

    def reset(self, obs: np.ndarray) -> None:
        self._command(self.task.cell_of(obs[0:2].astype(np.float64)))

    def _command(self, here: Cell) -> None:
        choices = [c for c in self.goals if c != here] or self.goals
        self.goal_cell = choices[int(self.rng.integers(len(choices)))]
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

    def act(self, obs: np.ndarray) -> np.ndarray:
        xy, vel = obs[0:2].astype(np.float64), obs[2:4].astype(np.float64)
        here = self.task.cell_of(xy)
        reached = float(np.hypot(*(xy - self.goal_point))) <= GOAL_RADIUS
        if reached or self._since >= self.goal_timeout:
            self._command(here)
        self._since += 1
        path = self._path(here, self.goal_cell)
        # straight at the goal point from its cell or the one next to it (their union is a
        # rectangle, so the line stays inside), else at the next cell's centre
        point = self.goal_point if len(path) <= 2 else self.task.cell_center(path[1])
        action = np.clip(self.kp * (point - xy) - self.kd * vel, -1.0, 1.0).astype(np.float32)
        return self._perturb(action)


def make_undirected(
    task: Task, behaviour: str, quality: str, seed: int, episode_steps: int = EPISODE_STEPS
) -> tuple[UndirectedMaze, CommandedGoalAgent]:
    """The episodes (random starts, ``episode_steps`` long) and the controller of ``behaviour``
    (diverse | play) at ``quality`` (expert | medium) on a maze task; the controller's
    randomness (goals, noise) comes from ``seed``."""
    if not isinstance(task, MazeTask):
        raise ValueError(f"behaviour {behaviour!r}: undirected data is for maze tasks, not {task.info.name!r}")
    if quality not in UNDIRECTED_QUALITIES:
        raise ValueError(f"quality: undirected data is {' or '.join(UNDIRECTED_QUALITIES)}, got {quality!r}")
    goals = commanded_goals(task, behaviour)
    noise_std, epsilon = (0.5, 0.25) if quality == "medium" else (0.0, 0.0)
    agent = CommandedGoalAgent(
        task,
        np.random.default_rng(seed),
        goals,
        goal_timeout=task.info.max_episode_steps,
        noise_std=noise_std,
        epsilon=epsilon,
    )
    return UndirectedMaze(task, episode_steps), agent
