"""Offline datasets: collected from a behaviour policy on a task, saved as one versioned .npz.

Stage 1 of the pipeline (dataset -> goal model -> policy -> evaluation). The file holds the
arrays below plus a JSON metadata string; it is written atomically and loaded without
pickle, and every check a loader can make is made, so a corrupt or foreign file fails with a
message naming what is wrong.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from higoc.atomic import write_atomic
from higoc.data.coverage import position_coverage
from higoc.envs.ant import up_z
from higoc.envs.antmaze import D4RL_REFERENCES, AntMazeTask
from higoc.envs.antmaze_data import ACTION_NOISE, AntPolicy, make_ant_undirected
from higoc.envs.antmaze_data import describe as describe_ant
from higoc.envs.behaviour import make_behaviour
from higoc.envs.evaluation import Agent, EvalResult, evaluate
from higoc.envs.mazes import MazeBase
from higoc.envs.tasks import Task, make_task, task_info
from higoc.envs.undirected import EPISODE_STEPS, describe, make_undirected, within

FORMAT_VERSION = 1
FORMAT_NAME = "higoc-dataset"

# Reset seeds, three disjoint ranges, so no evaluation episode replays a training episode:
# evaluation (higoc.envs.evaluation.episode_seed): seed * 1000 + i, below 10^9 for seeds < 10^6;
# reference scores: evaluations under seed REFERENCE_SEED_OFFSET + data seed, i.e. from 10^9;
# collection: COLLECTION_SEED_BASE + data seed * 100_000 + i, from 3 * 10^9 (< 2^32).
REFERENCE_SEED_OFFSET = 1_000_000
COLLECTION_SEED_BASE = 3_000_000_000


def collection_seed(seed: int, episode: int) -> int:
    """Reset seed of collected episode ``episode`` under data seed ``seed``."""
    if not 0 <= seed < 12_000 or not 0 <= episode < 100_000:
        raise ValueError(f"seed: collection needs 0 <= seed < 12000 and < 100000 episodes, got {seed}, {episode}")
    return COLLECTION_SEED_BASE + seed * 100_000 + episode


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names the file and the problem."""


