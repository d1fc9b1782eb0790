"""The Ray tasks that build a run's stages (dataset, goal model, policy, evaluation).

The dispatcher submits `run_stage` once per stage key, or `run_policy_batch` once for the
policy stages of several runs that train as one stacked program (one study cell's seeds,
higoc.pipeline.batched); the task calls the science (higoc.pipeline, through a `Pipeline`)
and returns what it built, with its learning curve, one result per stage key either way. It
never opens the database: results travel back to the dispatcher as the task's return.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from higoc.artifacts import STAGE_KINDS, write_evaluation
from higoc.atomic import write_json_atomic
from higoc.errors import Diverged
from workers.ray_runtime import RAY_ENV, apply_ray_env

apply_ray_env()
import ray  # noqa: E402  (after the loopback variables are set)

MetricSink = Callable[[str, int, float], None]
StageInputs = dict[str, str | None]  # stage name -> artifact path of an upstream stage, or None


class Pipeline(Protocol):
    """What a stage task needs from the science; `RealPipeline` is higoc.pipeline.

    Tests run the same dispatcher and stage cache with fast stand-ins of this protocol.
    """

    def prepare(self) -> None:
        """Called once per task before anything else (thread counts, imports)."""

    def build(
        self,
        kind: str,
        cfg: dict[str, Any],
        out_path: str,
        inputs: StageInputs,
        on_metric: MetricSink,
    ) -> dict[str, Any]:
        """Write the stage's artifact at `out_path`; return its summary (evaluation: result)."""

    def check(self, kind: str, path: str) -> None:
        """Raise if the artifact at `path` is unusable (missing, truncated, wrong version)."""


class BatchPipeline(Pipeline, Protocol):
    """A Pipeline that also trains several policy stages as one program."""

    def build_policies(
        self,
        cfgs: list[dict[str, Any]],
        out_paths: list[str],
        inputs: list[StageInputs],
        on_metrics: list[MetricSink],
    ) -> list[BaseException | None]:
        """Write each member's policy artifact at its path; one outcome per member (None: built)."""


def builds_batches(pipeline: Pipeline) -> bool:
    return callable(getattr(pipeline, "build_policies", None))


class RealPipeline:
    """higoc.pipeline behind the `Pipeline` protocol; imported lazily in the Ray worker."""

    def prepare(self) -> None:
        import torch

        # one Ray CPU per task: several tasks on a node must not oversubscribe its cores
        torch.set_num_threads(1)

    def build(
        self,
        kind: str,
        cfg: dict[str, Any],
        out_path: str,
        inputs: StageInputs,
        on_metric: MetricSink,
    ) -> dict[str, Any]:
        from higoc import pipeline
        from higoc.config import ExperimentConfig

        config = ExperimentConfig.model_validate(cfg)
        out = Path(out_path)
        if kind == "dataset":
            return {"meta": pipeline.build_dataset(config, out, on_metric=on_metric)}
        dataset = Path(_need(inputs, "dataset", kind))
        gm_input = inputs.get("goal_model")
        goal_model = Path(gm_input) if gm_input else None
        if kind == "goal_model":
            pipeline.build_goal_model(config, dataset, out, on_metric)
            return {}
        if kind == "policy":
            pipeline.build_policy(config, dataset, goal_model, out, on_metric)
            return {}
        if kind == "evaluation":
            policy = Path(_need(inputs, "policy", kind))
            critic_input = inputs.get("task_critic")
            critic = Path(critic_input) if critic_input else None
            result = pipeline.run_evaluation(config, dataset, goal_model, policy, on_metric, task_critic_path=critic)
            write_evaluation(out, result, config.to_dict())
            return {"result": result}
        raise ValueError(f"kind: unknown stage {kind!r}; known: {', '.join(STAGE_KINDS)}")

    def build_policies(
        self,
        cfgs: list[dict[str, Any]],
        out_paths: list[str],
        inputs: list[StageInputs],
        on_metrics: list[MetricSink],
    ) -> list[BaseException | None]:
        from higoc.config import ExperimentConfig
        from higoc.pipeline.batched import build_policies

        configs = [ExperimentConfig.model_validate(c) for c in cfgs]
        dataset = Path(_need(inputs[0], "dataset", "policy"))
        gms = [Path(gm) if (gm := i.get("goal_model")) else None for i in inputs]
        return build_policies(configs, dataset, gms, [Path(p) for p in out_paths], on_metrics)

    def check(self, kind: str, path: str) -> None:
        from higoc import pipeline

        pipeline.check_artifact(kind, Path(path))


def _need(inputs: StageInputs, name: str, kind: str) -> str:
    value = inputs.get(name)
    if not value:
        raise ValueError(f"inputs.{name}: stage {kind!r} needs the {name} artifact")
    return value


def metrics_path(artifact: str | Path) -> Path:
    """The learning curve beside an artifact, so runs that reuse it get the curve too."""
    p = Path(artifact)
    return p.with_name(p.name + ".metrics.json")


