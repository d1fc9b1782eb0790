"""Minari datasets in and out: a Minari dataset on this machine as the dataset stage's source
(data.behaviour "minari"), and our datasets written as Minari datasets (`higoc data export
--minari`), so D4RL's files train our learners and every Minari reader trains on ours.

Where a dataset lies, its hash and its task are higoc.config.minari_root's (standard library,
so the API resolves configs without this module). Nothing is downloaded: a dataset missing from
the local root is an error naming the `minari download` command.

Reading (`minari_dataset`), per episode of the first data.episodes (Minari stores T + 1
observations and T actions, rewards, terminations, truncations):

- Observations: a Box dataset (one higoc wrote, or any flat one) as stored; a goal dict
  (gymnasium-robotics' mazes: ``observation``, ``achieved_goal``, ``desired_goal``) flattened
  the way the maze tasks flatten the env's (higoc.envs.mazes.MazeTask._flat): ``observation``
  then ``desired_goal``, so the goal dims hold the goal the rewards of the file are paid for, as
  at evaluation they hold the task's goal; an ``achieved_goal`` that ``observation`` does not
  begin with (the ant's x, y) goes first. The width must be the task's, and where the task's
  class flattens a dict itself its first row must agree (else an error, never a silent reorder).
  Observation t is row t, the next observation row t + 1.
- Ends, as D4RL's loaders read them: terminal = the episode's termination (no bootstrap);
  timeout = its truncation, or a last step that is neither (the data ends there; D4RL's
  ``timeouts``: a step that is both stays both, and the terminal decides the bootstrap); a
  termination or truncation before an episode's last step is refused.
- Rewards: the file's, as D4RL's loaders keep them. Actions: in [-1, 1] (rounding clipped,
  anything further refused). Collisions: higoc's own ``infos/collision`` where written, else none.
- References of the normalized score: the dataset's ``ref_min_score`` / ``ref_max_score`` (D4RL's
  normalisation, so the numbers compare with published ones) when its metadata has them and its
  returns are the evaluation's: a higoc export of the same task, or an environment family whose
  higoc tasks keep the dataset's reward (REWARDS_AS_DATASET: AntMaze). Otherwise (PointMaze's own
  sparse reward is not the pointmaze tasks' -1 a step, or no scores) they are measured on the task
  as for our own data (random and scripted expert, data.reference_episodes from data.seed), and
  the references say why. DatasetMeta.references() names which, and every table prints it.
- The stage checks the files against data.minari_hash (hashed afresh; a file changed since the
  config was resolved is an error: nothing is written) and that they did not change while read.

Writing (`export_minari`): one Minari episode per dataset episode (T + 1 observations: the
episode's observations and its last next observation, so a dataset whose next observation is
not the following row inside an episode is refused), flat Box observations and [-1, 1] actions,
collisions in ``infos/collision`` (T + 1 rows, the reset's False first, Minari's convention for
infos), ``ref_min_score`` / ``ref_max_score`` = the dataset's random and expert returns (so
``minari.get_normalized_score`` is our NS / 100) and a ``higoc`` metadata entry: the task, its
version (higoc.config.TASK_VERSIONS), the dataset's stage key, its DatasetMeta and references.
Written under a hidden folder of the root and renamed into place; an existing id is never
overwritten. `read_export` reads one back to the very arrays and metadata (the round trip).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import uuid
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from higoc.config import TASK_VERSIONS, DataSettings
from higoc.config.minari_root import (
    HIGOC_METADATA,
    ROOT_ENV,
    LocalMinari,
    MinariDatasetError,
    check_dataset_id,
    data_files,
    files_hash,
    locate,
    minari_root,
)
from higoc.data.datasets import (
    FORMAT_NAME,
    FORMAT_VERSION,
    Dataset,
    DatasetError,
    DatasetMeta,
    reference_returns,
)
from higoc.envs.tasks import task_info

# environment families whose higoc tasks evaluate returns in the dataset's own reward (so the
# dataset's ref_min_score / ref_max_score normalise them): AntMaze, as issue 34 specifies its
# tasks (D4RL's antmaze convention). PointMaze's own sparse 0/1 reward is not the pointmaze
# tasks' (-1 a step, 0 at the goal: higoc.envs.mazes), so its scores would normalise nothing.
REWARDS_AS_DATASET: dict[str, bool] = {"AntMaze": True, "PointMaze": False}
GOAL_RADIUS = 0.45  # gymnasium-robotics' maze success radius (a "success" info missing: reached by it)
ACTION_SLACK = 1e-5  # actions beyond [-1, 1] by at most this (float rounding) are clipped


class MinariFilesChanged(MinariDatasetError):
    """The dataset's files are not those the config was resolved against (data.minari_hash)."""


