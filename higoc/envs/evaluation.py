"""The evaluation protocol (paper 5.A.4): roll an agent out on a task, report normalized score,
collision rate and success rate. Used for the behaviour policies' reference scores (higoc.data.datasets)
and for every trained agent (higoc.pipeline).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from higoc.envs.tasks import Step, Task, make_task


class Agent(Protocol):
    """Anything that acts: told the first observation of each episode, then asked for actions."""

    def reset(self, obs: np.ndarray) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


class EpisodeObserver(Protocol):
    """Watches the protocol's episodes as they run (higoc.viz draws one from it); it only reads:
    the episodes, their seeds and actions are the same with or without one."""

    def episode_start(self, episode: int, env: Task, agent: Agent, obs: np.ndarray) -> None: ...

    def step(self, episode: int, t: int, env: Task, agent: Agent, step: Step, ret: float) -> None: ...


@dataclass
class EvalResult:
    """Per-episode outcomes and their summaries."""

    returns: list[float]
    crashes: list[bool]
    successes: list[bool]
    mean_return: float
    normalized_score: float
    collision_rate: float
    success_rate: float
    episodes: int
    env_steps: int
    wall_time_s: float
    lengths: list[int] = field(default_factory=list)
    # episodes that left the road (driving): a part of the collisions, which count leaving the
    # road as a crash; reported beside collision_rate so that the two can be told apart
    off_roads: list[bool] = field(default_factory=list)
    off_road_rate: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def metrics(self) -> dict[str, float]:
        """The namespaced summary metrics (eval/...)."""
        return {
            "eval/mean_return": self.mean_return,
            "eval/normalized_score": self.normalized_score,
            "eval/collision_rate": self.collision_rate,
            "eval/success_rate": self.success_rate,
        }


def normalized_score(ret: float, random_return: float, expert_return: float) -> float:
    """NS = 100 * (R - R_random) / (R_expert - R_random) (paper 5.A.4, from D4RL).

    Raises ValueError when the two reference returns coincide (the score is undefined).
    """
    span = float(expert_return) - float(random_return)
    if abs(span) < 1e-12:
        raise ValueError(
            f"expert_return: must differ from random_return for a normalized score (both {float(expert_return)})"
        )
    return 100.0 * (float(ret) - float(random_return)) / span


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of evaluation episode ``episode`` under evaluation seed ``seed``."""
    return int(seed) * 1000 + int(episode)


def evaluate(
    agent: Agent,
    task: str | Task,
    episodes: int,
    seed: int,
    random_return: float,
    expert_return: float,
    progress: bool = False,
    observer: EpisodeObserver | None = None,
) -> EvalResult:
    """Run ``episodes`` episodes; episode i resets the task with seed ``seed * 1000 + i``.

    An episode ends when the task terminates (crash, maze goal) or truncates (time limit).
    A crash anywhere in an episode counts it as a collision; success is the task's flag on
    the last step. ``task`` may be a name (a fresh task, closed afterwards) or a Task.
    ``observer`` is told each episode's start and every step (``ret``: the return so far).
    The normalized score is computed from the mean return; with equal reference returns
    (undefined score) it is NaN.
    """
    if episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {episodes}")
    own = isinstance(task, str)
    env = make_task(task) if isinstance(task, str) else task
    returns: list[float] = []
    crashes: list[bool] = []
    successes: list[bool] = []
    off_roads: list[bool] = []
    lengths: list[int] = []
    steps = 0
    start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"eval {env.info.name}", unit="ep")
    try:
        for i in range(episodes):
            obs = env.reset(episode_seed(seed, i))
            agent.reset(obs)
            if observer is not None:
                observer.episode_start(i, env, agent, obs)
            ret, crashed, left_road, n = 0.0, False, False, 0
            while True:
                step = env.step(np.asarray(agent.act(obs), dtype=np.float32))
                ret += step.reward
                crashed = crashed or step.crashed
                left_road = left_road or step.off_road
                if observer is not None:
                    observer.step(i, n, env, agent, step, ret)
                n += 1
                obs = step.obs
                if step.terminated or step.truncated:
                    break
            returns.append(ret)
            crashes.append(crashed)
            successes.append(bool(step.success))
            off_roads.append(left_road)
            lengths.append(n)
            steps += n
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if own:
            env.close()
    mean_return = float(np.mean(returns))
    try:
        ns = normalized_score(mean_return, random_return, expert_return)
    except ValueError:
        ns = float("nan")
    return EvalResult(
        returns=returns,
        crashes=crashes,
        successes=successes,
        mean_return=mean_return,
        normalized_score=ns,
        collision_rate=float(np.mean(crashes)),
        success_rate=float(np.mean(successes)),
        episodes=episodes,
        env_steps=steps,
        wall_time_s=time.perf_counter() - start,
        lengths=lengths,
        off_roads=off_roads,
        off_road_rate=float(np.mean(off_roads)),
    )
