"""Behaviour policies that generate the offline datasets: expert, medium and random per task.

Nothing can be downloaded here, so, as the paper did, the data comes from behaviour policies
run locally. They are scripted controllers that read the simulator's state through the Task
(privileged information the learned agents never see); the datasets record only the Task's
observations and the actions taken.

- driving expert: a "shadow IDM" (an IDMVehicle placed at the ego's pose each step, following
  the ego's route; its acceleration and steering become the action) plus a conflict check:
  every vehicle's route is extrapolated at constant speed over a 3 s horizon, and the ego's
  along its own route at max(speed, 6 m/s); if any other vehicle comes within 7 m ahead/behind
  and 3 m to the side of the ego at the same instant (vehicles behind the ego in its own lane excluded: they follow it), the
  ego brakes. At the roundabout entry this is gap acceptance: it stops until the circulating
  traffic is clear. At the intersection it applies only before the crossing box: once in
  it, the ego commits (stopping there blocks the crossing and highway-env's traffic jams).
- driving medium: the same controller, noisy (Gaussian action noise 0.3, and 10 % uniformly
  random actions) and, at the roundabout, careless (1 s horizon, 5 m); at the intersection,
  where carelessness is lucky as often as not, hesitant instead (full braking on 25 % of its
  steps).
- maze expert: waypoint following on the maze's cell graph: BFS shortest path over free cells
  from the point's cell to the goal cell, a PD controller towards the next cell's centre (the
  goal itself in the last cell).
- maze medium: the same follower with action noise 0.5 and 25 % random actions, which first
  visits a random free cell in half of its episodes (undirected play, as D4RL's "play" data):
  it still reaches the goal, later (a lower return) and over a wider spread of states.
  These are data.behaviour "scripted"; D4RL antmaze's undirected data ("diverse", "play":
  random starts, self-chosen goals, 1000-step trajectories) is higoc.envs.undirected.
- random: uniform actions in [-1, 1]^act_dim, every task.

Measured over 50 episodes each (`python -m higoc.envs.behaviour`: evaluation seed 0, so reset
seeds 0..49, behaviour seed 0; 2-core dev machine):

    task               quality   mean return   collision rate   success rate
    roundabout         expert        57.92          0.08            0.62
    roundabout         medium        53.91          0.36            0.42
    roundabout         random        11.27          1.00            0.00
    intersection       expert       113.48          0.04            0.80
    intersection       medium        73.97          0.30            0.54
    intersection       random         9.19          1.00            0.00
    pointmaze-umaze    expert      -119.52          0               1.00
    pointmaze-umaze    medium      -139.54          0               1.00
    pointmaze-umaze    random      -300.00          0               0.00
    pointmaze-medium   expert      -194.32          0               1.00
    pointmaze-medium   medium      -246.64          0               1.00
    pointmaze-medium   random      -600.00          0               0.00
    pointmaze-large    expert      -334.30          0               1.00
    pointmaze-large    medium      -439.36          0               1.00
    pointmaze-large    random      -800.00          0               0.00

(roundabout success = reached the exit branch on-road within the 11 s episode.) Driving
episodes end when the ego leaves the road (higoc.envs.driving, OFF_ROAD_MARGIN; not after arriving
at the intersection), so the random driver no longer scores by crossing the island or
driving straight across the verge: it leaves the road in nearly every episode. Measured
2026-12-15 with that rule; the standard roundabout dataset's references (seed 0;
docs/results-scripted.md) were expert 91.0 and random 13.6 over 50 episodes under that day's reward.
The roundabout rows (and roundabout-lane's, the same episodes) re-measured 2026-12-16 under
task version 2's reward, which pays speed up to the lane's limit (higoc.envs.driving): the
episodes are the same, the returns lower (a surviving step pays 0.25 to 1 by speed, where it
paid 0.833 at any speed up to 8 m/s; before: expert 92.04, medium 75.43, random 17.16). The
medium driver, faster than the expert (10.2 m/s on average against 7.9) but crashing more,
now lies closer to it: NS 91 against 78 before.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from higoc.envs.driving import DrivingTask
from higoc.envs.mazes import MazeTask
from higoc.envs.tasks import Task

Quality = Literal["expert", "medium", "random"]
QUALITIES: tuple[str, ...] = ("expert", "medium", "random")

# (mean return, collision rate, success rate) over 50 episodes: the table above, as data
MEASURED: dict[str, dict[str, tuple[float, float, float]]] = {
    # roundabout and roundabout-lane: 2026-12-16, task version 2 (the reward pays speed)
    "roundabout": {"expert": (57.92, 0.08, 0.62), "medium": (53.91, 0.36, 0.42), "random": (11.27, 1.00, 0.00)},
    # the same scene, seeds and behaviour policies: the same episodes as "roundabout"
    "roundabout-lane": {"expert": (57.92, 0.08, 0.62), "medium": (53.91, 0.36, 0.42), "random": (11.27, 1.00, 0.00)},
    "intersection": {"expert": (113.48, 0.04, 0.80), "medium": (73.97, 0.30, 0.54), "random": (9.19, 1.00, 0.00)},
    "pointmaze-umaze": {"expert": (-119.52, 0.0, 1.0), "medium": (-139.54, 0.0, 1.0), "random": (-300.0, 0.0, 0.0)},
    "pointmaze-medium": {"expert": (-194.32, 0.0, 1.0), "medium": (-246.64, 0.0, 1.0), "random": (-600.0, 0.0, 0.0)},
    "pointmaze-large": {"expert": (-334.30, 0.0, 1.0), "medium": (-439.36, 0.0, 1.0), "random": (-800.0, 0.0, 0.0)},
}


class RandomAgent:
    """Uniform actions in [-1, 1]^act_dim."""

    def __init__(self, act_dim: int, rng: np.random.Generator) -> None:
        self.act_dim = act_dim
        self.rng = rng

    def reset(self, obs: np.ndarray) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)


class _Noisy:
    """Gaussian action noise and epsilon-random actions on top of a controller."""

    def __init__(self, rng: np.random.Generator, noise_std: float, epsilon: float) -> None:
        self.rng = rng
        self.noise_std = noise_std
        self.epsilon = epsilon

    def _perturb(self, action: np.ndarray) -> np.ndarray:
        if self.epsilon > 0 and self.rng.random() < self.epsilon:
            return self.rng.uniform(-1.0, 1.0, action.shape).astype(np.float32)
        if self.noise_std > 0:
            action = action + self.rng.normal(0.0, self.noise_std, action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class ShadowIDMAgent(_Noisy):
    """IDM + route following + a constant-speed conflict check (see the module docstring)."""

    ACC_RANGE = 5.0  # ContinuousAction's default acceleration range, m/s^2
    STEER_RANGE = np.pi / 4  # ContinuousAction's default steering range, rad

    def __init__(
        self,
        task: DrivingTask,
        rng: np.random.Generator,
        *,
        horizon_s: float = 3.0,
        safe_distance: float = 7.0,
        safe_width: float = 3.0,
        min_go_speed: float = 6.0,
        target_speed: float = 14.0,
        noise_std: float = 0.0,
        epsilon: float = 0.0,
        brake_prob: float = 0.0,
    ) -> None:
        super().__init__(rng, noise_std, epsilon)
        self.task = task
        self.brake_prob = brake_prob
        self.horizon_s = horizon_s
        self.safe_distance = safe_distance
        self.safe_width = safe_width
        self.min_go_speed = min_go_speed
        self.target_speed = target_speed
        self.times = np.arange(0.25, horizon_s + 1e-9, 0.25)
        self.shadow: Any = None  # highway_env IDMVehicle, built at each reset
        self.destination = "nxs" if task.info.scene == "roundabout" else "o2"

    def reset(self, obs: np.ndarray) -> None:
        from highway_env.vehicle.behavior import IDMVehicle

        ego = self.task.env.vehicle
        shadow = IDMVehicle(
            self.task.env.road,
            ego.position.copy(),
            heading=ego.heading,
            speed=ego.speed,
            target_speed=self.target_speed,
            enable_lane_change=False,
        )
        shadow.plan_route_to(self.destination)
        self.shadow = shadow

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.shadow is None:
            self.reset(obs)
        env = self.task.env
        ego = env.vehicle
        road = env.road
        shadow = self.shadow
        assert shadow is not None
        shadow.position = ego.position.copy()
        shadow.heading = ego.heading
        shadow.speed = ego.speed
        shadow.lane_index = ego.lane_index
        shadow.lane = ego.lane
        # swap the shadow in for the ego so IDM does not take the ego as its own leader
        idx = road.vehicles.index(ego)
        road.vehicles[idx] = shadow
        try:
            shadow.act()
            acc = float(shadow.action["acceleration"])
            steer = float(shadow.action["steering"])
            committed = self.task.info.scene == "intersection" and ego.lane_index[0][:2] in ("ir", "il")
            # inside the crossing box (or past it) stopping only blocks it: commit, and leave
            # leaders to IDM; the gap is accepted or refused before the stop line
            if not committed and self._conflict(shadow, road.vehicles, idx):
                acc = min(acc, -self.ACC_RANGE)
        finally:
            road.vehicles[idx] = ego
        # never command reversing: braking stops at speed 0 within one step (the plain
        # Vehicle of ContinuousAction would otherwise roll backwards)
        acc = max(acc, -max(float(ego.speed), 0.0) / self.task.info.step_period_s)
        if self.brake_prob > 0 and self.rng.random() < self.brake_prob:
            acc = -self.ACC_RANGE
        action = np.array([acc / self.ACC_RANGE, steer / self.STEER_RANGE], dtype=np.float32)
        return self._perturb(np.clip(action, -1.0, 1.0))

    def _conflict(self, shadow: object, vehicles: list, ego_idx: int) -> bool:
        """True when, going on at max(speed, min_go_speed), some vehicle gets too close."""
        speed = shadow.speed  # type: ignore[attr-defined]
        shadow.speed = max(speed, self.min_go_speed)  # type: ignore[attr-defined]
        try:
            ego_path, ego_heading = self._predict(shadow)  # (len(times), 2), (len(times),)
        finally:
            shadow.speed = speed  # type: ignore[attr-defined]
        ego_pos = np.asarray(shadow.position)  # type: ignore[attr-defined]
        reach = self.horizon_s * 20.0 + 20.0
        for j, v in enumerate(vehicles):
            if j == ego_idx or np.linalg.norm(v.position - ego_pos) > reach:
                continue
            if v.lane_index == shadow.lane_index:  # type: ignore[attr-defined]
                # same lane: the follower is responsible; a leader is IDM's business
                continue
            path, _ = self._predict(v)
            rel = path - ego_path  # (len(times), 2)
            # in the ego's frame at each instant: a car in the next lane (4 m to the side) is
            # no conflict, one crossing the ego's path is
            along = np.abs(rel[:, 0] * np.cos(ego_heading) + rel[:, 1] * np.sin(ego_heading))
            across = np.abs(-rel[:, 0] * np.sin(ego_heading) + rel[:, 1] * np.cos(ego_heading))
            if np.any((along < self.safe_distance) & (across < self.safe_width)):
                return True
        return False

    def _predict(self, v: object) -> tuple[np.ndarray, np.ndarray]:
        """Positions (len(times), 2) and headings (len(times),) of ``v`` at self.times: along
        its route, else straight on at constant velocity."""
        if getattr(v, "route", None) and hasattr(v, "predict_trajectory_constant_speed"):
            try:
                path, headings = v.predict_trajectory_constant_speed(self.times)
                return np.asarray(path), np.asarray(headings)
            except (IndexError, KeyError):
                pass  # a route lane id that does not exist on the next road: go straight
        pos = np.asarray(v.position)  # type: ignore[attr-defined]
        vel = np.asarray(v.velocity)  # type: ignore[attr-defined]
        heading = float(v.heading)  # type: ignore[attr-defined]
        return pos[None, :] + self.times[:, None] * vel[None, :], np.full(len(self.times), heading)


class MazeWaypointAgent(_Noisy):
    """BFS on the cell graph + PD control towards the next cell centre."""

    def __init__(
        self,
        task: MazeTask,
        rng: np.random.Generator,
        *,
        kp: float = 10.0,
        kd: float = 1.0,
        noise_std: float = 0.0,
        epsilon: float = 0.0,
        detour_prob: float = 0.0,
    ) -> None:
        super().__init__(rng, noise_std, epsilon)
        self.task = task
        self.kp = kp
        self.kd = kd
        self.detour_prob = detour_prob
        self.free = [(i, j) for i, row in enumerate(task.maze_map) for j, c in enumerate(row) if c == 0]
        self.targets: list[tuple[int, int] | None] = [None]

    def reset(self, obs: np.ndarray) -> None:
        # None = the task's goal; a detour cell first, with probability detour_prob
        self.targets = [None]
        if self.detour_prob > 0 and self.rng.random() < self.detour_prob:
            self.targets.insert(0, self.free[int(self.rng.integers(len(self.free)))])

    def act(self, obs: np.ndarray) -> np.ndarray:
        xy, vel, goal_xy = obs[0:2].astype(np.float64), obs[2:4].astype(np.float64), obs[4:6].astype(np.float64)
        here = self.task.cell_of(xy)
        target_cell = self.targets[0]
        if target_cell is not None and here == target_cell:
            self.targets.pop(0)
            target_cell = self.targets[0]
        goal_cell = self.task.cell_of(goal_xy) if target_cell is None else target_cell
        path = self.task.shortest_path(here, goal_cell)
        if len(path) <= 1:
            point = goal_xy if target_cell is None else self.task.cell_center(goal_cell)
        else:
            point = self.task.cell_center(path[1])
            if len(path) == 2 and target_cell is None:
                point = goal_xy
        action = self.kp * (point - xy) - self.kd * vel
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        return self._perturb(action)


def make_behaviour(task: Task, quality: str, seed: int) -> ShadowIDMAgent | MazeWaypointAgent | RandomAgent:
    """The behaviour policy of ``quality`` for ``task``; its randomness comes from ``seed``."""
    if quality not in QUALITIES:
        raise ValueError(f"quality: must be one of {', '.join(QUALITIES)}, got {quality!r}")
    rng = np.random.default_rng(seed)
    if quality == "random":
        return RandomAgent(task.info.act_dim, rng)
    if isinstance(task, DrivingTask):
        # the crossing box is ~28 m from the stop line: a gap must last that long
        horizon = 5.0 if task.info.scene == "intersection" else 3.0
        if quality == "expert":
            return ShadowIDMAgent(task, rng, horizon_s=horizon)
        if task.info.scene == "intersection":
            # careless there means lucky as often as not (the expert loses time waiting for
            # gaps): the medium driver hesitates instead (brakes on a quarter of its steps)
            return ShadowIDMAgent(task, rng, horizon_s=horizon, noise_std=0.3, epsilon=0.1, brake_prob=0.25)
        return ShadowIDMAgent(task, rng, horizon_s=1.0, safe_distance=5.0, noise_std=0.3, epsilon=0.1)
    if isinstance(task, MazeTask):
        if quality == "expert":
            return MazeWaypointAgent(task, rng)
        return MazeWaypointAgent(task, rng, noise_std=0.5, epsilon=0.25, detour_prob=0.5)
    raise ValueError(f"task: no behaviour policies for {task.info.name!r}")


def measure(names: list[str], episodes: int, seed: int) -> dict[str, dict[str, tuple[float, float, float]]]:
    """(mean return, collision rate, success rate) of each quality on each task."""
    from higoc.envs.evaluation import evaluate
    from higoc.envs.tasks import make_task

    table: dict[str, dict[str, tuple[float, float, float]]] = {}
    for name in names:
        task = make_task(name)
        try:
            table[name] = {}
            for q in QUALITIES:
                res = evaluate(make_behaviour(task, q, seed), task, episodes, seed, 0.0, 1.0)
                table[name][q] = (res.mean_return, res.collision_rate, res.success_rate)
                print(
                    f"{name:18s} {q:7s} return {res.mean_return:9.2f}  collision {res.collision_rate:.2f}  "
                    f"success {res.success_rate:.2f}  ({res.wall_time_s:.0f} s)",
                    flush=True,
                )
        finally:
            task.close()
    return table


if __name__ == "__main__":
    import sys

    from higoc.config import TASKS

    measure(sys.argv[1:] or list(TASKS), episodes=50, seed=0)