@dataclass
class DatasetMeta:
    task: str
    quality: str
    behaviour: str  # which controller, in words
    episodes: int
    seed: int
    format_version: int
    random_return: float  # mean return of the uniform-random policy (reference_episodes)
    expert_return: float  # mean return of the expert behaviour policy (reference_episodes)
    behaviour_return: float  # mean return of the episodes in this dataset
    behaviour_collision_rate: float
    behaviour_success_rate: float
    reference_episodes: int = 0
    transitions: int = 0
    # the code that computed the observations (higoc.envs.driving.observation_impl for driving):
    # "numpy" or "highway-env" (equal arrays); "gymnasium-robotics" for mazes; "" if not recorded
    observation: str = ""
    # how the behaviour was made, beyond its name: for data.behaviour "sac" the run's key, which
    # checkpoint (env steps) the data used and its return, and where the rules put the expert
    # and medium checkpoints (higoc.algos.sac.sac_dataset); for "minari" the dataset's id, the
    # hash of its files, its environment and where the references came from
    # (higoc.data.minari_io); empty for the scripted controllers
    source: dict[str, Any] = field(default_factory=dict)
    # where the behaviour came from (config data.behaviour): scripted | sac | diverse | play | minari
    behaviour_source: str = "scripted"
    # coverage (mazes; None for driving and for files written before these were recorded):
    # the share of episodes that pass within the success radius of the task's goal at some step
    # (a reward-0 step), and the share that start within one cell (Chebyshev) of the task's
    # start cell (1 for scripted data, 0 for undirected data by construction)
    goal_reached_fraction: float | None = None
    start_near_start_fraction: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def references(self) -> dict[str, Any]:
        """What a normalized score against this dataset is relative to (higoc.envs.evaluation's
        NS = 100 (R - random_return) / (expert_return - random_return)): both reference returns
        and the policies that made them, and the data's own policy's return and NS. NS is always
        relative to the task's expert, on medium data too, never to the data's own policy
        (divide by behaviour_ns / 100 for that reading). Every evaluation result carries it."""
        random = _BEHAVIOUR_NAMES[("driving", "random")]
        extra: dict[str, Any] = {}
        if self.behaviour_source == "sac":
            steps = self.source.get("expert_env_steps")
            expert = f"the SAC run's expert checkpoint at {steps} env steps, deterministic actions"
        elif self.behaviour_source == "minari":
            # higoc.data.minari_io: the Minari dataset's own ref_min_score / ref_max_score, or
            # measured on the task as below, the words saying which and why
            random, expert = str(self.source.get("random", random)), str(self.source.get("expert", ""))
            extra = {
                "minari_dataset": self.source.get("minari_dataset"),
                "references_from": self.source.get("references_from"),
            }
        elif task_info(self.task).kind == "antmaze":  # collect_antmaze_dataset: D4RL's fixed references
            expert = (
                f"D4RL's antmaze ref_max_score {self.expert_return:g}: the return of an episode that reaches the goal"
            )
            random = f"D4RL's antmaze ref_min_score {self.random_return:g}: the return of an episode that does not"
        else:  # collect_dataset's reference_returns: the scripted expert, whatever the data's source
            expert = f"{_BEHAVIOUR_NAMES[(task_info(self.task).kind, 'expert')]} (higoc.envs.behaviour's expert)"
        span = self.expert_return - self.random_return
        own_ns = abs(span) >= 1e-12 and self.source.get("rewards_as_task", True) is not False
        return {
            "task": self.task,
            "quality": self.quality,
            "behaviour_source": self.behaviour_source,
            "random_return": float(self.random_return),
            "random": random,
            "expert_return": float(self.expert_return),
            "expert": expert,
            "reference_episodes": int(self.reference_episodes),
            "relative_to": "expert",
            "behaviour_return": float(self.behaviour_return),
            # None where the data's rewards are not the task's (a Minari dataset of PointMaze's own reward)
            "behaviour_ns": 100.0 * (self.behaviour_return - self.random_return) / span if own_ns else None,
            **extra,
        }


_ARRAYS: dict[str, tuple[type, int]] = {
    # name: (dtype, ndim); T = transitions, E = episodes
    "observations": (np.float32, 2),
    "actions": (np.float32, 2),
    "rewards": (np.float32, 1),
    "next_observations": (np.float32, 2),
    "terminals": (np.bool_, 1),
    "timeouts": (np.bool_, 1),
    "collisions": (np.bool_, 1),
    "episode_starts": (np.int64, 1),
}


@dataclass
class Dataset:
    observations: np.ndarray  # (T, obs_dim) float32
    actions: np.ndarray  # (T, act_dim) float32
    rewards: np.ndarray  # (T,) float32
    next_observations: np.ndarray  # (T, obs_dim) float32
    terminals: np.ndarray  # (T,) bool: the MDP ended at this step (crash, maze goal)
    timeouts: np.ndarray  # (T,) bool: time limit at this step
    collisions: np.ndarray  # (T,) bool: crashed at this step
    episode_starts: np.ndarray  # (E + 1,) int64 offsets; episode e = [starts[e], starts[e+1])
    meta: DatasetMeta

    @property
    def num_transitions(self) -> int:
        return int(self.observations.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_starts.shape[0] - 1)

    def episode_returns(self) -> np.ndarray:
        """(E,) sum of rewards per episode."""
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts[:-1])

    def validate(self, where: str = "dataset") -> None:
        """Raise DatasetError if shapes, dtypes or episode boundaries are inconsistent."""
        _validate_arrays({f.name: getattr(self, f.name) for f in fields(self) if f.name != "meta"}, where)