def read_metrics(artifact: str | Path) -> list[tuple[str, int, float]]:
    try:
        rows = json.loads(metrics_path(artifact).read_text(encoding="utf-8"))
        return [(str(n), int(s), float(v)) for n, s, v in rows]
    except (OSError, ValueError, TypeError):
        return []  # a curve is nice to have; a missing one never blocks reuse


def started_path(artifact: str | Path) -> Path:
    """The marker a stage's Ray task writes beside its artifact when it starts running: the
    dispatcher counts a stage's time bound from then (StageCache.overdue), not from its
    submission, so time spent behind its upstream stages or waiting for a CPU is never a hang.
    A hidden name: a study bundle leaves it behind (service.study._companions)."""
    path = Path(artifact)
    return path.parent / f".{path.name}.started"


def _mark_started(out_paths: list[Path]) -> None:
    for out in out_paths:
        out.parent.mkdir(parents=True, exist_ok=True)
        started_path(out).write_text(f"{os.getpid()} {time.time():.3f}\n")


def _input_path(upstream: dict[str, Any] | None) -> str | None:
    return None if upstream is None else str(upstream["path"])


def _run_stage(
    pipeline: Pipeline,
    kind: str,
    key: str,
    cfg: dict[str, Any],
    out_path: str,
    dataset: dict[str, Any] | None,
    goal_model: dict[str, Any] | None,
    policy: dict[str, Any] | None,
    task_critic: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Build one stage. Upstream outputs arrive resolved (Ray passes a finished ref's value);
    ``task_critic``: the policy artifact an evaluation with a terminal value reads."""
    _mark_started([Path(out_path)])
    for name, value in RAY_ENV.items():
        os.environ.setdefault(name, value)
    pipeline.prepare()
    started = time.monotonic()
    metrics: list[tuple[str, int, float]] = []

    def on_metric(name: str, step: int, value: float) -> None:
        metrics.append((name, int(step), float(value)))

    out = Path(out_path)  # its folder made by _mark_started
    inputs: StageInputs = {
        "dataset": _input_path(dataset),
        "goal_model": _input_path(goal_model),
        "policy": _input_path(policy),
        "task_critic": _input_path(task_critic),
    }
    summary = pipeline.build(kind, cfg, out_path, inputs, on_metric)
    if not out.exists():
        raise RuntimeError(f"stage {kind} {key}: the pipeline wrote nothing at {out}")
    write_json_atomic(metrics_path(out), metrics)
    return {
        "kind": kind,
        "key": key,
        "path": str(out),
        "size_bytes": out.stat().st_size,
        "metrics": metrics,
        "summary": summary,
        "pid": os.getpid(),
        "wall_s": time.monotonic() - started,
    }


def _member_error(exc: BaseException) -> BaseException:
    """A member's failure as it travels back through Ray: Diverged as itself (it pickles with
    its step), anything else as a RuntimeError carrying its traceback."""
    if isinstance(exc, Diverged):
        return exc
    return RuntimeError("".join(traceback.format_exception(exc)).strip())


def _run_policy_batch(
    pipeline: BatchPipeline,
    keys: list[str],
    cfgs: list[dict[str, Any]],
    out_paths: list[str],
    dataset: dict[str, Any] | None,
    *goal_models: dict[str, Any] | None,
) -> tuple[dict[str, Any] | BaseException, ...]:
    """Build the policy stages ``keys`` as one stacked program; one return per member, each
    what `_run_stage` returns for it alone, or the exception that stopped that member."""
    _mark_started([Path(p) for p in out_paths])
    for name, value in RAY_ENV.items():
        os.environ.setdefault(name, value)
    pipeline.prepare()
    started = time.monotonic()
    metrics: list[list[tuple[str, int, float]]] = [[] for _ in keys]

    def sink(k: int) -> MetricSink:
        def on_metric(name: str, step: int, value: float) -> None:
            metrics[k].append((name, int(step), float(value)))

        return on_metric

    inputs: list[StageInputs] = [
        {"dataset": _input_path(dataset), "goal_model": _input_path(gm), "policy": None} for gm in goal_models
    ]
    outcomes = pipeline.build_policies(cfgs, out_paths, inputs, [sink(k) for k in range(len(keys))])
    wall = time.monotonic() - started
    results: list[dict[str, Any] | BaseException] = []
    for k, (key, out_path, outcome) in enumerate(zip(keys, out_paths, outcomes, strict=True)):
        out = Path(out_path)
        if outcome is not None:
            results.append(_member_error(outcome))
        elif not out.exists():
            results.append(RuntimeError(f"stage policy {key}: the pipeline wrote nothing at {out}"))
        else:
            write_json_atomic(metrics_path(out), metrics[k])
            results.append(
                {
                    "kind": "policy",
                    "key": key,
                    "path": str(out),
                    "size_bytes": out.stat().st_size,
                    "metrics": metrics[k],
                    "summary": {"batch_members": len(keys)},
                    "pid": os.getpid(),
                    "wall_s": wall,
                }
            )
    return tuple(results)


# num_cpus, max_retries and the name are set per submission with .options(); Ray retries
# only crashed worker processes (retry_exceptions=False): application errors come back to
# the dispatcher, which counts attempts in the store.
run_stage = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(_run_stage)
run_policy_batch = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(_run_policy_batch)
