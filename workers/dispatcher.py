"""The dispatcher: claims runs from the store's queue, runs their stages on Ray, writes back.

It only does concurrency: every change to a run goes through service.queue.RunQueue (claim,
renew, complete, fail, cancel), never SQL of its own. Ray tasks return their results here;
they never open the database. Attempts are counted in the store alone: Ray does not retry a
stage behind its back (`ray_max_retries` 0), so a crashed worker process costs the runs that
waited on it one attempt each, and their error says so. A dispatcher that dies leaves leases
that expire, and the next dispatcher (or another one beside it) takes the runs over; a stale
completion is dropped by the queue's compare-and-set (owner and attempt), so no run gets two
results.

Bounded, whatever fails: every loop turn renews the leases first, and each phase after it
(reclaim, claim, cancellations, results) fails alone, so a database error in one does not
cost healthy runs their leases. A stage that runs past its time bound (`stage_time_bound_s`,
from its budget) is cancelled and its runs fail with a retryable error. A result whose
`complete` call fails stays held (and renewed) and is sent again on the next turn.

Learning curves: a run's curve is the metrics of every stage of its chain (goal_model/...,
critic/..., actor/..., eval/...), stored with its result in one `complete` call. A shared or
reused stage gives its curve to every run that uses it (it is kept beside the artifact as
<artifact>.metrics.json), so each run's page shows how its policy was trained.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray

from higoc.artifacts import RESULT_FIELDS, STAGE_KINDS
from higoc.config import ExperimentConfig
from higoc.errors import Diverged
from service.failures import failure_cause
from service.queue import ClaimedRun, Metric, RunQueue, RunResult, retry_delay
from service.status import RunStatus
from workers.stage_cache import (
    BatchMember,
    StageBuild,
    StageCache,
    StageHandle,
    StageOutput,
    StagePlan,
    plan_run,
    stage_time_bound_s,
)
from workers.tasks import Pipeline, RealPipeline, builds_batches

log = logging.getLogger("higoc.dispatcher")


@dataclass(frozen=True)
class DispatcherSettings:
    """Timing and capacity of the dispatcher loop."""

    lease_s: float = 60.0  # a run's lease; renewed every lease_s / 3 while it runs
    poll_s: float = 0.5  # longest wait for a Ray result before looking at the queue again
    reclaim_every_s: float = 5.0
    retry_base_s: float = 5.0  # backoff of application failures; the queue doubles it per attempt
    runs_per_cpu: int = 2  # runs held per cluster CPU, so CPUs stay busy while runs share a stage
    max_runs: int | None = None  # fixed cap on runs held, overriding runs_per_cpu
    capacity_every_s: float = 5.0  # how often the cluster's live CPUs are read again
    # Ray's retries of a crashed worker process, per stage task; 0: the store counts every try
    ray_max_retries: int = 0
    stage_time_scale: float = 10.0  # a stage's bound: this times its budget's estimate ...
    stage_time_min_s: float = 600.0  # ... and never less than this
    # the most policy stages one Ray task trains as one stacked program (the seeds of a study
    # cell, higoc.pipeline.batched; configs with one ExperimentConfig.policy_batch_key); 1: alone
    batch_policies: int = 5

    def __post_init__(self) -> None:
        if self.lease_s <= 0 or self.poll_s <= 0:
            raise ValueError("lease_s and poll_s: must be > 0")
        if self.stage_time_scale < 0 or self.stage_time_min_s <= 0:
            raise ValueError("stage_time_scale: must be >= 0; stage_time_min_s: must be > 0")
        if self.max_runs is not None and self.max_runs < 1:
            raise ValueError(f"max_runs: must be >= 1, got {self.max_runs}")
        if self.batch_policies < 1:
            raise ValueError(f"batch_policies: must be >= 1, got {self.batch_policies}")


@dataclass
class LiveRun:
    """A run this dispatcher holds the lease of."""

    claim: ClaimedRun
    cfg: ExperimentConfig
    plan: StagePlan
    outputs: dict[str, StageOutput] = field(default_factory=dict)
    handles: dict[str, StageHandle] = field(default_factory=dict)
    renewed_at: float = field(default_factory=time.monotonic)
    resume_at: int = 0  # the stage its acquisition waits at (a policy stage to batch)

    @property
    def id(self) -> int:
        return self.claim.id

    def done(self) -> bool:
        return all(kind in self.outputs for kind, _ in self.plan.stages)


def _pid_alive(pid: int) -> bool:
    """Whether a process of this pid runs on this host (one of another user counts as alive)."""
    if pid <= 0:
        return True  # not a pid we can ask about: leave its runs to their leases
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def default_owner() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def _policy_groups(runs: list[LiveRun]) -> list[list[list[LiveRun]]]:
    """Runs waiting at a policy stage that can batch, grouped by policy batch key: per group, the
    runs of each distinct policy key (keys, and runs within a key, in claim order)."""
    groups: dict[str, dict[str, list[LiveRun]]] = {}
    for run in runs:
        bkey = run.cfg.policy_batch_key()
        assert bkey is not None
        groups.setdefault(bkey, {}).setdefault(run.plan.stages[run.resume_at][1], []).append(run)
    return [list(by_key.values()) for by_key in groups.values()]


class Dispatcher:
    """One dispatcher loop over a RunQueue and a connected Ray."""

    def __init__(
        self,
        queue: RunQueue,
        artifacts_root: str | Path,
        settings: DispatcherSettings | None = None,
        pipeline: Pipeline | None = None,
        owner: str | None = None,
    ) -> None:
        self.queue = queue
        self.settings = settings or DispatcherSettings()
        self.owner = owner or default_owner()
        self.cache = StageCache(
            queue,
            artifacts_root,
            pipeline or RealPipeline(),
            self.settings.ray_max_retries,
        )
        self.live: dict[int, LiveRun] = {}
        # runs held whose policy stage waits to train in a batch with others of its batch key
        # (`_start_waiting`): claimed one at a time as slots free up, they still batch
        self.waiting: list[LiveRun] = []
        self.counts = {"completed": 0, "failed": 0, "cancelled": 0, "stale": 0, "lost": 0}
        self._last_reclaim = 0.0
        self._capacity = 0
        self._capacity_at = 0.0
        self._cpus = 1
        self.batching = self.settings.batch_policies > 1 and builds_batches(self.cache.pipeline)

    # -- the loop ------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Work until `stop` is set; then give back the runs held and return.

        A stop (SIGTERM: a deploy, a restart) cancels the builds in flight and gives each
        run back to the queue unfinished (`RunQueue.release`): claimable at once, its
        attempt not counted. A dispatcher that dies instead leaves its leases to expire, and
        another dispatcher (or this one, restarted) takes the runs over.
        """
        log.info("dispatcher %s started", self.owner)
        self.adopt_orphans()
        while not stop.is_set():
            try:
                self.step(stop)
            except Exception:
                # a database hiccup (locked, connection reset) must not end the loop: the
                # leases of what runs survive a few seconds' pause
                log.exception("dispatcher step failed; retrying")
                stop.wait(min(5.0, self.settings.lease_s / 6))
        log.info("dispatcher %s stopping; giving back %d run(s) in flight", self.owner, len(self.live))
        self.give_back()

    def adopt_orphans(self) -> list[int]:
        """Give back, uncounted, the runs an earlier dispatcher on this host held when it died
        (`RunQueue.release_orphans`): a machine stopped mid-study costs its running runs no
        attempt, and they are claimable at once instead of after their leases expire."""
        try:
            ids = self.queue.release_orphans(socket.gethostname(), _pid_alive)
        except Exception:
            log.exception("could not give back the runs of dead dispatchers; their leases will expire")
            return []
        if ids:
            log.info(
                "run(s) %s given back: their dispatcher on this host is gone (attempt not counted)",
                ",".join(map(str, ids)),
            )
        return ids

    def give_back(self) -> None:
        """Cancel the builds of every run held and return the runs to the queue unfinished;
        what cannot be given back (a database error) is left to its lease."""
        for run in list(self.live.values()):
            try:
                self._release(run)
                status = self.queue.release(run.id, self.owner, run.claim.attempts)
            except Exception:
                log.exception("run %d: could not give it back; its lease will expire", run.id)
                continue
            log.info("run %d given back: %s", run.id, status or "lease already lost")

    def step(self, stop: threading.Event | None = None) -> None:
        """One iteration: renew, reclaim, claim, honour cancellations, bound stage times,
        collect results. Each phase fails alone (logged), so the renewals of the runs held
        never wait on, or are skipped by, another phase's database error; the first error
        is raised once the turn is over."""
        failure: BaseException | None = None
        for phase in (
            self._renew,
            self._reclaim,
            self._shed,
            lambda: self._claim(stop),
            self._start_waiting,
            self._cancellations,
            self._overdue,
            lambda: self._collect(stop),
            self._complete_ready,
        ):
            try:
                phase()
            except Exception as exc:
                log.exception("dispatcher phase %s failed", getattr(phase, "__name__", "claim/collect"))
                failure = failure or exc
        if failure is not None:
            raise failure

    def _reclaim(self) -> None:
        now = time.monotonic()
        if now - self._last_reclaim >= self.settings.reclaim_every_s:
            self._last_reclaim = now
            n = self.queue.reclaim_expired()
            if n:
                log.info("reclaimed %d run(s) with expired leases", n)

    def capacity(self) -> int:
        """Runs held at once: runs_per_cpu per cluster CPU, or batch_policies per CPU when
        policies train in batches (so every CPU can train a full batch), or max_runs."""
        now = time.monotonic()
        if now - self._capacity_at > self.settings.capacity_every_s or self._capacity == 0:
            # the live nodes' CPUs: a node that died leaves cluster_resources once Ray marks it dead
            self._cpus = max(1, int(ray.cluster_resources().get("CPU", 0)))
            per_cpu = max(self.settings.runs_per_cpu, self.settings.batch_policies if self.batching else 0)
            self._capacity = max(1, self._cpus * per_cpu)
            self._capacity_at = now
        if self.settings.max_runs is not None:
            return self.settings.max_runs
        return self._capacity

    def _shed(self) -> None:
        """Give back the runs held beyond the capacity (a node left the cluster): newest claims
        first, and only runs none of whose stages has finished, so no finished work is dropped.
        Each goes back to the queue unfinished (its attempt not counted), claimable by any
        dispatcher with room, instead of waiting here for CPUs that are gone."""
        surplus = len(self.live) - self.capacity()
        if surplus <= 0:
            return
        fresh = [r for r in self.live.values() if not r.outputs]
        for run in sorted(fresh, key=lambda r: r.claim.id, reverse=True)[:surplus]:
            self._release(run)
            status = self.queue.release(run.id, self.owner, run.claim.attempts)
            log.info(
                "run %d given back: %d run(s) held for %d slot(s); %s",
                run.id,
                len(self.live) + 1,
                self.capacity(),
                status or "lease already lost",
            )

    def _claim(self, stop: threading.Event | None = None) -> None:
        if stop is not None and stop.is_set():
            return
        free = self.capacity() - len(self.live)
        if free <= 0:
            return
        for claim in self.queue.claim(self.owner, self.settings.lease_s, limit=free):
            self._start(claim, self.waiting if self.batching else None)
            # a start may check artifacts it reuses (the first check imports torch, ~3 s; a
            # 25 MB dataset then takes 0.15 s): renew what is due between starts
            self._renew()

    def _tasks_in_flight(self, besides: list[LiveRun]) -> int:
        """Ray tasks this dispatcher has running or queued (a batch is one task), but those the
        runs ``besides`` wait on upstream (their dataset, goal model): those run first anyway."""
        upstream = {id(h) for r in besides for h in r.handles.values() if isinstance(h, StageBuild)}
        return len(
            {
                id(b.batch) if b.batch is not None else id(b)
                for b in self.cache.in_flight.values()
                if id(b) not in upstream
            }
        )

    def _start_waiting(self) -> None:
        """Start the policy stages of the waiting runs: a batch key's runs as soon as they fill
        a batch (batch_policies distinct policy keys), the rest once a CPU would otherwise be
        free (fewer tasks in flight, besides their own upstream stages, than the cluster has
        CPUs), split over the CPUs free. Runs freed one at a time (a
        cell's evaluations finishing one by one) so wait, while the CPU is busy anyway, for the
        others of their cell, and train stacked instead of alone."""
        self.waiting[:] = [r for r in self.waiting if self.live.get(r.id) is r]
        if not self.waiting:
            return
        size = self.settings.batch_policies
        free_cpus = self._cpus - self._tasks_in_flight(self.waiting)
        ready: list[LiveRun] = []
        for members in _policy_groups(self.waiting):
            whole = len(members) - len(members) % size
            take = members if free_cpus > 0 else members[:whole]
            ready.extend(r for runs in take for r in runs)
        if ready:
            started = {r.id for r in ready}
            self.waiting[:] = [r for r in self.waiting if r.id not in started]
            self._start_batched(ready, max(free_cpus, 1))

    def _start_batched(self, deferred: list[LiveRun], cpus: int) -> None:
        """The policy stages of ``deferred`` runs: grouped by policy batch key, each group's
        distinct policy keys cut into batches of at most batch_policies (and into at least as
        many batches as ``cpus``, the CPUs free for them, while a batch has two members or
        more, so no CPU idles behind one batch), each acquired as one task
        (StageCache.acquire_batch); then every run's later stages as usual."""
        batches: list[list[list[LiveRun]]] = []
        size = self.settings.batch_policies
        for members in _policy_groups(deferred):
            batches.extend(members[i : i + size] for i in range(0, len(members), size))
        while len(batches) < cpus and any(len(b) > 1 for b in batches):
            biggest = max(batches, key=len)
            batches.remove(biggest)
            half = (len(biggest) + 1) // 2
            batches.extend([biggest[:half], biggest[half:]])
        for batch in batches:
            runs = [r for runs_of_key in batch for r in runs_of_key]
            try:
                specs = [self._batch_member(runs_of_key) for runs_of_key in batch]
                handles = self.cache.acquire_batch("policy", specs)
            except Exception:
                for run in runs:
                    self._fail(run, f"could not start its policy stage:\n{traceback.format_exc()}")
                continue
            for runs_of_key, handle in zip(batch, handles, strict=True):
                for run in runs_of_key:
                    run.handles["policy"] = handle
                    if isinstance(handle, StageOutput):
                        run.outputs["policy"] = handle
                    self._acquire(run, run.resume_at + 1, None)

    def _batch_member(self, runs: list[LiveRun]) -> BatchMember:
        run = runs[0]
        kind, key = run.plan.stages[run.resume_at]
        upstream = {name: run.handles[name] for name in run.plan.inputs[kind]}
        bound = stage_time_bound_s(kind, run.cfg, self.settings.stage_time_scale, self.settings.stage_time_min_s)
        return BatchMember(key, tuple(r.id for r in runs), run.cfg.to_dict(), upstream, bound)

    def _start(self, claim: ClaimedRun, deferred: list[LiveRun] | None = None) -> None:
        """Take a claimed run on: its stages reused, joined or submitted. With ``deferred``,
        a policy stage that can train in a batch is left for `_start_batched`, the run added
        to ``deferred``."""
        try:
            cfg = ExperimentConfig.model_validate(claim.config)
            plan = plan_run(cfg)
        except Exception:
            self._fail_run_claim(claim, f"invalid config:\n{traceback.format_exc()}")
            return
        run = LiveRun(claim, cfg, plan)
        self.live[run.id] = run
        log.info("run %d (attempt %d/%d) claimed", run.id, claim.attempts, claim.max_attempts)
        try:
            eval_key = plan.stages[-1][1]
            if ("evaluation", eval_key) not in self.cache.in_flight and (
                found := self.cache.lookup("evaluation", eval_key)
            ) is not None:
                # evaluated before (another sweep, an earlier dispatcher): nothing to build
                self.queue.mark_artifact_used("evaluation", eval_key, run.id)
                for name, key in plan.stages[:-1]:
                    run.outputs[name] = self.cache.recorded(plan.kind(name), key, run.id)
                run.outputs["evaluation"] = found
                self._complete(run)
                return
        except Exception:
            self._fail(run, f"could not start its stages:\n{traceback.format_exc()}")
            return
        self._acquire(run, 0, deferred if cfg.policy_batch_key() is not None else None)

    def _acquire(self, run: LiveRun, start: int, deferred: list[LiveRun] | None) -> None:
        """Acquire the run's stages from index ``start`` on; with ``deferred``, stop before a
        policy stage not already built or in flight and add the run there (`_start_batched`).
        A stage another config builds (the task critic) is acquired by its artifact kind and key
        with that config, so the run that owns it and this one share one build."""
        cfg_dict = run.cfg.to_dict()
        try:
            for i in range(start, len(run.plan.stages)):
                name, key = run.plan.stages[i]
                if name == "policy" and deferred is not None and ("policy", key) not in self.cache.in_flight:
                    run.resume_at = i
                    deferred.append(run)
                    return
                kind = run.plan.kind(name)
                builder = run.plan.configs.get(name)
                upstream = {up: run.handles[up] for up in run.plan.inputs[name]}
                bound = stage_time_bound_s(
                    kind, builder or run.cfg, self.settings.stage_time_scale, self.settings.stage_time_min_s
                )
                stage_cfg = cfg_dict if builder is None else builder.to_dict()
                handle = self.cache.acquire(kind, key, run.id, stage_cfg, upstream, bound)
                run.handles[name] = handle
                if isinstance(handle, StageOutput):
                    run.outputs[name] = handle
        except Exception:
            self._fail(run, f"could not start its stages:\n{traceback.format_exc()}")
            return
        if run.done():
            self._complete(run)  # everything was built before: reuse only

    # -- cancellation, leases ------------------------------------------------------------

    def _cancellations(self) -> None:
        for run_id in self.queue.cancel_requested(self.owner):
            run = self.live.get(run_id)
            if run is not None:
                self._release(run)
            attempt = run.claim.attempts if run is not None else None
            if self.queue.mark_cancelled(run_id, self.owner, attempt):
                self.counts["cancelled"] += 1
                log.info("run %d cancelled", run_id)

    def _renew(self) -> None:
        now = time.monotonic()
        every = self.settings.lease_s / 3
        for run in list(self.live.values()):
            if now - run.renewed_at < every:
                continue
            if self.queue.renew(run.id, self.owner, self.settings.lease_s, run.claim.attempts):
                run.renewed_at = now
            else:
                # the lease expired and someone else may hold the run: stop working on it
                log.warning("run %d: lease lost; dropping it", run.id)
                self.counts["lost"] += 1
                self._release(run)

    def _release(self, run: LiveRun) -> None:
        """Forget `run` and cancel the builds only it waits on (downstream first)."""
        self.live.pop(run.id, None)
        for name, _ in reversed(run.plan.stages):
            handle = run.handles.get(name)
            if isinstance(handle, StageBuild):
                self.cache.release(handle.kind, handle.key, run.id)

    def _overdue(self) -> None:
        """Cancel the builds past their time bound; their runs fail, to be retried."""
        for build in self.cache.overdue():
            if self.cache.in_flight.get((build.kind, build.key)) is not build:
                continue  # cancelled already, with the other members of its batch
            cancelled = self.cache.cancel(build)
            users = [self.live[u] for u in sorted({u for b in cancelled for u in b.users}) if u in self.live]
            log.warning(
                "build %s %s ran past its bound of %.0f s: cancelled",
                build.kind,
                build.key,
                build.bound_s,
            )
            for run in users:
                self._fail(
                    run,
                    f"stage {build.kind} {build.key} ran past its time bound of "
                    f"{build.bound_s:.0f} s (DispatcherSettings.stage_time_scale x its budget's "
                    "estimate): cancelled",
                )

    # -- results -------------------------------------------------------------------------

    def _collect(self, stop: threading.Event | None) -> None:
        refs = self.cache.pending_refs()
        if not refs:
            if stop is not None:
                stop.wait(self.settings.poll_s)
            else:
                time.sleep(self.settings.poll_s)
            return
        ready, _ = ray.wait(refs, num_returns=1, timeout=self.settings.poll_s)
        if not ready:
            return
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        builds = [b for b in (self.cache.build_for(r) for r in ready) if b is not None]
        # upstream before downstream, so a run's outputs fill in chain order
        builds.sort(key=lambda b: STAGE_KINDS.index(b.kind))
        for build in builds:
            users = [self.live[u] for u in sorted(build.users) if u in self.live]
            outcome = self.cache.finish(build)
            if isinstance(outcome, BaseException):
                log.warning("build %s %s failed: %s", build.kind, build.key, failure_cause(_error_text(outcome)))
                retryable = not _is_diverged(outcome)
                for run in users:
                    self._fail(
                        run,
                        f"stage {build.kind} {build.key} failed:\n{_error_text(outcome)}",
                        retryable=retryable,
                    )
                continue
            log.info(
                "built %s %s in %.1f s for run(s) %s",
                build.kind,
                build.key,
                outcome.wall_s,
                ",".join(str(r.id) for r in users) or "-",
            )
            for run in users:
                # the stage(s) of its chain this artifact is: its own, or one another config
                # builds (a HiGoC evaluation's task critic is a CQL run's policy)
                for name in run.plan.names(build.kind, build.key):
                    run.outputs[name] = outcome
                    run.handles[name] = outcome

    def _complete_ready(self) -> None:
        for run in [r for r in self.live.values() if r.done()]:
            self._complete(run)

    def _complete(self, run: LiveRun) -> None:
        """Send the run's result. It stays held (and renewed) until the store has answered,
        so a failed call is sent again next turn rather than left to expire as "worker lost"."""
        evaluation = run.outputs["evaluation"]
        result = evaluation.result or {}
        metrics: list[Metric] = []
        for stage, _ in run.plan.stages:
            if stage in run.plan.configs:
                continue  # another run's curve (the task critic's training): that run's to show
            metrics.extend(Metric(step, name, value) for name, step, value in run.outputs[stage].metrics)
        extra = {k: v for k, v in result.items() if k not in RESULT_FIELDS}
        extra["stage_keys"] = {kind: key for kind, key in run.plan.stages}
        extra["reused"] = [kind for kind, _ in run.plan.stages if not run.outputs[kind].built]
        run_result = RunResult(
            normalized_score=float(result["normalized_score"]),
            mean_return=float(result["mean_return"]),
            collision_rate=float(result["collision_rate"]),
            success_rate=float(result["success_rate"]),
            episodes=int(result["episodes"]),
            returns=[float(r) for r in result["returns"]],
            extra=_jsonable(extra),
        )
        try:
            done = self.queue.complete(run.id, self.owner, run_result, metrics, run.claim.attempts)
        except Exception:
            log.exception("run %d: could not store its result; trying again next turn", run.id)
            return
        self.live.pop(run.id, None)
        if done:
            self.counts["completed"] += 1
            log.info(
                "run %d succeeded: normalized_score %.1f, collision_rate %.2f",
                run.id,
                run_result.normalized_score,
                run_result.collision_rate,
            )
        else:
            # our lease expired and the run moved on; the queue kept the other result
            self.counts["stale"] += 1
            log.warning("run %d: result dropped, the lease was stale", run.id)

    def _fail(self, run: LiveRun, error: str, retryable: bool = True) -> None:
        self._release(run)
        try:
            self._fail_run_claim(run.claim, error, retryable)
        except Exception:
            # not held any more, so not renewed: the lease expires and the run is retried
            # (or failed as "worker lost" on its last attempt)
            log.exception("run %d: could not record its failure; its lease will expire", run.id)

    def _fail_run_claim(self, claim: ClaimedRun, error: str, retryable: bool = True) -> None:
        delay = retry_delay(self.settings.retry_base_s, claim.attempts)
        status = self.queue.fail(
            claim.id,
            self.owner,
            error,
            retry_delay_s=self.settings.retry_base_s,
            retryable=retryable,
            attempt=claim.attempts,
        )
        if status is None:
            self.counts["stale"] += 1
            log.warning("run %d: failure dropped, the lease was stale", claim.id)
            return
        if status == RunStatus.FAILED:
            self.counts["failed"] += 1
        log.warning(
            "run %d attempt %d/%d failed -> %s%s",
            claim.id,
            claim.attempts,
            claim.max_attempts,
            status,
            f" (retry in {delay:.0f} s)" if status != RunStatus.FAILED else "",
        )


def _is_diverged(exc: BaseException) -> bool:
    """A diverged training is deterministic under its seed: a retry would diverge again.
    Ray wraps a task's exception; the original is its ``cause``."""
    return isinstance(exc, Diverged) or isinstance(getattr(exc, "cause", None), Diverged)


def _error_text(exc: BaseException) -> str:
    # a RayTaskError's str() carries the remote traceback; others get their local one
    text = str(exc)
    if "Traceback" in text:
        return text
    return "".join(traceback.format_exception(exc)).strip()


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)
