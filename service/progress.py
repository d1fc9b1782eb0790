"""A running run's stage progress, read from the file the stage writes beside its artifact
(higoc.artifacts.progress_path: higoc.pipeline.resume writes it every 10 s while a loop trains).

The lookup is by the run's config alone: its stage keys give the artifact paths under the
artifact root, so any stage that writes a progress file (the policy stage today, the SAC
behaviour run or another stage later) is found without the service knowing which writes one.
Files only: no SQL here; service.records attaches the answer to a run it reads.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypedDict

from higoc.artifacts import read_progress, store_artifact_path, store_behaviour_path
from higoc.config import ExperimentConfig

# A stage rewrites its file every 10 s while it trains (a step that runs longer, such as a
# learning curve's evaluation, delays the next write); a file older than this is what a
# killed or finished attempt left behind, not a stage at work.
STALE_AFTER_S = 300.0


class ProgressRecord(TypedDict):
    stage: str  # behaviour | dataset | goal_model | policy | evaluation
    key: str
    loop: int
    step: int
    steps: int
    fraction: float
    steps_per_s: float | None
    eta_s: float | None
    resumed_at: list[int] | None
    updated: datetime
    age_s: float


def _candidates(root: Path, config: Mapping[str, Any]) -> list[tuple[str, str, Path]]:
    """(stage, key, artifact path) of the run's stages in build order: the SAC behaviour run
    behind its data first, then dataset, goal model, policy, evaluation."""
    try:
        cfg = ExperimentConfig.model_validate(dict(config))
    except ValueError:  # a config this code no longer reads
        return []
    out: list[tuple[str, str, Path]] = []
    behaviour = cfg.behaviour_key()
    if behaviour is not None:
        out.append(("behaviour", behaviour, store_behaviour_path(root, behaviour)))
    for kind, key in cfg.stage_keys().items():
        if key is not None:
            out.append((kind, key, store_artifact_path(root, kind, key)))
    return out


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def _record(stage: str, key: str, data: Mapping[str, Any], now: float) -> ProgressRecord | None:
    """The progress of one file's contents; None when it is malformed or stale."""
    step, steps, loop, updated = (_number(data.get(k)) for k in ("step", "steps", "loop", "updated"))
    if step is None or steps is None or loop is None or updated is None or steps <= 0:
        return None
    age = now - updated
    if age > STALE_AFTER_S:
        return None
    rate, eta = _number(data.get("steps_per_s")), _number(data.get("eta_s"))
    resumed = data.get("resumed_at")
    return ProgressRecord(
        stage=stage,
        key=key,
        loop=int(loop),
        step=int(step),
        steps=int(steps),
        fraction=min(max(step / steps, 0.0), 1.0),
        steps_per_s=rate,
        eta_s=None if eta is None else max(eta - max(age, 0.0), 0.0),  # time left now, not at the write
        resumed_at=[int(x) for x in resumed]
        if isinstance(resumed, list) and all(_number(x) is not None for x in resumed)
        else None,
        updated=datetime.fromtimestamp(updated, UTC),
        age_s=max(age, 0.0),
    )


def stage_progress(root: Path, config: Mapping[str, Any], now: float | None = None) -> ProgressRecord | None:
    """The progress of the stage the run with ``config`` is building now: of its stages whose
    artifact has a fresh progress file under ``root``, the furthest along (a dataset or goal
    model may be another run's to build and share, a policy is this run's own); None when none
    has one. The caller asks only for running runs: a queued or finished run has no stage at
    work, whatever file a killed attempt left."""
    now = time.time() if now is None else now
    for stage, key, artifact in reversed(_candidates(Path(root), config)):
        data = read_progress(artifact)
        if data is None:
            continue
        rec = _record(stage, key, data, now)
        if rec is not None:
            return rec
    return None