def _validate_arrays(arrays: dict[str, np.ndarray], where: str) -> None:
    for name, (dtype, ndim) in _ARRAYS.items():
        if name not in arrays:
            raise DatasetError(f"{where}: missing array {name!r}")
        a = arrays[name]
        if a.dtype != dtype:
            raise DatasetError(f"{where}: {name} has dtype {a.dtype}, expected {np.dtype(dtype)}")
        if a.ndim != ndim:
            raise DatasetError(f"{where}: {name} has {a.ndim} dimensions, expected {ndim}")
    T = arrays["observations"].shape[0]
    for name in ("actions", "rewards", "next_observations", "terminals", "timeouts", "collisions"):
        if arrays[name].shape[0] != T:
            raise DatasetError(f"{where}: {name} has {arrays[name].shape[0]} rows, observations has {T}")
    if arrays["next_observations"].shape[1] != arrays["observations"].shape[1]:
        raise DatasetError(f"{where}: next_observations and observations differ in width")
    starts = arrays["episode_starts"]
    if starts.shape[0] < 2 or starts[0] != 0 or starts[-1] != T or np.any(np.diff(starts) <= 0):
        raise DatasetError(f"{where}: episode_starts must rise strictly from 0 to the number of transitions ({T})")
    ends = starts[1:] - 1
    done = arrays["terminals"] | arrays["timeouts"]
    if not np.all(done[ends]):
        raise DatasetError(f"{where}: an episode's last step is neither terminal nor a timeout")
    inner = np.ones(T, dtype=bool)
    inner[ends] = False
    if np.any(arrays["terminals"][inner]):
        raise DatasetError(f"{where}: a terminal step inside an episode")
    for name in ("observations", "actions", "rewards", "next_observations"):
        if not np.all(np.isfinite(arrays[name])):
            raise DatasetError(f"{where}: {name} has non-finite values")