# -- reading ---------------------------------------------------------------------------------


def _open(found: LocalMinari) -> Any:
    """minari's reader over the dataset's folder (never minari.load_dataset: it creates the
    root and would download); gymnasium-robotics registered where Minari must make the env to
    learn its spaces."""
    import minari

    if "observation_space" not in found.metadata or "action_space" not in found.metadata:
        import gymnasium as gym

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    try:
        return minari.MinariDataset(found.data_path)
    except (ValueError, OSError, KeyError, AssertionError) as exc:
        raise MinariDatasetError(
            f"data.minari_dataset: {found.dataset_id!r} at {found.data_path} cannot be read by minari ({exc})"
        ) from None


def maze_family(env_id: str) -> str | None:
    for family in REWARDS_AS_DATASET:
        if env_id.startswith(family + "_"):
            return family
    return None


def flat_observations(obs: Any, where: str) -> np.ndarray:
    """(T + 1, obs_dim) float32 from one episode's Minari observations (module docstring)."""
    if isinstance(obs, np.ndarray):
        if obs.ndim != 2:
            raise MinariDatasetError(f"{where}: observations of shape {obs.shape}; higoc reads flat vectors")
        return obs.astype(np.float32)
    if not isinstance(obs, dict) or "observation" not in obs or "desired_goal" not in obs:
        keys = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
        raise MinariDatasetError(
            f"{where}: observations {keys}; higoc reads a flat Box or a goal dict (observation, desired_goal)"
        )
    parts = [np.asarray(obs["observation"], dtype=np.float32)]
    achieved = obs.get("achieved_goal")
    if achieved is not None:
        achieved = np.asarray(achieved, dtype=np.float32)
        k = achieved.shape[1]
        if not (parts[0].shape[1] >= k and np.array_equal(parts[0][:, :k], achieved)):
            parts.insert(0, achieved)
    parts.append(np.asarray(obs["desired_goal"], dtype=np.float32))
    if any(p.ndim != 2 or p.shape[0] != parts[0].shape[0] for p in parts):
        raise MinariDatasetError(f"{where}: the observation dict's parts differ in length or are not vectors")
    return np.concatenate(parts, axis=1)


def _check_layout(found: LocalMinari, task: str, first_obs: Any, first_flat: np.ndarray) -> None:
    """Where the task flattens its env's goal dict itself (the maze tasks' ``_flat``), its
    flattening of the dataset's first observation must be ours. A flattening that does not take
    one observation dict (a TypeError) is left to the width check; one that takes it but fails
    on the dataset's (a key it lacks, a part of another width) is a mismatch, refused."""
    if not isinstance(first_obs, dict):
        return
    from higoc.envs.tasks import make_task

    env = make_task(task)
    try:
        flat = getattr(env, "_flat", None)
        if not callable(flat):
            return
        try:
            theirs = np.asarray(flat({k: np.asarray(v)[0] for k, v in first_obs.items()}), dtype=np.float32)
        except TypeError:
            return
        except (KeyError, ValueError, IndexError):
            theirs = None
    finally:
        env.close()
    if theirs is None or theirs.shape != first_flat.shape or not np.allclose(theirs, first_flat, atol=1e-5):
        raise MinariDatasetError(
            f"data.minari_dataset: {found.dataset_id!r}: task {task}'s own flattening of its environment's "
            "observation dict differs from the Minari reader's (higoc.data.minari_io.flat_observations); "
            "one of them must change before this dataset can train"
        )


def _info(infos: Any, name: str, steps: int) -> np.ndarray | None:
    """Per-step values of info ``name`` (T rows; Minari's T + 1 drop the reset's), or None."""
    if not isinstance(infos, dict) or name not in infos:
        return None
    v = np.asarray(infos[name])
    if v.ndim != 1 or v.shape[0] not in (steps, steps + 1):
        return None
    return v[-steps:]


