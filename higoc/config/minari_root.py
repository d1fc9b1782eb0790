"""Minari datasets on this machine (data.behaviour "minari"): where the local Minari root is, what a
dataset's metadata says, the hash of its files and the higoc task its environment is
(higoc.config's minari_root).

Standard library only: the API process resolves a config's Minari dataset here (the files'
hash into data.minari_hash, the episodes into data.episodes, the task from the environment)
without loading minari, numpy or an environment. The arrays are read by higoc.data.minari_io.

- The root: ``MINARI_DATASETS_PATH`` (Minari's own variable) or Minari's default
  ``~/.minari/datasets``. A dataset ``ns/name-vN`` lies in ``<root>/ns/name-vN/data/``
  (``metadata.json`` beside the episode files), as ``minari download`` writes it. Nothing is
  downloaded and nothing is created here: a missing dataset is an error naming the id, the
  root searched and the `minari download` command that fetches it.
- The hash: sha256 over every file under ``data/`` (relative path, size, bytes), the first 32
  hex digits, so a file changed in any way (arrays or metadata) gives another dataset key.
- The task: the dataset's environment spec (``env_spec``, and ``eval_env_spec`` when present)
  by name, looked up in higoc.config.TASKS: ``PointMaze_UMaze-v3`` -> ``pointmaze-umaze``,
  ``AntMaze_Medium_Diverse_GR-v4`` -> ``antmaze-medium`` (``<family>_<maze>[_Diverse_G|_GR|_R]
  [Dense]-v<n>``); a dataset higoc wrote itself (`higoc data export --minari`) names its task
  in its ``higoc`` metadata instead. An environment higoc has no task for is refused, naming it
  and the known tasks.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from higoc.config.schema import MINARI_DATASET_ID_PATTERN, TASKS

ROOT_ENV = "MINARI_DATASETS_PATH"
_DATASET_ID = re.compile(MINARI_DATASET_ID_PATTERN, re.ASCII)
# a gymnasium-robotics maze environment: family, maze, the D4RL goal/reset variants, dense reward
_MAZE_ENV = re.compile(
    r"^(?P<family>PointMaze|AntMaze)_(?P<maze>UMaze|Open|Medium|Large|Giant)"
    r"(?:_Diverse_GR|_Diverse_G|_Diverse_R)?(?:Dense)?-v[0-9]+$",
    re.ASCII,
)
HIGOC_METADATA = "higoc"  # the metadata key of a dataset higoc wrote (higoc.data.minari_io)


class MinariDatasetError(ValueError):
    """A Minari dataset a config cannot use; the message names data.minari_dataset and why."""


def minari_root() -> Path:
    """The local Minari root: $MINARI_DATASETS_PATH, else ~/.minari/datasets (not created)."""
    root = os.environ.get(ROOT_ENV)
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def check_dataset_id(dataset_id: Any) -> str:
    """``dataset_id`` if it is a Minari dataset id, else MinariDatasetError."""
    if not isinstance(dataset_id, str) or not _DATASET_ID.fullmatch(dataset_id):
        raise MinariDatasetError(
            f"data.minari_dataset: {dataset_id!r} is not a Minari dataset id ((namespace/)name-v<version>, "
            "letters, digits, - and _, e.g. D4RL/antmaze/umaze-v1)"
        )
    return dataset_id


def download_hint(dataset_id: str) -> str:
    return f"`minari download {dataset_id}`"


@dataclass(frozen=True)
class LocalMinari:
    """A Minari dataset found under the local root: where, and what its metadata says."""

    dataset_id: str
    root: Path
    data_path: Path  # <root>/<id>/data
    metadata: dict[str, Any]  # metadata.json as written
    env_id: str  # the environment it names ("" for one without a spec)
    task: str  # the higoc task that environment is

    @property
    def total_episodes(self) -> int:
        return int(self.metadata.get("total_episodes", 0))

    @property
    def higoc(self) -> dict[str, Any] | None:
        """What higoc wrote into the metadata of its own export (None for other datasets)."""
        value = self.metadata.get(HIGOC_METADATA)
        return value if isinstance(value, dict) else None


def locate(dataset_id: Any) -> LocalMinari:
    """The dataset ``dataset_id`` under the local root and the task of its environment, or
    MinariDatasetError naming what is missing or unusable. Reads metadata.json only."""
    dataset_id = check_dataset_id(dataset_id)
    root = minari_root()
    data_path = root / dataset_id / "data"
    meta_file = data_path / "metadata.json"
    if not meta_file.is_file():
        raise MinariDatasetError(
            f"data.minari_dataset: Minari dataset {dataset_id!r} is not in the local Minari root {root} "
            f"(no {meta_file}; the root is ${ROOT_ENV}, or ~/.minari/datasets when it is unset). higoc never "
            f"downloads at run time: on a machine with internet, {download_hint(dataset_id)} puts it there "
            f"(or copy the folder {dataset_id}/ from a root that has it)"
        )
    try:
        metadata = json.loads(meta_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise MinariDatasetError(
            f"data.minari_dataset: {meta_file} of Minari dataset {dataset_id!r} is not readable JSON ({exc})"
        ) from None
    if not isinstance(metadata, dict):
        raise MinariDatasetError(f"data.minari_dataset: {meta_file} does not hold a metadata object")
    if metadata.get("dataset_id") not in (None, dataset_id):
        raise MinariDatasetError(
            f"data.minari_dataset: {meta_file} belongs to dataset {metadata.get('dataset_id')!r}, not {dataset_id!r}"
        )
    env_id, task = _task_of(dataset_id, metadata)
    return LocalMinari(dataset_id, root, data_path, metadata, env_id, task)


def env_spec_id(spec: Any) -> str | None:
    """The environment id of a serialised gymnasium EnvSpec (Minari stores it as a JSON string)."""
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except ValueError:
            return None
    if isinstance(spec, dict) and isinstance(spec.get("id"), str):
        return str(spec["id"])
    return None


def task_for_env(env_id: str) -> str | None:
    """The higoc task name a Minari environment id maps to (None: no rule maps it). The name is
    not checked against TASKS here."""
    m = _MAZE_ENV.fullmatch(env_id)
    if m is None:
        return None
    return f"{m['family'].lower()}-{m['maze'].lower()}"


def _known() -> str:
    return ", ".join(sorted(TASKS))


def _task_of(dataset_id: str, metadata: dict[str, Any]) -> tuple[str, str]:
    higoc = metadata.get(HIGOC_METADATA)
    if isinstance(higoc, dict) and isinstance(higoc.get("task"), str):
        task = str(higoc["task"])
        if task not in TASKS:
            raise MinariDatasetError(
                f"data.minari_dataset: {dataset_id!r} was written by higoc for task {task!r}, which this higoc "
                f"does not have (known tasks: {_known()})"
            )
        return "", task
    env_id = env_spec_id(metadata.get("env_spec"))
    if env_id is None:
        raise MinariDatasetError(
            f"data.minari_dataset: {dataset_id!r} has no environment spec in its metadata, so higoc cannot tell "
            f"which task it is (known tasks: {_known()})"
        )
    tasks = {env_id: task_for_env(env_id)}
    eval_id = env_spec_id(metadata.get("eval_env_spec"))
    if eval_id is not None:
        tasks[eval_id] = task_for_env(eval_id)
    for eid, mapped in tasks.items():
        if mapped is None or mapped not in TASKS:
            raise MinariDatasetError(
                f"data.minari_dataset: {dataset_id!r} was recorded on environment {eid!r}, which higoc has no "
                f"task for (known tasks: {_known()}; a gymnasium-robotics maze maps by name, "
                "PointMaze_UMaze-v3 -> pointmaze-umaze, AntMaze_Medium_Diverse_GR-v4 -> antmaze-medium)"
            )
    if len(set(tasks.values())) > 1:
        raise MinariDatasetError(
            f"data.minari_dataset: {dataset_id!r} was recorded on {env_id!r} and is evaluated on {eval_id!r}, "
            f"two different higoc tasks ({', '.join(sorted(str(t) for t in tasks.values()))})"
        )
    return env_id, str(tasks[env_id])


def data_files(data_path: Path) -> list[Path]:
    """Every file of a dataset's data folder, in a fixed order."""
    return sorted((p for p in data_path.rglob("*") if p.is_file()), key=lambda p: p.relative_to(data_path).as_posix())