def save_dataset(ds: Dataset, path: str | os.PathLike[str]) -> None:
    """Write ``ds`` to ``path`` (.npz) atomically: a temp file in the same folder, then rename."""
    ds.validate()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "meta": ds.meta.to_dict()}
    arrays = {f.name: getattr(ds, f.name) for f in fields(ds) if f.name != "meta"}
    write_atomic(path, lambda fh: np.savez(fh, header=np.array(json.dumps(header)), **arrays))


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Load and check a dataset file; DatasetError names the file and what is wrong."""
    where = str(path)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(6)
    except FileNotFoundError:
        raise DatasetError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise DatasetError(f"{where}: a directory, not a higoc dataset (.npz)") from None
    except OSError as exc:
        raise DatasetError(f"{where}: cannot be read ({exc})") from None
    # an .npz is a zip archive; anything else (a text file, a pickle) would reach numpy's
    # pickle refusal, which names neither the file nor what was expected
    if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06", b"\x93NUMPY")):
        raise DatasetError(f"{where}: not a higoc dataset (a .npz archive, as higoc collect writes)")
    try:
        npz = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"{where}: no such file") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise DatasetError(f"{where}: not a readable .npz dataset file ({exc})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DatasetError(f"{where}: a single .npy array, not a higoc dataset (.npz)")
    try:
        with npz:
            if "header" not in npz.files:
                raise DatasetError(f"{where}: no 'header' entry; not a higoc dataset file")
            try:
                header = json.loads(str(npz["header"]))
            except (ValueError, TypeError) as exc:
                raise DatasetError(f"{where}: header is not valid JSON ({exc})") from None
            if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
                raise DatasetError(f"{where}: header does not name format {FORMAT_NAME!r}")
            version = header.get("format_version")
            if version != FORMAT_VERSION:
                raise DatasetError(f"{where}: format_version {version!r}, this higoc reads version {FORMAT_VERSION}")
            arrays = {}
            for name in _ARRAYS:
                if name not in npz.files:
                    raise DatasetError(f"{where}: missing array {name!r}")
                arrays[name] = npz[name]
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"{where}: corrupt or truncated file ({exc})") from None
    try:
        meta = DatasetMeta(**header["meta"])
    except (KeyError, TypeError) as exc:
        raise DatasetError(f"{where}: metadata incomplete or unknown fields ({exc})") from None
    _validate_arrays(arrays, where)
    try:
        info = task_info(meta.task)
    except ValueError as exc:
        raise DatasetError(f"{where}: {exc}") from None
    if arrays["observations"].shape[1] != info.obs_dim or arrays["actions"].shape[1] != info.act_dim:
        raise DatasetError(
            f"{where}: observations/actions are {arrays['observations'].shape[1]}/"
            f"{arrays['actions'].shape[1]} wide, task {meta.task} has {info.obs_dim}/{info.act_dim}"
        )
    if arrays["episode_starts"].shape[0] - 1 != meta.episodes:
        raise DatasetError(
            f"{where}: {arrays['episode_starts'].shape[0] - 1} episodes stored, metadata says {meta.episodes}"
        )
    return Dataset(**arrays, meta=meta)


_BEHAVIOUR_NAMES = {
    ("driving", "expert"): "shadow IDM with conflict-check gap acceptance",
    ("driving", "medium"): "shadow IDM, 1 s conflict check, action noise 0.3, 10% random",
    ("maze", "expert"): "BFS waypoint follower, PD control",
    ("maze", "medium"): "BFS waypoint follower, noise 0.5, 25% random, detours",
    ("driving", "random"): "uniform random actions",
    ("maze", "random"): "uniform random actions",
}


_SOURCES = ("scripted", "diverse", "play")  # the behaviours collect_dataset records (sac: higoc.algos.sac)


def reference_returns(task: str | Task, episodes: int, seed: int) -> tuple[EvalResult, EvalResult]:
    """(random, expert) evaluations on the same reset seeds (offset from collection's)."""
    env = make_task(task) if isinstance(task, str) else task
    try:
        ref_seed = REFERENCE_SEED_OFFSET + int(seed)
        random_res = evaluate(make_behaviour(env, "random", ref_seed), env, episodes, ref_seed, 0.0, 1.0)
        expert_res = evaluate(make_behaviour(env, "expert", ref_seed), env, episodes, ref_seed, 0.0, 1.0)
    finally:
        if isinstance(task, str):
            env.close()
    return random_res, expert_res


@dataclass
class Recording:
    """Episodes of one agent, as recorded by ``record_episodes``: the dataset's arrays and each
    episode's outcome."""

    arrays: dict[str, np.ndarray]  # the Dataset's arrays, episode_starts included
    returns: list[float]
    crashes: list[bool]
    successes: list[bool]  # at the episode's last step
    reached: list[bool]  # the task's success at some step of the episode (undirected data runs on)
    first_observations: list[np.ndarray]

    @property
    def transitions(self) -> int:
        return int(self.arrays["observations"].shape[0])

    def behaviour_fields(self) -> dict[str, Any]:
        """What DatasetMeta says of the behaviour that recorded these episodes."""
        return {
            "behaviour_return": float(np.mean(self.returns)),
            "behaviour_collision_rate": float(np.mean(self.crashes)),
            "behaviour_success_rate": float(np.mean(self.successes)),
            "transitions": self.transitions,
        }

    def dataset(self, meta: DatasetMeta) -> Dataset:
        ds = Dataset(**self.arrays, meta=meta)
        ds.validate()
        return ds


def record_episodes(env: Task, agent: Agent, episodes: int, seed: int, desc: str | None = None) -> Recording:
    """Run ``agent`` for ``episodes`` episodes on ``env``; episode i resets with seed
    ``collection_seed(seed, i)`` (a range disjoint from the evaluation's and the reference
    scores'). Actions are clipped to [-1, 1]. ``desc``: a progress bar with that title."""
    info = env.info
    obs_l: list[np.ndarray] = []
    act_l: list[np.ndarray] = []
    rew_l: list[float] = []
    next_l: list[np.ndarray] = []
    term_l: list[bool] = []
    tout_l: list[bool] = []
    coll_l: list[bool] = []
    starts = [0]
    returns: list[float] = []
    crashes: list[bool] = []
    successes: list[bool] = []
    reached: list[bool] = []
    first: list[np.ndarray] = []
    bar = None
    if desc is not None:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=desc, unit="ep")
    for i in range(episodes):
        obs = env.reset(collection_seed(seed, i))
        first.append(obs)
        agent.reset(obs)
        ret, crashed, goal = 0.0, False, False
        while True:
            action = np.clip(np.asarray(agent.act(obs), dtype=np.float32), -1.0, 1.0)
            step = env.step(action)
            obs_l.append(obs)
            act_l.append(action)
            rew_l.append(step.reward)
            next_l.append(step.obs)
            term_l.append(step.terminated)
            tout_l.append(step.truncated)
            coll_l.append(step.crashed)
            ret += step.reward
            crashed = crashed or step.crashed
            goal = goal or step.success
            obs = step.obs
            if step.terminated or step.truncated:
                break
        starts.append(len(obs_l))
        returns.append(ret)
        crashes.append(crashed)
        successes.append(step.success)
        reached.append(goal)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(ret=f"{np.mean(returns):.2f}", crash=f"{np.mean(crashes):.2f}")
    if bar is not None:
        bar.close()
    arrays = {
        "observations": np.asarray(obs_l, dtype=np.float32).reshape(-1, info.obs_dim),
        "actions": np.asarray(act_l, dtype=np.float32).reshape(-1, info.act_dim),
        "rewards": np.asarray(rew_l, dtype=np.float32),
        "next_observations": np.asarray(next_l, dtype=np.float32).reshape(-1, info.obs_dim),
        "terminals": np.asarray(term_l, dtype=np.bool_),
        "timeouts": np.asarray(tout_l, dtype=np.bool_),
        "collisions": np.asarray(coll_l, dtype=np.bool_),
        "episode_starts": np.asarray(starts, dtype=np.int64),
    }
    return Recording(arrays, returns, crashes, successes, reached, first)


