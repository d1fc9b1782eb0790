"""The stages a run goes through (dataset -> goal model -> policy -> evaluation), as the workers
call them one Ray task each (higoc.pipeline.stages), and the local chain of `higoc run`."""

from higoc.pipeline.stages import (
    ArtifactError,
    Diverged,
    LoadedPolicy,
    MetricSink,
    build_dataset,
    build_goal_model,
    build_policy,
    check_artifact,
    critic_path,
    load_agent,
    load_goal_model,
    load_policy,
    run_evaluation,
    run_local,
)

__all__ = [
    "ArtifactError",
    "Diverged",
    "LoadedPolicy",
    "MetricSink",
    "build_dataset",
    "build_goal_model",
    "build_policy",
    "check_artifact",
    "critic_path",
    "load_agent",
    "load_goal_model",
    "load_policy",
    "run_evaluation",
    "run_local",
]
