"""The AntMaze tasks: gymnasium-robotics AntMaze v5 (continuing_task=False, sparse reward) on
D4RL's antmaze maps, behind the Task interface (higoc.envs.base), as D4RL evaluates antmaze.

- ``antmaze-umaze`` / ``-medium`` / ``-large``: ``AntMaze_UMaze-v5``, ``AntMaze_Medium-v5``,
  ``AntMaze_Large-v5``, whose maps are D4RL's U_MAZE, BIG_MAZE and HARDEST_MAZE
  (d4rl/locomotion/maze_env.py; tests/envs/test_antmaze.py holds D4RL's maps and checks
  them), with D4RL's evaluation start and goal (its U_MAZE_TEST, BIG_MAZE_TEST and
  HARDEST_MAZE_TEST: "R" and "G"): start (1, 1) on every map, goal (3, 1), (6, 6) and (7, 9).
  The env adds its uniform +-0.25 cell (+-1 m) noise to both, from the reset seed. One cell is
  4 m (maze_size_scaling 4, D4RL's); positions are in metres, the world frame of the MuJoCo
  model, as D4RL's and Minari's antmaze files hold them.
- Observation (31): the torso's x, y (AntMaze's ``achieved_goal``), the ant's 27-d
  ``observation`` (torso z, orientation quaternion (w, x, y, z), 8 joint angles, 14 velocities;
  no contact forces, as Minari's D4RL/antmaze datasets) and the goal's x, y
  (``desired_goal``): D4RL's 29-d antmaze observation (x, y first) with the goal appended, the
  PointMaze tasks' layout (higoc.envs.mazes: position first, goal last).
- Reward and ends, D4RL's antmaze convention ("sparse"): 1 on the step that ends within the
  env's success radius of the goal (0.45 m, gymnasium-robotics'; D4RL's was 0.5), 0 on every
  other; the episode terminates there (D4RL's evaluation envs end at the goal), else is
  truncated at the step limit (gymnasium-robotics' and D4RL's: 700 umaze, 1000 medium and
  large). The return is 1 for an episode that reaches the goal and 0 for one that does not,
  so the normalized score against D4RL's references (ref_min_score 0, ref_max_score 1:
  `D4RL_REFERENCES`) is 100 x the success rate, as D4RL's antmaze scores are.
- Distance for the TDM reward: the torso's x, y only, weighted 1/4, so d(s, g) is in maze
  cells as the PointMaze tasks' (one cell, one unit): beta weighs a cell the same on both.
- No crash: the ant's body may touch the walls (collisions are the simulator's), and a
  flipped ant is not an end here (D4RL's antmaze does not end on it either).
- ``AntMazeTask.reset(seed, start_cell)`` starts the same episode (the same goal) from another
  cell: the undirected data (higoc.envs.antmaze_data); evaluation never does.

gymnasium-robotics is imported when an `AntMazeTask` is built.
"""

from __future__ import annotations

import numpy as np

from higoc.envs.ant import PROPRIO_DIM
from higoc.envs.base import Step, TaskFamily, TaskInfo
from higoc.envs.mazes import MazeBase, MazeSpec

CELL_M = 4.0  # maze_size_scaling of gymnasium-robotics' AntMaze (and D4RL's antmaze)
OBS_DIM = 2 + PROPRIO_DIM + 2

# D4RL's evaluation start ("R") and goal ("G") cells of U_MAZE_TEST, BIG_MAZE_TEST and
# HARDEST_MAZE_TEST (rows top to bottom, columns left to right, as gymnasium-robotics' cells),
# and gymnasium-robotics' (= D4RL's) step limits
ANTMAZES: dict[str, MazeSpec] = {
    "antmaze-umaze": MazeSpec("AntMaze_UMaze-v5", (1, 1), (3, 1), 700),
    "antmaze-medium": MazeSpec("AntMaze_Medium-v5", (1, 1), (6, 6), 1000),
    "antmaze-large": MazeSpec("AntMaze_Large-v5", (1, 1), (7, 9), 1000),
}

# D4RL's normalisation of antmaze scores (its infos' REF_MIN_SCORE, REF_MAX_SCORE): the return
# of an episode that does not reach the goal, and of one that does
D4RL_REFERENCES: tuple[float, float] = (0.0, 1.0)

INFOS: dict[str, TaskInfo] = {
    name: TaskInfo(
        name=name,
        kind="antmaze",
        obs_dim=OBS_DIM,
        act_dim=8,
        step_period_s=0.05,
        max_episode_steps=spec.max_episode_steps,
        distance_weights=(1.0 / CELL_M, 1.0 / CELL_M) + (0.0,) * (OBS_DIM - 2),
        goal_dims=(OBS_DIM - 2, OBS_DIM - 1),
    )
    for name, spec in ANTMAZES.items()
}


class AntMazeTask(MazeBase):
    """A gymnasium-robotics AntMaze with D4RL's fixed start and goal (module docstring).
    ``env`` is the raw AntMaze env; its ant (``env.ant_env``) is gymnasium's Ant-v5."""

    def __init__(self, name: str) -> None:
        super().__init__(INFOS[name], ANTMAZES[name], include_cfrc_ext_in_observation=False)

    def step(self, action: np.ndarray) -> Step:
        a = self._check_action(action)  # the ant's action space is [-1, 1]^8
        obs, _, terminated, _, info = self.env.step(a)
        self._t += 1
        success = bool(info.get("success", False))
        terminated = bool(terminated)
        return Step(
            obs=self._flat(obs),
            reward=1.0 if success else 0.0,
            terminated=terminated,
            truncated=(not terminated) and self._t >= self.info.max_episode_steps,
            crashed=False,
            success=success,
        )

    def _flat(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        # (x, y) ++ the ant's 27 ++ (gx, gy): (31,)
        out = np.empty(OBS_DIM, dtype=np.float32)
        out[:2] = obs["achieved_goal"]
        out[2 : 2 + PROPRIO_DIM] = obs["observation"]
        out[2 + PROPRIO_DIM :] = obs["desired_goal"]
        return out

    def set_ant_state(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Put the ant in ``qpos`` (15,) / ``qvel`` (14,) through MuJoCo and return the task's
        observation there (a teleport, for tests and checks; the episode's goal stays)."""
        ant = self.env.ant_env
        ant.set_state(np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64))
        return self._flat(self.env._get_obs(ant._get_obs()))


FAMILY = TaskFamily(infos=INFOS, make=lambda name, observation: AntMazeTask(name))