def collect_dataset(
    task: str,
    quality: str,
    episodes: int,
    seed: int,
    reference_episodes: int,
    progress: bool = False,
    *,
    behaviour: str,
    episode_steps: int = EPISODE_STEPS,
) -> Dataset:
    """Run the ``quality`` behaviour policy of ``behaviour`` for ``episodes`` episodes on ``task``.

    Episode i resets with seed ``collection_seed(seed, i)``, a range disjoint from the
    evaluation's and the reference scores' (see COLLECTION_SEED_BASE); the behaviour's own
    noise comes from ``seed``. The reference scores are the random and expert policies' mean
    returns over ``reference_episodes`` episodes, on the task as evaluated. Same arguments,
    same dataset. ``behaviour`` "scripted" runs the task's own episodes (start to goal);
    "diverse" and "play" (mazes) run higoc.envs.undirected's ``episode_steps``-step
    trajectories from random starts instead (``episode_steps`` is theirs alone). SAC data is
    higoc.algos.sac's (it records through ``record_episodes`` too).
    """
    if episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {episodes}")
    if reference_episodes < 1:
        raise ValueError(f"reference_episodes: must be >= 1, got {reference_episodes}")
    if behaviour not in _SOURCES:
        raise ValueError(f"behaviour: this build collects {', '.join(_SOURCES)}, got {behaviour!r}")
    info = task_info(task)
    if info.kind == "antmaze":
        raise ValueError(f"task: {task} has no scripted ant; its data is collect_antmaze_dataset's (an ant policy's)")
    env = make_task(task)
    try:
        runner: Task = env
        if behaviour == "scripted":
            agent: Any = make_behaviour(env, quality, seed)
            words = _BEHAVIOUR_NAMES[(info.kind, quality)]
        else:
            runner, agent = make_undirected(env, behaviour, quality, seed, episode_steps)
            words = describe(behaviour, quality)
        rec = record_episodes(runner, agent, episodes, seed, desc=f"collect {task} {quality}" if progress else None)
        random_res, expert_res = reference_returns(env, reference_episodes, seed)
    finally:
        env.close()
    goal_fraction, start_fraction = None, None
    if isinstance(env, MazeBase):
        near = [within(env.cell_of(obs[0:2]), env.spec.start_cell) for obs in rec.first_observations]
        goal_fraction, start_fraction = float(np.mean(rec.reached)), float(np.mean(near))
    meta = DatasetMeta(
        task=task,
        quality=quality,
        behaviour=words,
        episodes=episodes,
        seed=seed,
        format_version=FORMAT_VERSION,
        random_return=random_res.mean_return,
        expert_return=expert_res.mean_return,
        reference_episodes=reference_episodes,
        **rec.behaviour_fields(),
        observation=env.observation,
        behaviour_source=behaviour,
        goal_reached_fraction=goal_fraction,
        start_near_start_fraction=start_fraction,
    )
    return rec.dataset(meta)


