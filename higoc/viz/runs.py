"""Where a run's artifacts lie, for the pictures drawn of it: a `higoc run` work directory
(files `<stage>-<key><ext>`, higoc.pipeline.run_local) or the service's artifact root
(`<root>/<stage>/<key><ext>`, workers/stage_cache.py). Pictures go to the run's media folder,
`media/<evaluation key>/` beside the stage files, which the dashboard's run page lists.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from higoc.artifacts import ArtifactError, local_artifact_path, read_evaluation, store_artifact_path
from higoc.config import MEDIA_DIR, ExperimentConfig


class RunNotFound(ValueError):
    """A run's config or one of the artifacts a picture needs is not where it should be."""


@dataclass(frozen=True)
class RunFiles:
    """One run's config, its stage artifacts and its media folder."""

    cfg: ExperimentConfig
    dataset: Path
    goal_model: Path | None  # None for the algorithms without one
    policy: Path
    evaluation: Path  # the stored result (may not exist yet: a run not evaluated)
    media_dir: Path
    task_critic: Path | None = None  # the cql run's policy a terminal value reads (planner.terminal_value > 0)

    def stored_result(self) -> dict[str, Any]:
        """The evaluation stage's result (per-episode returns, lengths, crashes, successes)."""
        try:
            return read_evaluation(self.evaluation)
        except ArtifactError as exc:
            raise RunNotFound(str(exc)) from exc

    def need(self, kind: str) -> Path:
        path = {
            "dataset": self.dataset,
            "goal_model": self.goal_model,
            "policy": self.policy,
            "task_critic": self.task_critic,
        }[kind]
        if path is None:
            raise RunNotFound(f"algo {self.cfg.algo!r} has no {kind.replace('_', ' ')}")
        if not path.is_file():
            raise RunNotFound(f"{kind} artifact {path}: missing (has the run built it?)")
        return path


def media_dir(root: Path, evaluation_key: str) -> Path:
    """The media folder of the runs whose evaluation key is ``evaluation_key`` under ``root``."""
    return Path(root) / MEDIA_DIR / evaluation_key


def service_run(cfg: ExperimentConfig, root: Path, paths: dict[str, Path | None] | None = None) -> RunFiles:
    """A run of the service: its stage artifacts at ``paths`` (as the store recorded them) or
    at the dispatcher's layout under ``root``; its media under ``root``."""
    keys = cfg.stage_keys()
    recorded = paths or {}

    def at(kind: str) -> Path | None:
        key = keys[kind]
        if key is None:
            return None
        return recorded.get(kind) or store_artifact_path(root, kind, key)

    dataset, policy, evaluation = at("dataset"), at("policy"), at("evaluation")
    assert dataset is not None and policy is not None and evaluation is not None
    critic_key = cfg.task_critic_key()
    critic = (
        None if critic_key is None else recorded.get("task_critic") or store_artifact_path(root, "policy", critic_key)
    )
    media = media_dir(root, cfg.evaluation_key())
    return RunFiles(cfg, dataset, at("goal_model"), policy, evaluation, media, critic)


def local_run(path: Path) -> RunFiles:
    """A run of `higoc run`: its work directory, or its evaluation-<key>.json (which holds the
    config) when the directory holds several."""
    path = Path(path)
    if path.is_dir():
        evals = sorted(path.glob("evaluation-*.json"))
        if not evals:
            raise RunNotFound(f"{path}: no evaluation-<key>.json (a `higoc run` work directory, evaluated)")
        if len(evals) > 1:
            raise RunNotFound(f"{path}: {len(evals)} evaluations; name one: {', '.join(e.name for e in evals)}")
        path = evals[0]
    if not path.is_file():
        raise RunNotFound(f"{path}: no such run directory or evaluation file")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        cfg = ExperimentConfig.model_validate(data["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RunNotFound(f"{path}: not an evaluation artifact of `higoc run` with its config ({exc})") from exc
    workdir = path.parent
    keys = cfg.stage_keys()

    def at(kind: str) -> Path | None:
        key = keys[kind]
        return None if key is None else local_artifact_path(workdir, kind, key)

    dataset, policy = at("dataset"), at("policy")
    assert dataset is not None and policy is not None
    critic_key = cfg.task_critic_key()
    critic = None if critic_key is None else local_artifact_path(workdir, "policy", critic_key)
    return RunFiles(cfg, dataset, at("goal_model"), policy, path, media_dir(workdir, cfg.evaluation_key()), critic)
