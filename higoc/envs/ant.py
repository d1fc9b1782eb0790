"""The goal-reaching ant in open space: the task the AntMaze data's ant policy is trained on,
online, by the project's SAC (higoc.algos.sac; a behaviour task, which no config names:
higoc.config.ANT_GOAL_TASK).

D4RL made its antmaze data with "a goal reaching policy" for the ant, trained with SAC and
commanded through the maze by waypoints (Fu et al. 2020, Sec. 5; higoc.envs.antmaze_data
does the commanding). This is that policy's task:

- Simulator: gymnasium's ``Ant-v5`` with the arguments gymnasium-robotics' AntMaze builds its
  ant with (``exclude_current_positions_from_observation=False``, no contact forces in the
  observation): the same model file (gymnasium's ant.xml, which AntMaze copies and adds its
  walls to), the same frame skip (5 x 0.01 s: 20 Hz) and the same observation function, on an
  open plane. So a step of this task and a step of the ant in a maze, from the same state with
  the same action, are the same step away from the walls (tests/envs/test_ant.py). Why not
  AntMaze on an empty map: it would need a map large enough for every goal, its walls cost
  contacts every step, and its reset places the ant on cell centres only. Ant-v5's own
  reward, healthy termination and reset are not used; its reset noise (0.1) is kept: starts
  vary a little in pose and velocity.
- Episode: the ant resets at the origin (Ant-v5's noise), the goal at distance
  U[GOAL_DISTANCE_M] in a uniformly random direction, both from the reset seed; it ends when
  the torso is within ARRIVE_RADIUS_M of the goal (terminated: reached), when the ant flips
  over (terminated, counted as a crash), or after EPISODE_STEPS steps (15 s; truncated). A
  maze cell is 4 m: the follower's waypoint, the next cell's centre, lies 2-6 m away, the
  commanded goal inside its cell closer.
- Observation (29): the ant's proprioception as AntMaze's ``observation`` holds it (27: torso
  z, orientation quaternion (w, x, y, z), 8 joint angles, 14 velocities) and the goal
  relative to the ant in its heading frame (the goal minus the torso's x, y, rotated by minus
  the torso's yaw; its length clipped to GOAL_OBS_MAX_M). No absolute position: walking to a
  goal does not depend on where on the plane it happens, and the maze's positions (up to
  24 m from the origin) would be unseen ones. `policy_observation` computes it, here and in
  the maze.
- Reward: progress towards the goal, (d_{t-1} - d_t) / dt in m/s (d the torso's distance to
  the goal). Nothing else: no control cost and no alive bonus, so no step pays for standing
  still and none pays to end the episode. Flipping ends it, forfeiting the progress to come.
- Success (the bar of issue 36: "reaches goals within 2 m in at least 90 % of 100 tries and
  walks without flipping"): the torso came within REACH_RADIUS_M of the goal at some step and
  the ant never flipped. Step.success is that, sticky; Step.crashed is the flip. So a SAC
  run's checkpoint curve (higoc.algos.sac.CurvePoint) holds the bar's success rate and the
  flip rate (as its collision rate) on its checkpoint episodes.
- Flipped: the torso's up axis points below the horizon (its z component, 1 - 2 (qx^2 +
  qy^2) from the orientation quaternion, is < 0).

``ant-goal-chain`` (ANT_GOAL_CHAIN_TASK) is the same ant commanded on: an arrival does not end
the episode but commands the next goal (U[GOAL_DISTANCE_M] from where the ant arrived, a uniform
direction, from the reset seed's stream), for CHAIN_EPISODE_STEPS steps (50 s, as the data's
1,000-step trajectories); only a flip ends it early. That is how the data's waypoint follower
commands the ant (higoc.envs.antmaze_data), and what an episode per goal never shows its policy:
an ant arriving at speed and sent on, for many goals in a row. (The first ant, trained on
``ant-goal``, flipped on 4 % of single goals but in 50 % of 600-step walks chained so in open
space, and with the data's follower in 72 % of antmaze-medium's 1,000-step trajectories:
docs/antmaze.md.) Success there is the same flag: some goal reached within REACH_RADIUS_M and
never flipped, here over the whole walk.

gymnasium's MuJoCo is imported when an `AntGoalTask` is built.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from higoc.envs.base import Step, Task, TaskFamily, TaskInfo

ANT_GOAL_TASK = "ant-goal"  # higoc.config.ANT_GOAL_TASK names the same
ANT_GOAL_CHAIN_TASK = "ant-goal-chain"  # and higoc.config.ANT_GOAL_CHAIN_TASK
EPISODE_STEPS = 300
CHAIN_EPISODE_STEPS = 1000
STEP_PERIOD_S = 0.05  # Ant-v5 and AntMaze: frame skip 5 x 0.01 s
GOAL_DISTANCE_M = (3.0, 7.0)
ARRIVE_RADIUS_M = 0.5  # the episode ends here (D4RL's antmaze success radius)
REACH_RADIUS_M = 2.0  # the success bar
GOAL_OBS_MAX_M = 8.0
# the bar a goal-reaching run is held to, on its checkpoint episodes (issue 36: "reaches goals
# within 2 m in at least 90 % of 100 tries and walks without flipping")
BAR_SUCCESS_RATE = 0.9
BAR_FLIP_RATE = 0.0
PROPRIO_DIM = 27  # AntMaze's observation without contact forces
OBS_DIM = PROPRIO_DIM + 2
ACT_DIM = 8
# Ant-v5's arguments as AntMaze's ant (gymnasium_robotics/envs/maze/ant_maze_v5.py), without its
# healthy termination (ours is the flip)
ANT_KWARGS: dict[str, Any] = {
    "exclude_current_positions_from_observation": False,
    "include_cfrc_ext_in_observation": False,
    "terminate_when_unhealthy": False,
}


def _info(name: str, episode_steps: int) -> TaskInfo:
    return TaskInfo(
        name=name,
        kind="locomotion",
        obs_dim=OBS_DIM,
        act_dim=ACT_DIM,
        step_period_s=STEP_PERIOD_S,
        max_episode_steps=episode_steps,
        # the relative goal: two states with the same goal lie apart by their positions' difference
        distance_weights=(0.0,) * PROPRIO_DIM + (1.0, 1.0),
    )


INFOS: dict[str, TaskInfo] = {
    ANT_GOAL_TASK: _info(ANT_GOAL_TASK, EPISODE_STEPS),
    ANT_GOAL_CHAIN_TASK: _info(ANT_GOAL_CHAIN_TASK, CHAIN_EPISODE_STEPS),
}


def yaw(quaternion: np.ndarray) -> float:
    """The heading (rad) of an orientation quaternion (w, x, y, z): its rotation about z."""
    w, x, y, z = (float(v) for v in quaternion)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def up_z(quaternion: np.ndarray) -> float:
    """The z component of the body's up axis under an orientation quaternion (w, x, y, z)."""
    _, x, y, _ = (float(v) for v in quaternion)
    return 1.0 - 2.0 * (x * x + y * y)