_HASHES: dict[tuple[Any, ...], str] = {}


def files_hash(data_path: Path, *, reuse: bool) -> str:
    """sha256 of the dataset's files (each one's relative path, size and bytes), 32 hex digits.
    ``reuse``: answer from this process's earlier hash when no file's size, mtime or inode
    changed (a sweep validates many cells on one dataset); the dataset stage hashes afresh."""
    files = data_files(data_path)
    stats = tuple((p.relative_to(data_path).as_posix(), *_stat(p)) for p in files)
    sig = (str(data_path), stats)
    if reuse and sig in _HASHES:
        return _HASHES[sig]
    h = hashlib.sha256()
    for path in files:
        rel = path.relative_to(data_path).as_posix()
        h.update(f"{rel}\0{path.stat().st_size}\0".encode())
        with path.open("rb") as fh:
            while chunk := fh.read(1 << 20):
                h.update(chunk)
    digest = h.hexdigest()[:32]
    _HASHES[sig] = digest
    return digest


def _stat(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns, st.st_ino


def resolve_data(data: dict[str, Any], task: Any) -> tuple[dict[str, Any], str]:
    """A config's data group with behaviour "minari" and no data.minari_hash yet, resolved
    against the local root: data.minari_hash the files' hash, data.episodes all the dataset's
    episodes unless given (then at most that many). Returns it and the dataset's task, checked
    against ``task`` when the config names one. MinariDatasetError otherwise."""
    found = locate(data.get("minari_dataset"))
    if task is not None and task != found.task:
        source = f"environment {found.env_id!r}" if found.env_id else "its higoc metadata"
        raise MinariDatasetError(
            f"data.minari_dataset: {found.dataset_id!r} is task {found.task!r} ({source}), but the config's "
            f"task is {task!r}; leave task out or set it to {found.task!r}"
        )
    total = found.total_episodes
    if total < 1:
        raise MinariDatasetError(f"data.minari_dataset: {found.dataset_id!r} holds no episodes")
    out = dict(data)
    out["minari_hash"] = files_hash(found.data_path, reuse=True)
    episodes = out.get("episodes")
    if episodes is None:
        out["episodes"] = total
    elif isinstance(episodes, int) and not isinstance(episodes, bool) and episodes > total:
        raise MinariDatasetError(
            f"data.episodes: {episodes}, but Minari dataset {found.dataset_id!r} holds {total} episodes "
            "(data.episodes reads its first ones; leave it out for all of them)"
        )
    return out, found.task