def _read_arrays(found: LocalMinari, task: str, episodes: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The Dataset arrays of the dataset's first ``episodes`` episodes, and per-episode outcomes."""
    info = task_info(task)
    where = f"data.minari_dataset: {found.dataset_id!r}"
    md = _open(found)
    space = md.action_space
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or np.any(np.asarray(low) < -1 - ACTION_SLACK) or np.any(np.asarray(high) > 1 + ACTION_SLACK):
        raise MinariDatasetError(f"{where}: its action space {space} is not inside [-1, 1], as higoc's tasks act")
    obs_l, act_l, rew_l, next_l, term_l, tout_l, coll_l = [], [], [], [], [], [], []
    starts = [0]
    returns: list[float] = []
    successes: list[bool] = []
    reached: list[bool] = []
    first_raw: Any = None
    has_success = True
    for i, ep in enumerate(md.iterate_episodes(range(episodes))):
        at = f"{where}, episode {i}"
        T = int(len(ep.rewards))
        if T < 1:
            raise MinariDatasetError(f"{at}: no steps")
        flat = flat_observations(ep.observations, at)
        if i == 0:
            first_raw = ep.observations
            if flat.shape[1] != info.obs_dim:
                raise MinariDatasetError(
                    f"{where}: observations are {flat.shape[1]} wide once flattened, task {task} has {info.obs_dim}"
                )
        if flat.shape[0] != T + 1:
            raise MinariDatasetError(f"{at}: {flat.shape[0]} observations for {T} steps (Minari stores T + 1)")
        actions = np.asarray(ep.actions, dtype=np.float32).reshape(T, -1)
        if actions.shape[1] != info.act_dim:
            raise MinariDatasetError(f"{where}: actions are {actions.shape[1]} wide, task {task} has {info.act_dim}")
        if np.any(np.abs(actions) > 1 + ACTION_SLACK):
            raise MinariDatasetError(f"{at}: actions outside [-1, 1]")
        term = np.asarray(ep.terminations, dtype=bool).reshape(T)
        trunc = np.asarray(ep.truncations, dtype=bool).reshape(T)
        if np.any(term[:-1] | trunc[:-1]):
            raise MinariDatasetError(f"{at}: a termination or truncation before its last step")
        tout = trunc.copy()
        tout[-1] = tout[-1] or not term[-1]  # the data ends there: D4RL's timeout
        rewards = np.asarray(ep.rewards, dtype=np.float32).reshape(T)
        collisions = _info(ep.infos, "collision", T)
        success = _info(ep.infos, "success", T)
        if success is None and isinstance(ep.observations, dict) and "achieved_goal" in ep.observations:
            d = np.asarray(ep.observations["achieved_goal"])[1:] - np.asarray(ep.observations["desired_goal"])[1:]
            success = np.linalg.norm(d, axis=1) <= GOAL_RADIUS
        has_success = has_success and success is not None
        obs_l.append(flat[:-1])
        next_l.append(flat[1:])
        act_l.append(np.clip(actions, -1.0, 1.0))
        rew_l.append(rewards)
        term_l.append(term)
        tout_l.append(tout)
        coll_l.append(np.zeros(T, dtype=bool) if collisions is None else collisions.astype(bool))
        starts.append(starts[-1] + T)
        returns.append(float(rewards.astype(np.float64).sum()))
        successes.append(bool(success[-1]) if success is not None else False)
        reached.append(bool(np.any(success)) if success is not None else False)
    if len(returns) != episodes:
        raise MinariDatasetError(f"{where}: {len(returns)} episodes read, {episodes} wanted")
    arrays = {
        "observations": np.concatenate(obs_l),
        "actions": np.concatenate(act_l),
        "rewards": np.concatenate(rew_l),
        "next_observations": np.concatenate(next_l),
        "terminals": np.concatenate(term_l),
        "timeouts": np.concatenate(tout_l),
        "collisions": np.concatenate(coll_l),
        "episode_starts": np.asarray(starts, dtype=np.int64),
    }
    outcomes = {
        "returns": returns,
        "successes": successes,
        "reached": reached,
        "has_success": has_success,
        "first_raw": first_raw,
    }
    return arrays, outcomes


def _number(value: Any) -> float | None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    return float(value) if ok else None


def _references(found: LocalMinari, task: str, data: DataSettings) -> dict[str, Any]:
    """The NS references of a Minari dataset (module docstring): returns, words, where from."""
    md = found.metadata
    low, high = _number(md.get("ref_min_score")), _number(md.get("ref_max_score"))
    higoc = found.higoc
    episodes = md.get("num_episodes_average_score")
    ours = higoc is not None and higoc.get("task") == task
    family = maze_family(found.env_id) if found.env_id else None
    # the file's rewards are the ones the task's evaluation pays (so its returns and scores are too)
    rewards_as_task = ours or (family is not None and REWARDS_AS_DATASET[family])
    label = f"Minari dataset {found.dataset_id}"
    if low is not None and high is not None and abs(high - low) > 1e-12:
        if ours:
            assert higoc is not None
            refs = higoc.get("references") or {}
            return {
                "rewards_as_task": True,
                "random_return": low,
                "expert_return": high,
                "reference_episodes": int(higoc.get("meta", {}).get("reference_episodes", 0)),
                "random": f"{refs.get('random', 'random')} (ref_min_score of {label}, written by higoc)",
                "expert": f"{refs.get('expert', 'expert')} (ref_max_score of {label}, written by higoc)",
                "from": "dataset",
            }
        if rewards_as_task:
            return {
                "rewards_as_task": True,
                "random_return": low,
                "expert_return": high,
                "reference_episodes": int(episodes) if isinstance(episodes, int) else 0,
                "random": f"ref_min_score of {label} (its metadata; D4RL's normalisation)",
                "expert": f"ref_max_score of {label} (its metadata; D4RL's normalisation)",
                "from": "dataset",
            }
        why = f"its ref_min_score / ref_max_score ({low:g} / {high:g}) are on {found.env_id or 'its env'}'s own reward"
    else:
        why = "no ref_min_score / ref_max_score in its metadata"
    try:
        random_res, expert_res = reference_returns(task, data.reference_episodes, data.seed)
    except ValueError as exc:
        raise MinariDatasetError(
            f"data.minari_dataset: {found.dataset_id!r}: {why}, and task {task} has no behaviour policies to "
            f"measure them with ({exc})"
        ) from None
    from higoc.data.datasets import _BEHAVIOUR_NAMES

    kind = task_info(task).kind
    return {
        "rewards_as_task": rewards_as_task,
        "random_return": random_res.mean_return,
        "expert_return": expert_res.mean_return,
        "reference_episodes": data.reference_episodes,
        "random": f"{_BEHAVIOUR_NAMES[(kind, 'random')]}, measured on the task ({label}: {why})",
        "expert": f"{_BEHAVIOUR_NAMES[(kind, 'expert')]} (higoc.envs.behaviour's expert), measured on the task "
        f"({label}: {why})",
        "from": "measured",
    }


def _stats(data_path: Path) -> list[tuple[str, int, int]]:
    return [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in data_files(data_path)]


def minari_dataset(task: str, quality: str, data: DataSettings) -> Dataset:
    """The dataset stage of data.behaviour "minari": data.minari_dataset's first data.episodes
    episodes from the local Minari root, mapped as the module docstring says, after checking
    its files against data.minari_hash. MinariDatasetError (a ValueError naming the field)."""
    if data.behaviour != "minari" or data.minari_dataset is None or data.minari_hash is None:
        raise MinariDatasetError("data.behaviour: minari_dataset reads behaviour 'minari' with its id and hash")
    found = locate(data.minari_dataset)
    if found.task != task:
        raise MinariDatasetError(f"data.minari_dataset: {found.dataset_id!r} is task {found.task!r}, not {task!r}")
    before = _stats(found.data_path)
    digest = files_hash(found.data_path, reuse=False)
    if digest != data.minari_hash:
        raise MinariFilesChanged(
            f"data.minari_hash: the files of Minari dataset {found.dataset_id!r} under {found.data_path} hash to "
            f"{digest}, not the {data.minari_hash} this run was configured with: they changed since. Nothing "
            "was built; restore those files, or submit the config again (without data.minari_hash) to train on "
            "the new ones under a new dataset key"
        )
    arrays, outcomes = _read_arrays(found, task, data.episodes)
    if _stats(found.data_path) != before:
        raise MinariFilesChanged(
            f"data.minari_dataset: the files of {found.dataset_id!r} under {found.data_path} changed while read"
        )
    if outcomes["first_raw"] is not None:
        _check_layout(found, task, outcomes["first_raw"], arrays["observations"][0])
    refs = _references(found, task, data)
    md = found.metadata
    higoc = found.higoc
    own = higoc.get("meta", {}) if higoc is not None and higoc.get("task") == task else {}
    algorithm = md.get("algorithm_name")
    behaviour = f"Minari dataset {found.dataset_id}" + (f" ({algorithm})" if isinstance(algorithm, str) else "")
    source = {
        "minari_dataset": found.dataset_id,
        "minari_hash": digest,
        "env_id": found.env_id,
        "minari_version": md.get("minari_version"),
        "algorithm_name": algorithm,
        "episodes_total": found.total_episodes,
        "ref_min_score": _number(md.get("ref_min_score")),
        "ref_max_score": _number(md.get("ref_max_score")),
        "references_from": refs["from"],
        # the file's rewards are those the task's evaluation pays: False for PointMaze's own sparse
        # reward, where the data's return (and so its NS) is on another scale than the scores'
        "rewards_as_task": refs["rewards_as_task"],
        "random": refs["random"],
        "expert": refs["expert"],
    }
    if higoc is not None:
        source["higoc"] = {k: higoc.get(k) for k in ("task", "task_version", "stage_key")}
        source["higoc"]["behaviour_source"] = own.get("behaviour_source")
    kind = task_info(task).kind
    returns = outcomes["returns"]
    success_rate = float(np.mean(outcomes["successes"])) if outcomes["has_success"] else 0.0
    reached = float(np.mean(outcomes["reached"])) if kind == "maze" and outcomes["has_success"] else None
    if own and int(own.get("episodes", -1)) == data.episodes:
        # all of a higoc export's episodes: its own figures (the file keeps no per-step success)
        success_rate = float(own.get("behaviour_success_rate", success_rate))
        reached = own.get("goal_reached_fraction", reached)
    source["success"] = "recorded" if outcomes["has_success"] or own else "not recorded (0)"
    meta = DatasetMeta(
        task=task,
        quality=quality,
        behaviour=behaviour,
        episodes=data.episodes,
        seed=data.seed,
        format_version=FORMAT_VERSION,
        random_return=float(refs["random_return"]),
        expert_return=float(refs["expert_return"]),
        behaviour_return=float(np.mean(returns)),
        behaviour_collision_rate=float(np.mean([arrays["collisions"][s:e].any() for s, e in _spans(arrays)])),
        behaviour_success_rate=success_rate,
        reference_episodes=int(refs["reference_episodes"]),
        transitions=int(arrays["observations"].shape[0]),
        observation=str(own.get("observation") or ("minari: observation ++ desired_goal" if kind == "maze" else "")),
        source=source,
        behaviour_source="minari",
        goal_reached_fraction=reached,
        start_near_start_fraction=None,
    )
    ds = Dataset(**arrays, meta=meta)
    try:
        ds.validate(f"Minari dataset {found.dataset_id}")
    except DatasetError as exc:
        raise MinariDatasetError(f"data.minari_dataset: {exc}") from None
    return ds


def _spans(arrays: dict[str, np.ndarray]) -> Iterator[tuple[int, int]]:
    starts = arrays["episode_starts"]
    return zip(starts[:-1].tolist(), starts[1:].tolist(), strict=True)


# -- writing ---------------------------------------------------------------------------------


@contextmanager
def _minari_root_at(root: Path) -> Iterator[None]:
    """Minari's writer reads its root from the environment on each call: point it at ``root``."""
    before = os.environ.get(ROOT_ENV)
    os.environ[ROOT_ENV] = str(root)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(ROOT_ENV, None)
        else:
            os.environ[ROOT_ENV] = before


def export_minari(ds: Dataset, dataset_id: str, root: Path | None, stage_key: str | None) -> Path:
    """Write ``ds`` as Minari dataset ``dataset_id`` under ``root`` (None: the local Minari root);
    returns its folder. Refuses an id that exists there, and a dataset Minari cannot hold exactly
    (a next observation that is not the following row inside an episode)."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    dataset_id = check_dataset_id(dataset_id)
    ds.validate()
    root = Path(root) if root is not None else minari_root()
    dest = root / dataset_id
    if dest.exists():
        raise MinariDatasetError(f"--minari: {dest} exists; Minari datasets are never overwritten, pick another id")
    spans = list(zip(ds.episode_starts[:-1].tolist(), ds.episode_starts[1:].tolist(), strict=True))
    inside = np.ones(ds.num_transitions, dtype=bool)
    inside[ds.episode_starts[1:] - 1] = False
    if not np.array_equal(ds.next_observations[inside], ds.observations[1:][inside[:-1]]):
        raise DatasetError(
            "dataset: a next observation inside an episode is not the following row; a Minari episode holds "
            "one observation sequence, so this dataset cannot be written exactly"
        )
    meta = ds.meta
    buffers = []
    for s, e in spans:
        obs = np.concatenate([ds.observations[s:e], ds.next_observations[e - 1 : e]])  # (T + 1, obs_dim)
        buffers.append(
            EpisodeBuffer(
                observations=obs,
                actions=ds.actions[s:e],
                rewards=ds.rewards[s:e],
                terminations=ds.terminals[s:e],
                truncations=ds.timeouts[s:e],
                infos={"collision": np.concatenate([[False], ds.collisions[s:e]])},
            )
        )
    obs_dim, act_dim = ds.observations.shape[1], ds.actions.shape[1]
    higoc = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "task": meta.task,
        "task_version": TASK_VERSIONS.get(meta.task),
        "stage_key": stage_key,
        "meta": meta.to_dict(),
        "references": meta.references(),
        "observations": "higoc's flat observations of the task (higoc.envs.tasks), float32",
        "collisions": "infos/collision: per step, after the reset's False (Minari's T + 1 infos)",
    }
    description = (
        f"higoc {meta.task} {meta.quality} data ({meta.behaviour_source}: {meta.behaviour}), {ds.num_episodes} "
        f"episodes, {ds.num_transitions} steps; higoc's flat observations and [-1, 1] actions. ref_min_score / "
        "ref_max_score are the random and expert returns higoc's normalized score is relative to."
    )
    tmp_root = root / f".higoc-export-{uuid.uuid4().hex}"
    try:
        with _minari_root_at(tmp_root), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Minari's warnings about fields we do not set (env spec, email, ...)
            written = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=None,
                observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
                action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
                algorithm_name=meta.behaviour,
                author="higoc",
                description=description,
            )
            written.storage.update_metadata(
                {
                    "ref_min_score": float(meta.random_return),
                    "ref_max_score": float(meta.expert_return),
                    "num_episodes_average_score": int(meta.reference_episodes),
                    HIGOC_METADATA: json.loads(json.dumps(higoc)),
                }
            )
        dest.parent.mkdir(parents=True, exist_ok=True)
        _copy_namespaces(tmp_root, root, dataset_id)
        os.replace(tmp_root / dataset_id, dest)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return dest


def _copy_namespaces(tmp_root: Path, root: Path, dataset_id: str) -> None:
    """Minari's namespace_metadata.json files of the id's namespaces, where the root lacks them."""
    parts = dataset_id.split("/")[:-1]
    for i in range(1, len(parts) + 1):
        rel = Path(*parts[:i]) / "namespace_metadata.json"
        if (tmp_root / rel).is_file() and not (root / rel).exists():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp_root / rel, root / rel)


def read_export(dataset_id: str, root: Path | None) -> Dataset:
    """A Minari dataset higoc wrote, read back to the arrays and DatasetMeta it was written from."""
    with _minari_root_at(Path(root) if root is not None else minari_root()):
        found = locate(dataset_id)
    higoc = found.higoc
    if higoc is None or higoc.get("format") != FORMAT_NAME or "meta" not in higoc:
        raise MinariDatasetError(f"{dataset_id}: not a dataset higoc wrote (no higoc metadata)")
    meta = DatasetMeta(**higoc["meta"])
    arrays, _ = _read_arrays(found, meta.task, found.total_episodes)
    ds = Dataset(**arrays, meta=meta)
    ds.validate(f"Minari dataset {dataset_id}")
    return ds