def flipped(proprio: np.ndarray) -> bool:
    """The ant lies beyond 90 degrees of tilt (proprio: AntMaze's 27-d observation)."""
    return up_z(proprio[1:5]) < 0.0


def relative_goal(proprio: np.ndarray, xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
    """The goal in the ant's heading frame (2,), its length clipped to GOAL_OBS_MAX_M."""
    dx, dy = float(goal_xy[0]) - float(xy[0]), float(goal_xy[1]) - float(xy[1])
    h = yaw(proprio[1:5])
    c, s = math.cos(h), math.sin(h)
    fx, fy = c * dx + s * dy, -s * dx + c * dy
    n = math.hypot(fx, fy)
    if n > GOAL_OBS_MAX_M:
        fx, fy = fx * GOAL_OBS_MAX_M / n, fy * GOAL_OBS_MAX_M / n
    return np.array([fx, fy], dtype=np.float32)


def policy_observation(proprio: np.ndarray, xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
    """The goal-reaching ant's observation (OBS_DIM,) float32: ``proprio`` (AntMaze's 27-d
    observation: z, quaternion, joints, velocities) and the goal relative to the torso at
    ``xy`` in its heading frame. The same for the ant on the plane and in a maze."""
    out = np.empty(OBS_DIM, dtype=np.float32)
    out[:PROPRIO_DIM] = proprio
    out[PROPRIO_DIM:] = relative_goal(proprio, xy, goal_xy)
    return out


def sample_goal(rng: np.random.Generator, origin: np.ndarray) -> np.ndarray:
    """A goal at distance U[GOAL_DISTANCE_M] from ``origin`` in a uniform direction (2,)."""
    angle = rng.uniform(0.0, 2.0 * math.pi)
    dist = rng.uniform(*GOAL_DISTANCE_M)
    return np.asarray(origin, dtype=np.float64)[:2] + dist * np.array([math.cos(angle), math.sin(angle)])


def make_ant_env() -> Any:
    """gymnasium's Ant-v5 as AntMaze builds its ant (ANT_KWARGS), unwrapped."""
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make("Ant-v5", **ANT_KWARGS).unwrapped


class AntGoalTask(Task):
    """The ant on an open plane commanded to a goal a few metres away (module docstring).
    ``env`` is gymnasium's raw Ant-v5; ``goal`` the episode's goal (x, y)."""

    def __init__(self, name: str = ANT_GOAL_TASK) -> None:
        super().__init__(INFOS[name])
        self.observation = "gymnasium"
        self.env = make_ant_env()
        self.chain = name == ANT_GOAL_CHAIN_TASK  # an arrival commands the next goal
        self.goal = np.zeros(2)
        self._goals = np.random.default_rng(0)
        self._dist = 0.0
        self._reached = False

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self.env.reset(seed=int(seed))
        # the goals from their own stream of the seed: the ant's reset noise stays Ant-v5's
        self._goals = np.random.default_rng([int(seed), 1])
        self.goal = sample_goal(self._goals, obs[:2])
        self._t = 0
        self._reached = False
        self._dist = float(np.hypot(*(obs[:2] - self.goal)))
        return policy_observation(obs[2:], obs[:2], self.goal)

    def step(self, action: np.ndarray) -> Step:
        a = self._check_action(action)  # Ant's action space is [-1, 1]^8
        obs, _, _, _, _ = self.env.step(a)
        self._t += 1
        xy, proprio = obs[:2], obs[2:]
        dist = float(np.hypot(*(xy - self.goal)))
        reward = (self._dist - dist) / STEP_PERIOD_S
        self._dist = dist
        flip = flipped(proprio)
        self._reached = (self._reached or dist <= REACH_RADIUS_M) and not flip
        arrived = dist <= ARRIVE_RADIUS_M and not flip
        if arrived and self.chain:
            # the next goal, from here; progress is measured towards it from the next step
            self.goal = sample_goal(self._goals, xy)
            self._dist = float(np.hypot(*(xy - self.goal)))
            arrived = False
        terminated = flip or arrived
        return Step(
            obs=policy_observation(proprio, xy, self.goal),
            reward=float(reward),
            terminated=terminated,
            truncated=(not terminated) and self._t >= self.info.max_episode_steps,
            crashed=flip,
            success=self._reached,
        )

    @property
    def xy(self) -> np.ndarray:
        """The torso's x, y (m)."""
        return np.array(self.env.data.qpos[:2], dtype=np.float64)

    def close(self) -> None:
        self.env.close()


FAMILY = TaskFamily(infos=INFOS, make=lambda name, observation: AntGoalTask(name))
