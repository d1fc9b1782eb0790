"""What a stage is and what its artifact holds, defined once for the science and the service:
the four stage kinds in build order, each artifact's file extension and where it lies, the
fields every evaluation result has, and the evaluation artifact's one shape and its check.

higoc.pipeline.stages builds the artifacts and `higoc run` names and prints them; the workers
cache, check and record them; service.records exports the result fields. Standard library
only (no torch, no higoc room), so the API process and the dispatcher read it for free.

The evaluation artifact is a JSON object ``{"result": ..., "config": ...}``: the evaluation
stage's result (higoc.envs.evaluation.EvalResult.to_dict() and its precision) and the
resolved config that produced it (ExperimentConfig.to_dict()). Artifacts written before it
had one shape (the workers wrote ``{"result": ...}`` alone) read the same: only ``result``
is required, with RESULT_FIELDS in it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from higoc.atomic import write_json_atomic

# a run's stages in build order: dataset -> goal model -> policy -> evaluation
STAGE_KINDS: tuple[str, ...] = ("dataset", "goal_model", "policy", "evaluation")
EXTENSIONS: dict[str, str] = {"dataset": ".npz", "goal_model": ".pt", "policy": ".pt", "evaluation": ".json"}
# the stages of a run's chain that another config builds, by name, and the kind of artifact each
# is (higoc.config.ExperimentConfig.stage_inputs, stage_artifacts): "task_critic", HiGoC's
# terminal value V_task (planner.terminal_value > 0), is the policy artifact of a flat CQL run
NAMED_INPUTS: dict[str, str] = {"task_critic": "policy"}

# the scores of an evaluation result: what a table aggregates over seeds, finite or not stored
RESULT_SCORES: tuple[str, ...] = ("normalized_score", "mean_return", "collision_rate", "success_rate")
# the numbers every evaluation result holds, in the order the store's result columns (and the
# export, and `higoc run`'s last line) list them
RESULT_SCALARS: tuple[str, ...] = (*RESULT_SCORES, "episodes")
# what an evaluation artifact's result must hold: those and the per-episode returns; the rest
# of a result (crashes, lengths, precision, ...) is kept beside them as the run's extra
RESULT_FIELDS: tuple[str, ...] = (*RESULT_SCALARS, "returns")


class ArtifactError(ValueError):
    """An artifact file is missing, truncated, of another format version, or of another kind."""


def check_kind(kind: str) -> None:
    """ValueError naming the known kinds when ``kind`` is not a stage's."""
    if kind not in STAGE_KINDS:
        raise ValueError(f"kind: unknown artifact kind {kind!r}; known: {', '.join(STAGE_KINDS)}")


def store_artifact_path(root: Path, kind: str, key: str) -> Path:
    """Where the service's stages keep an artifact: ``<root>/<kind>/<key><ext>``."""
    return Path(root) / kind / f"{key}{EXTENSIONS[kind]}"


def store_behaviour_path(root: Path, key: str) -> Path:
    """Where the service's datasets keep the SAC behaviour run they were recorded with:
    ``<root>/behaviour/<key>.pt`` (higoc.pipeline.behaviour; no stage record of its own)."""
    return Path(root) / "behaviour" / f"{key}.pt"


def local_artifact_path(workdir: Path, kind: str, key: str) -> Path:
    """Where `higoc run` keeps an artifact: ``<workdir>/<kind>-<key><ext>``."""
    return Path(workdir) / f"{kind}-{key}{EXTENSIONS[kind]}"


PROGRESS_SUFFIX = ".progress.json"


def progress_path(artifact: Path) -> Path:
    """A running stage's progress beside its artifact (higoc.pipeline.resume writes it): the
    loop, steps done of total, the rate and the time left; gone once the artifact is written."""
    artifact = Path(artifact)
    return artifact.with_name(artifact.name + PROGRESS_SUFFIX)


def packed_path(path: Path) -> Path:
    """The packed copy beside a SAC run's file or its resumable checkpoint (higoc.algos.sac,
    "packed runs": the replay buffer as its actions): ``<key>.pt`` -> ``<key>.packed.pt``,
    ``<key>.pt.resume.pt`` -> ``<key>.pt.resume.packed.pt``. A study bundle carries it in place of
    the file it packs."""
    path = Path(path)
    stem = path.name[:-3] if path.name.endswith(".pt") else path.name
    return path.with_name(stem + ".packed.pt")


def read_progress(artifact: Path) -> dict[str, Any] | None:
    """The progress of the stage building ``artifact``, or None (not running, or not a loop)."""
    try:
        data = json.loads(progress_path(artifact).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def evaluation_artifact(result: Mapping[str, Any], config: Mapping[str, Any]) -> dict[str, Any]:
    """The evaluation artifact's one shape: the stage's result and the resolved config."""
    return {"result": dict(result), "config": dict(config)}


def write_evaluation(path: Path, result: Mapping[str, Any], config: Mapping[str, Any]) -> None:
    """Write the evaluation artifact at ``path``, atomically."""
    write_json_atomic(path, evaluation_artifact(result, config))


def evaluation_result(data: Any, path: str | Path) -> dict[str, Any]:
    """The result of a parsed evaluation artifact (either shape); ArtifactError naming what is
    wrong: no ``result`` object, or one that lacks RESULT_FIELDS."""
    result = data.get("result") if isinstance(data, dict) else None
    if not isinstance(result, dict):
        raise ArtifactError(f"evaluation artifact {path}: no 'result' object")
    missing = [f for f in RESULT_FIELDS if f not in result]
    if missing:
        raise ArtifactError(f"evaluation artifact {path}: result lacks {', '.join(missing)}")
    return result


def read_evaluation(path: str | Path) -> dict[str, Any]:
    """The result of the evaluation artifact at ``path``; ArtifactError (a ValueError) when it
    is unreadable or not an evaluation artifact."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"evaluation artifact {path}: unreadable ({exc})") from exc
    return evaluation_result(data, path)
