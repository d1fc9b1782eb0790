"""The driving tasks: highway-env scenes (higoc.envs.scenes) behind the Task interface
(higoc.envs.base; the registry, higoc.envs.tasks, gathers `FAMILY`), with continuous
acceleration + steering at 10 Hz, a 0.1 s step as in the paper.

- ``roundabout``: roundabout-v0's scene (ego enters from the south and leaves to the north).
  Observation: Kinematics of the ego and the 4 nearest vehicles, features
  (presence, x, y, vx, vy, cos_h, sin_h), normalised to [-1, 1] (x, y by 100 m, vx, vy by
  15 m/s for the ego; the others are relative to the ego), flattened: 35 dims.
  Reward per step in [0, 1], paying safety and efficiency as the paper's CARLA reward does
  (a faster car on the road earns more, a crash earns nothing and ends the episode):
  highway-env's roundabout terms, collision -1 and high speed +3 (ROUNDABOUT_REWARD_WEIGHTS),
  mapped to [0, 1] between the two and times on-road, i.e.
  on_road * (1 - crashed) * (1 + 3 f) / 4 with f = speed / the lane's speed limit (20 m/s on
  every lane of the scene, highway-env's default), clipped to [0, 1]. Stopped on the road:
  0.25 per step; at the limit: 1. (Until task version 2 the speed term was re-based to
  8-16 m/s with weight 0.2: every surviving step at up to 8 m/s paid 0.833, so the return was
  survival time, and a car that stopped and waited out the episode scored NS 99.)
  The weight 3, against the alternatives, measured on the behaviour table's 50 episodes
  (reset seeds 0..49, higoc.envs.behaviour; NS against that table's expert and random), for a
  car that brakes to a stop and waits out the episode, and for the medium driver (faster than
  the expert, 10.2 m/s against 7.9, and crashing in 36 % of its episodes against 8 %):
  speed weight 1 (stopped earns 1/2 per step): stopping NS 71, medium 84; weight 2: 52, 88;
  weight 3: 40, 91; weight 4: 31, 93; speed alone (stopped earns 0): -15, 105, i.e. the crashing
  driver beats the expert and safety no longer counts. 3 makes waiting cost more than half the
  expert's margin over random while a crash still forfeits at least a quarter of the limit's
  pay for every step left.
  Success: the ego reached its exit road without a crash.
  Both driving tasks end on a collision: with a vehicle, or leaving the road (the ego's centre
  more than OFF_ROAD_MARGIN = 1 m beyond the edge of every lane, `off_road`), which counts as a
  collision; otherwise at the time limit. The reward's on-road term stays highway-env's own
  (0 as soon as the centre is past the edge).
- ``intersection``: intersection-v0's 4-way crossing with continuous actions, standing in for
  the paper's whole-town map: 10 vehicles at start, spawn probability 0.3 per step (the
  configuration the behaviour policies were measured on, below and in higoc.envs.behaviour). Ego
  enters from the south and drives straight across (destination "o2"), crossing both
  directions of the other road; 20 s episodes. A denser scene with a left turn is a harder
  stand-in; it needs its behaviour policies re-measured (expert > medium > random) first. 8 vehicles observed: 56 dims. Reward per step in [0, 1]: 1 once
  arrived (25 m down the exit road, sticky), else 0.5 * speed (0-9 m/s mapped to 0-1), 0 when
  crashed or off-road. Only a crash terminates (arrival keeps paying, so arriving early
  returns more than dawdling). Success: arrived. Speed pays here as it stands (measured over
  20 episodes, reset seeds 0..19): a car that brakes to a stop returns 5.3, the expert capped
  at 3 m/s 17.8, capped at 5 m/s 36.9, the expert 115.7, the random driver 19.2.

  Distance for both: d(s, g) over the ego's (x, y, vx, vy) features only (the first row; 0
  elsewhere), weighted so that d = 1 is 10 m off in position or 5 m/s off in velocity
  (weights 10, 10 and range/5 on the normalised features): a sub-goal says where the ego
  should be and how fast; the other vehicles are not the agent's to reach.

The scenes' classes are imported when a `DrivingTask` is built: importing this module loads
no highway-env.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from higoc.envs.base import Step, Task, TaskError, TaskFamily, TaskInfo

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


INFOS: dict[str, TaskInfo] = {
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
}

_LANE_AHEAD_M = 10.0  # LANE_FEATURES' bend to come, this far along the lane


# roundabout's reward weights, by highway-env's config keys (RoundaboutContinuous._rewards has
# the terms): a crash -1, speed 3 (0 at standstill .. 1 at the lane's limit). Normalised to
# [0, 1] between the two, a car stopped on the road earns 1/4 per step, one at the limit 1, a
# crashed or off-road one 0. Why 3: the module docstring's measurements.
ROUNDABOUT_REWARD_WEIGHTS: dict[str, float] = {"collision_reward": -1.0, "high_speed_reward": 3.0}


def _driving_config(name: str, observation: str) -> dict[str, Any]:
    """highway-env's config of the scene, run with ``observation``'s code (observation_impl)."""
    continuous = {"type": "ContinuousAction", "longitudinal": True, "lateral": True}
    if name == "roundabout":
        return {
            "higoc_observation": observation,
            "observation": {
                "type": "Kinematics",
                "vehicles_count": ROUNDABOUT_VEHICLES,
                "features": list(DRIVING_FEATURES),
                "absolute": False,
                "normalize": True,
                "clip": True,
                "order": "sorted",
                "features_range": {"x": [-100, 100], "y": [-100, 100], "vx": [-15, 15], "vy": [-15, 15]},
            },
            "action": continuous,
            "policy_frequency": POLICY_HZ,
            "simulation_frequency": 10,
            "duration": 11,
            "normalize_reward": True,
            **ROUNDABOUT_REWARD_WEIGHTS,
        }
    return {
        "observation": {
            "type": "Kinematics",
            "vehicles_count": INTERSECTION_VEHICLES,
            "features": list(DRIVING_FEATURES),
            "absolute": False,
            "normalize": True,
            "clip": True,
            "order": "sorted",
            "features_range": {"x": [-100, 100], "y": [-100, 100], "vx": [-20, 20], "vy": [-20, 20]},
        },
        "action": continuous,
        "policy_frequency": POLICY_HZ,
        "simulation_frequency": 10,
        "duration": 20,
        "destination": "o2",
        "initial_vehicle_count": 10,
        "spawn_probability": 0.3,
        "normalize_reward": True,
        "other_vehicles_type": "higoc.envs.scenes.IntersectionIDMMemo"
        if observation == "numpy"
        else "higoc.envs.scenes.IntersectionIDM",
        "higoc_observation": observation,
    }


OFF_ROAD_MARGIN = 1.0  # m beyond every lane's edge at which a driving episode ends (a collision)


def off_road(ego: Any, margin: float = OFF_ROAD_MARGIN) -> bool:
    """The ego's centre lies more than ``margin`` beyond the edge of every lane of its road.

    Judged by position alone, against the whole network. highway-env's own lane of a vehicle
    (`Vehicle.lane`) is the closest by position *and* heading, so a car crossing at an angle
    onto the pavement of another lane (an entry lane beside the ring) would otherwise count as
    off the road while it is on it. The ego's own lane is tried first: it answers nearly
    every step, and the whole network is searched only when the ego is beyond it.
    """
    position = ego.position
    if ego.lane.on_lane(position, margin=margin):
        return False
    return not any(
        lane.on_lane(position, margin=margin)
        for tos in ego.road.network.graph.values()
        for lanes in tos.values()
        for lane in lanes
    )


OBSERVATIONS = ("numpy", "highway-env")  # how a driving task computes its kinematics observation


def observation_impl(choice: str | None = None) -> str:
    """The driving observation's implementation: ``choice``, else ``$HIGOC_OBSERVATION``, else
    "numpy". "highway-env" runs highway-env's own code; "numpy" its equal replacements in
    higoc.envs.highway_fast (the observation without pandas, the lane lookup, the right-of-way
    check's predictions): the same episodes, 5-9x faster (BENCHMARKS.md)."""
    impl = choice if choice is not None else os.environ.get("HIGOC_OBSERVATION", "numpy")
    if impl not in OBSERVATIONS:
        raise TaskError(f"observation: must be one of {', '.join(OBSERVATIONS)}, got {impl!r}")
    return impl


def lane_features(ego: Any) -> np.ndarray:
    """LANE_FEATURES of the ego against its current lane (highway-env's closest lane by
    position and heading, as its on-road test uses)."""
    lane = ego.lane
    longitudinal, lateral = lane.local_coordinates(ego.position)
    half_width = lane.width_at(longitudinal) / 2.0
    heading_off = ego.heading - lane.heading_at(longitudinal)
    bend = lane.heading_at(longitudinal + _LANE_AHEAD_M) - ego.heading
    return np.array(
        [np.clip(lateral / half_width, -2.0, 2.0), math.sin(heading_off), math.sin(bend)],
        dtype=np.float32,
    )


class DrivingTask(Task):
    """A highway-env scene behind the Task interface (``env`` is the raw highway-env env)."""

    def __init__(self, name: str, observation: str | None = None) -> None:
        super().__init__(INFOS[name])
        self.observation = observation_impl(observation)
        from higoc.envs.scenes import SCENES  # loads highway-env

        self.env = SCENES[self.info.scene](config=_driving_config(self.info.scene, self.observation))
        self.env.unwrapped.enable_auto_render = False
        self._stayed_on_road = True

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self.env.reset(seed=int(seed))
        self._t = 0
        self._stayed_on_road = True
        return self._flat(obs)

    def step(self, action: np.ndarray) -> Step:
        a = self._check_action(action)
        obs, reward, terminated, truncated, info = self.env.step(a)
        self._t += 1
        ego = self.env.vehicle
        self._stayed_on_road = self._stayed_on_road and bool(ego.on_road)
        # leaving the road is a collision (with the kerb, the island, the verge) and ends the
        # episode: in highway-env the off-road plane is open, reward 0 but nothing to hit, and
        # offline critics valued those states, never seen in the data, above the road. Off the
        # road means the ego's centre OFF_ROAD_MARGIN beyond the edge of every lane (the car
        # wholly over the edge line; `off_road`); the behaviour policies' wobbles stay within
        # 0.4 m of their lane's edge.
        # Not once the intersection's ego has arrived: arrival is an absorbing success, and
        # past the exit road's end (100 m on) the nearest lane is the oncoming entry lane,
        # beside which the ego would count as off the road
        left_road = not self._arrived() and off_road(ego)
        crashed = bool(info.get("crashed", False)) or left_road
        terminated = bool(terminated) or crashed
        truncated = bool(truncated) or self._t >= self.info.max_episode_steps
        return Step(
            obs=self._flat(obs),
            reward=float(reward),
            terminated=terminated,
            truncated=truncated and not terminated,
            crashed=crashed,
            success=self._success(),
            off_road=left_road,
        )

    def _arrived(self) -> bool:
        """The intersection's ego has arrived (sticky; higoc.envs.scenes.IntersectionDense)."""
        return self.info.scene == "intersection" and bool(getattr(self.env, "arrived", False))

    def _success(self) -> bool:
        ego = self.env.vehicle
        if ego.crashed:
            return False
        if self.info.scene == "roundabout":
            # on the exit branch, having stayed on the road all along (random driving can
            # cross the roundabout's centre off-road and land near the exit)
            return self._stayed_on_road and ego.lane_index[0] in ("nx", "nxs")
        return bool(self.env.has_arrived(ego))

    def _flat(self, obs: np.ndarray) -> np.ndarray:
        flat = np.asarray(obs, dtype=np.float32).reshape(-1)  # (vehicles * features,)
        if not self.info.lane_features:
            return flat
        return np.concatenate([flat, lane_features(self.env.vehicle)])

    def close(self) -> None:
        self.env.close()


FAMILY = TaskFamily(infos=INFOS, make=DrivingTask)