def collect_antmaze_dataset(
    task: str | AntMazeTask,
    behaviour: str,
    policy: AntPolicy,
    episodes: int,
    seed: int,
    *,
    episode_steps: int = EPISODE_STEPS,
    noise_std: float = ACTION_NOISE,
    source: dict[str, Any] | None = None,
    progress: bool = False,
) -> Dataset:
    """``episodes`` trajectories of the goal-reaching ``policy`` commanded through an antmaze
    task's maze (a name, or an AntMazeTask, left open) by waypoints (higoc.envs.antmaze_data: ``behaviour`` diverse, play or
    directed), D4RL's way. Trajectory i resets with seed ``collection_seed(seed, i)``; the
    controller's randomness comes from ``seed``. Same arguments (and policy), same dataset.

    The reference scores are D4RL's fixed antmaze ones (higoc.envs.antmaze.D4RL_REFERENCES:
    0 and 1, so NS = 100 x the success rate); none is measured (reference_episodes 0). The
    header's source holds ``source`` (which ant: higoc.pipeline.behaviour) and what the data
    covers: the share of the maze's free area visited (higoc.data.coverage, quarter-cell grid),
    the share of steps at the goal (reward 1), the share of commanded goals that were the task's
    goal cell, the shares of steps and of trajectories with the ant flipped over;
    goal_reached_fraction is the share of trajectories that pass the goal,
    start_near_start_fraction the share that start within one cell of the task's start.
    """
    if episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {episodes}")
    env = make_task(task) if isinstance(task, str) else task
    name = env.info.name
    try:
        if not isinstance(env, AntMazeTask):
            raise ValueError(f"task: {name} is no antmaze task")
        runner, agent = make_ant_undirected(env, behaviour, policy, seed, episode_steps, noise_std)
        rec = record_episodes(runner, agent, episodes, seed, desc=f"collect {name} {behaviour}" if progress else None)
        near = [within(env.cell_of(obs[0:2]), env.spec.start_cell) for obs in rec.first_observations]
        free = env.free_cells()
        commanded_goal = float(np.mean([c == env.spec.goal_cell for c in agent.commanded]))
        observation = env.observation
    finally:
        if isinstance(task, str):
            env.close()
    cov = position_coverage(rec.arrays["observations"], "antmaze", len(free))
    # the torso's quaternion (w, x, y, z) is the observation's 3:7 (x, y, z first)
    flips = np.array([up_z(q) < 0.0 for q in rec.arrays["observations"][:, 3:7]])
    heads = np.asarray(rec.arrays["episode_starts"][:-1], dtype=np.int64)
    random_return, expert_return = D4RL_REFERENCES
    meta = DatasetMeta(
        task=name,
        quality="expert",
        behaviour=describe_ant(behaviour, noise_std, episode_steps),
        episodes=episodes,
        seed=seed,
        format_version=FORMAT_VERSION,
        random_return=random_return,
        expert_return=expert_return,
        reference_episodes=0,
        **rec.behaviour_fields(),
        observation=observation,
        behaviour_source=behaviour,
        goal_reached_fraction=float(np.mean(rec.reached)),
        start_near_start_fraction=float(np.mean(near)),
        source={
            **(source or {}),
            "kind": "ant-waypoints",
            "action_noise": float(noise_std),
            "episode_steps": int(episode_steps),
            "free_area_share": cov.free_share,
            "visited_quarter_cells": cov.cells,
            "goal_step_share": float(np.mean(rec.arrays["rewards"] > 0)),
            "commanded": len(agent.commanded),
            "commanded_task_goal_share": commanded_goal,
            # the ant on its back (higoc.envs.ant.flipped): the follower goes on commanding it
            # to the trajectory's end, as D4RL's did
            "flipped_step_share": float(np.mean(flips)),
            "flipped_trajectory_share": float(np.mean(np.maximum.reduceat(flips, heads))),
        },
    )
    return rec.dataset(meta)
