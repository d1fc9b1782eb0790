"""The stage cache: one artifact per stage key, built once, shared while in flight, reused after.

A run's chain is dataset -> goal model -> policy -> evaluation (DESIGN.md "Stages"). For each
stage the dispatcher asks `acquire`: an artifact recorded in the store whose file passes the
pipeline's check is reused; a build already in flight is joined (its ObjectRef is shared, so
runs that need it at the same time build it once); otherwise a Ray task is submitted. Files
live at <artifacts>/<kind>/<key><ext>; a missing or corrupt file is rebuilt, never used.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import ray

from higoc.artifacts import STAGE_KINDS, read_evaluation, store_artifact_path
from higoc.config import ExperimentConfig
from workers.tasks import Pipeline, read_metrics, run_policy_batch, run_stage, started_path

log = logging.getLogger("higoc.stages")

MetricRow = tuple[str, int, float]


class ArtifactStore(Protocol):
    """The artifact half of service.queue.RunQueue that the cache uses."""

    def record_artifact(self, kind: str, key: str, path: str, size_bytes: int, built_by_run_id: int | None) -> Any: ...

    def find_artifact(self, kind: str, key: str) -> Any: ...

    def mark_artifact_used(self, kind: str, key: str, run_id: int) -> Any: ...


@dataclass(frozen=True)
class StageOutput:
    """A finished stage: its artifact and the curve it was trained with."""

    kind: str
    key: str
    path: str
    size_bytes: int
    metrics: tuple[MetricRow, ...]
    result: dict[str, Any] | None = None  # evaluation only
    built: bool = False  # True: built by this dispatcher now; False: reused from the store
    wall_s: float = 0.0  # build time in the Ray task (0 when reused)

    def as_task_arg(self) -> dict[str, Any]:
        return {"path": self.path}


@dataclass
class StageBuild:
    """A stage in flight: one Ray task, whichever live runs wait on it."""

    kind: str
    key: str
    path: str
    ref: Any  # ray.ObjectRef
    builder_run_id: int
    users: set[int] = field(default_factory=set)
    bound_s: float = float("inf")  # wall-clock bound of the Ray task once it runs (stage_time_bound_s)
    # time.monotonic() past which it is cancelled: bound_s after its task was first seen
    # running (its started marker, workers.tasks.started_path); until then none
    deadline: float = float("inf")
    # the builds of one batched Ray task (run_policy_batch), this one among them; None: its own task
    batch: list[StageBuild] | None = None

    def members(self) -> list[StageBuild]:
        """The builds its Ray task makes: itself, or every member of its batch."""
        return self.batch if self.batch is not None else [self]


StageHandle = StageOutput | StageBuild


@dataclass(frozen=True)
class BatchMember:
    """One policy stage asked of `StageCache.acquire_batch`: its key, the runs that need it,
    the config it is built from, its upstream handles and its own time bound."""

    key: str
    run_ids: tuple[int, ...]
    cfg: dict[str, Any]
    upstream: dict[str, StageHandle]
    bound_s: float


@dataclass(frozen=True)
class StagePlan:
    """What one run needs: (name, key) per stage in order, and each stage's inputs.

    A stage's name is its artifact kind (STAGE_KINDS) for the run's own stages; a stage another
    config builds has its own name (higoc.artifacts.NAMED_INPUTS: "task_critic", a policy
    artifact), its artifact kind in ``kinds`` and its config in ``configs``."""

    stages: tuple[tuple[str, str], ...]
    inputs: dict[str, tuple[str, ...]]  # name -> upstream names it reads
    kinds: dict[str, str] = field(default_factory=dict)  # name -> artifact kind, where they differ
    configs: dict[str, ExperimentConfig] = field(default_factory=dict)  # name -> the other config building it

    def kind(self, name: str) -> str:
        """The artifact kind of the stage ``name`` (what the store and the cache key it by)."""
        return self.kinds.get(name, name)

    def names(self, kind: str, key: str) -> list[str]:
        """The stages of this plan that are the artifact (kind, key): one, or none."""
        return [name for name, k in self.stages if k == key and self.kind(name) == kind]


def plan_run(cfg: ExperimentConfig) -> StagePlan:
    """The stage chain of a config, with exactly the dependencies its stage keys hash.

    The policy reads the goal model only where its key includes it (HiGoC with eta > 0, or a
    learning curve evaluated through the planner), so otherwise HiGoC-no-noise and IRIS
    policies train beside their goal model, not after it. A HiGoC evaluation with a terminal
    value also waits on its task critic: the policy stage of the flat CQL config beside it
    (ExperimentConfig.task_critic_config), reused by key where that run built it.
    """
    keys = cfg.stage_keys()
    inputs = cfg.stage_inputs()  # which upstream artifacts each stage reads (higoc.config)
    artifacts = cfg.stage_artifacts()  # name -> (artifact kind, key, the config building it)
    stages = tuple((name, key) for name, (_, key, _) in artifacts.items())
    assert tuple(name for name, _ in stages) == tuple(inputs)
    assert all(artifacts[kind][1] == key for kind, key in keys.items() if key is not None)
    kinds = {name: kind for name, (kind, _, _) in artifacts.items() if kind != name}
    configs = {name: c for name, (_, _, c) in artifacts.items() if c is not cfg}
    return StagePlan(stages, inputs, kinds, configs)


# Pessimistic per-unit costs of the stages on one core of the 2-core machine, 2-8x the
# measured ones (BENCHMARKS.md, "Standard preset at 10,000 bf16 steps": collection 0.7 ms an
# env step, goal model 3 ms a step, policies 12-14 ms a step with their curves, HiGoC's
# evaluation 1.2 ms an agent step), and a bound on any task's episode length (800 steps).
_MAX_EPISODE_STEPS = 1000
_ENV_STEP_S = 0.002  # one simulator step of a behaviour policy (dataset collection)
_GOAL_MODEL_STEP_S = 0.01
_POLICY_STEP_S = 0.03
_AGENT_STEP_S = 0.01  # one step of a learned agent, the CEM planner included (evaluation)
_SAC_UPDATE_S = 0.1  # one SAC gradient step (2x256: ~30-50 ms measured on a shared core, 2x128 ~14-60 ms)


def stage_time_bound_s(kind: str, cfg: ExperimentConfig, scale: float, min_s: float) -> float:
    """How long a stage may run before it counts as hung: ``scale`` times an estimate from
    its budget (episodes, gradient steps, evaluation episodes), and at least ``min_s``."""
    episode_steps = _MAX_EPISODE_STEPS * _AGENT_STEP_S
    # a validated config has every group resolved from its preset
    assert cfg.data and cfg.goal_model_train and cfg.policy and cfg.evaluation
    if kind == "dataset":
        d = cfg.data
        estimate = (d.episodes + 2 * d.reference_episodes) * _MAX_EPISODE_STEPS * _ENV_STEP_S
        if d.sac is not None:
            # the SAC run it may train first (higoc.pipeline.behaviour): updates and checkpoint episodes
            checkpoints = d.sac.env_steps // d.sac.checkpoint_every + 2
            estimate += d.sac.env_steps * (_ENV_STEP_S + d.sac.updates_per_step * _SAC_UPDATE_S)
            estimate += checkpoints * d.sac.checkpoint_episodes * _MAX_EPISODE_STEPS * _ENV_STEP_S
    elif kind == "goal_model":
        estimate = cfg.goal_model_train.steps * _GOAL_MODEL_STEP_S
    elif kind == "policy":
        p = cfg.policy
        curve_points = p.steps // p.eval_every if p.eval_every > 0 else 0
        estimate = p.steps * _POLICY_STEP_S + curve_points * p.eval_episodes * episode_steps
    elif kind == "evaluation":
        estimate = cfg.evaluation.episodes * episode_steps
    else:
        raise ValueError(f"stage kind: unknown {kind!r}")
    return max(min_s, scale * estimate)


class StageCache:
    """Shares and reuses stage artifacts; the dispatcher's only way to start a Ray task."""

    def __init__(
        self,
        store: ArtifactStore,
        artifacts_root: str | Path,
        pipeline: Pipeline,
        max_retries: int = 0,
    ) -> None:
        self.store = store
        self.root = Path(artifacts_root).resolve()
        self.pipeline = pipeline
        self.max_retries = max_retries
        self.in_flight: dict[tuple[str, str], StageBuild] = {}
        # (kind, key) -> (path, size, mtime_ns) of a file that passed the check: a changed or
        # deleted file no longer matches and is checked (or rebuilt) again
        self._checked: dict[tuple[str, str], tuple[str, int, int]] = {}
        self.builds_submitted: dict[str, int] = {kind: 0 for kind in STAGE_KINDS}

    def artifact_path(self, kind: str, key: str) -> Path:
        return store_artifact_path(self.root, kind, key)

    # -- lookups -------------------------------------------------------------------------

    def lookup(self, kind: str, key: str) -> StageOutput | None:
        """The recorded artifact for (kind, key) if its file is there and passes the check."""
        info = self.store.find_artifact(kind, key)
        if info is None:
            return None
        path = str(info.path)
        try:
            st = os.stat(path)
        except OSError:
            log.warning("artifact %s %s recorded at %s is missing: rebuilding", kind, key, path)
            return None
        stamp = (path, st.st_size, st.st_mtime_ns)
        if self._checked.get((kind, key)) != stamp:
            try:
                self.pipeline.check(kind, path)
            except Exception as exc:  # any failure of the check means "do not use"
                log.warning("artifact %s %s at %s is unusable (%s): rebuilding", kind, key, path, exc)
                return None
            self._checked[(kind, key)] = stamp
        result = read_evaluation(path) if kind == "evaluation" else None
        return StageOutput(kind, key, path, st.st_size, tuple(read_metrics(path)), result)

    def recorded(self, kind: str, key: str, run_id: int) -> StageOutput:
        """An upstream stage of a reused evaluation: noted as used, not checked or rebuilt.

        Nothing is built from it, so a damaged file there does not matter to this run.
        """
        info = self.store.find_artifact(kind, key)
        if info is None:
            return StageOutput(kind, key, "", 0, ())
        self.store.mark_artifact_used(kind, key, run_id)
        return StageOutput(kind, key, str(info.path), int(info.size_bytes), tuple(read_metrics(info.path)))

    # -- acquire / release ---------------------------------------------------------------

    def acquire(
        self,
        kind: str,
        key: str,
        run_id: int,
        cfg: dict[str, Any],
        upstream: dict[str, StageHandle],
        bound_s: float = float("inf"),
    ) -> StageHandle:
        """The stage for `run_id`: reused, joined in flight, or submitted now (a new Ray task
        is cancelled as hung after ``bound_s``, see `stage_time_bound_s`)."""
        build = self.in_flight.get((kind, key))
        if build is not None:
            build.users.add(run_id)
            return build
        found = self.lookup(kind, key)
        if found is not None:
            self.store.mark_artifact_used(kind, key, run_id)
            return found
        path = self.artifact_path(kind, key)
        started_path(path).unlink(missing_ok=True)  # an earlier attempt's, which would start its clock now
        args = {name: (h.ref if isinstance(h, StageBuild) else h.as_task_arg()) for name, h in upstream.items()}
        ref = run_stage.options(
            num_cpus=1,
            max_retries=self.max_retries,
            retry_exceptions=False,
            name=f"{kind}:{key[:12]}",
        ).remote(
            self.pipeline,
            kind,
            key,
            cfg,
            str(path),
            args.get("dataset"),
            args.get("goal_model"),
            args.get("policy"),
            args.get("task_critic"),
        )
        build = StageBuild(kind, key, str(path), ref, run_id, {run_id}, bound_s)
        self.in_flight[(kind, key)] = build
        self.builds_submitted[kind] += 1
        log.info("build %s %s for run %d", kind, key, run_id)
        return build

    def acquire_batch(self, kind: str, members: list[BatchMember]) -> list[StageHandle]:
        """The policy stages of ``members`` (one policy batch key, distinct keys): each reused or
        joined in flight as `acquire` would, and those left to build submitted together as one
        `run_policy_batch` task with a return per member (a lone one as its own `run_stage`).
        The batch's bound is the sum of its members' (they train at once, each step M of them)."""
        handles: dict[str, StageHandle] = {}
        to_build: list[BatchMember] = []
        for m in members:
            build = self.in_flight.get((kind, m.key))
            if build is not None:
                build.users.update(m.run_ids)
                handles[m.key] = build
                continue
            found = self.lookup(kind, m.key)
            if found is not None:
                for run_id in m.run_ids:
                    self.store.mark_artifact_used(kind, m.key, run_id)
                handles[m.key] = found
                continue
            to_build.append(m)
        if len(to_build) == 1:
            m = to_build[0]
            handles[m.key] = self.acquire(kind, m.key, m.run_ids[0], m.cfg, m.upstream, m.bound_s)
            for run_id in m.run_ids[1:]:
                self.acquire(kind, m.key, run_id, m.cfg, m.upstream, m.bound_s)
        elif to_build:
            for b in self._submit_batch(kind, to_build):
                handles[b.key] = b
        return [handles[m.key] for m in members]

    def _submit_batch(self, kind: str, members: list[BatchMember]) -> list[StageBuild]:
        def arg(h: StageHandle | None) -> Any:
            return None if h is None else (h.ref if isinstance(h, StageBuild) else h.as_task_arg())

        paths = [self.artifact_path(kind, m.key) for m in members]
        for p in paths:
            started_path(p).unlink(missing_ok=True)
        refs = run_policy_batch.options(
            num_cpus=1,
            num_returns=len(members),
            max_retries=self.max_retries,
            retry_exceptions=False,
            name=f"{kind}-batch:{len(members)}:{members[0].key[:12]}",
        ).remote(
            self.pipeline,
            [m.key for m in members],
            [m.cfg for m in members],
            [str(p) for p in paths],
            arg(members[0].upstream.get("dataset")),
            *(arg(m.upstream.get("goal_model")) for m in members),
        )
        bound = sum(m.bound_s for m in members)
        batch: list[StageBuild] = []
        for m, path, ref in zip(members, paths, refs, strict=True):
            build = StageBuild(kind, m.key, str(path), ref, m.run_ids[0], set(m.run_ids), bound, batch=batch)
            batch.append(build)
            self.in_flight[(kind, m.key)] = build
        self.builds_submitted[kind] += len(members)
        log.info(
            "build %s x%d as one batch (%s) for runs %s",
            kind,
            len(members),
            members[0].key[:12],
            ",".join(str(r) for m in members for r in m.run_ids),
        )
        return batch

    def release(self, kind: str, key: str, run_id: int) -> bool:
        """`run_id` no longer waits on (kind, key); cancel the task if nobody else does.

        Returns True when a Ray task was cancelled. A build other live runs share goes on; so
        does a batch while a run waits on any of its members (the member nobody waits for is
        still built and recorded, for whoever asks for it next).
        """
        build = self.in_flight.get((kind, key))
        if build is None:
            return False
        build.users.discard(run_id)
        if any(b.users for b in build.members()):
            return False
        self.cancel(build)
        log.info("cancelled build %s %s (no run waits on it)", kind, key)
        return True

    def cancel(self, build: StageBuild) -> list[StageBuild]:
        """Stop the build's Ray task, whoever waits on it; returns the builds that task made
        (every member of a batch), none of which is in flight any more."""
        members = build.members()
        for b in members:
            self.in_flight.pop((b.kind, b.key), None)
        # force: a task deep in a torch loop or a C call never sees a KeyboardInterrupt
        ray.cancel(build.ref, force=True, recursive=True)
        return members

    def overdue(self) -> list[StageBuild]:
        """Builds in flight past their deadline (hung, or far slower than their budget): bound_s
        after their Ray task was first seen running (its started marker). A build still behind
        its upstream stages, or queued for a CPU, has no deadline yet: waiting is not hanging."""
        now = time.monotonic()
        for b in self.in_flight.values():
            if b.deadline == float("inf") and b.bound_s != float("inf") and started_path(b.path).exists():
                for member in b.members():  # one task: its clock starts for every member at once
                    member.deadline = now + member.bound_s
        return [b for b in self.in_flight.values() if now > b.deadline]

    def build_for(self, ref: Any) -> StageBuild | None:
        for build in self.in_flight.values():
            if build.ref == ref:
                return build
        return None

    def pending_refs(self) -> list[Any]:
        return [b.ref for b in self.in_flight.values()]

    def finish(self, build: StageBuild) -> StageOutput | BaseException:
        """Collect a finished build: record it in the store, or return the error.

        The build leaves the in-flight map whatever happens, so an error here (the task's,
        or the store's while recording: database locked, connection lost, the file gone)
        comes back to the runs that wait on it, which fail and are retried; none is left
        waiting on a build that no longer exists.
        """
        self.in_flight.pop((build.kind, build.key), None)
        try:
            out: dict[str, Any] | BaseException = ray.get(build.ref)
        except Exception as exc:  # RayTaskError, WorkerCrashedError, TaskCancelledError, ...
            return exc
        if isinstance(out, BaseException):  # one member of a batch that failed alone
            return out
        try:
            return self._record(build, out)
        except Exception as exc:
            return exc

    def _record(self, build: StageBuild, out: dict[str, Any]) -> StageOutput:
        st = os.stat(out["path"])
        self.store.record_artifact(build.kind, build.key, out["path"], int(out["size_bytes"]), build.builder_run_id)
        for run_id in sorted(build.users):
            self.store.mark_artifact_used(build.kind, build.key, run_id)
        self._checked[(build.kind, build.key)] = (out["path"], st.st_size, st.st_mtime_ns)
        summary = out.get("summary") or {}
        result = summary.get("result") if build.kind == "evaluation" else None
        metrics = tuple((str(n), int(s), float(v)) for n, s, v in out.get("metrics", ()))
        return StageOutput(
            build.kind,
            build.key,
            out["path"],
            int(out["size_bytes"]),
            metrics,
            result,
            built=True,
            wall_s=float(out.get("wall_s", 0.0)),
        )
