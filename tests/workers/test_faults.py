"""Faults injected into a real dispatcher on the session's real local Ray and a real SQLite
store (fast stand-in stages): the database failing at the worst moments, a stage that hangs,
a loop phase that keeps failing, a dispatcher stopped past its lease and then continued.

The database faults come from a RunQueue over the same file whose chosen calls raise
SQLAlchemy's OperationalError, as a locked SQLite or a restarted PostgreSQL does."""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import pytest
from sqlalchemy.exc import OperationalError
from worker_fakes import FakePipeline
from workers_support import FAKE_ARGS, FAST, Store, drain, smoke, start_dispatcher, stop, wait_for

from service.queue import RunQueue
from workers.dispatcher import Dispatcher, DispatcherSettings

pytestmark = pytest.mark.usefixtures("ray_session")


class FlakyQueue(RunQueue):
    """The real queue, whose methods named in `fail` raise for their first n calls (n < 0:
    every call)."""

    def __init__(self, queue: RunQueue, fail: dict[str, int]) -> None:
        super().__init__(queue._engine)
        self.failing = dict(fail)
        self.raised: dict[str, int] = {name: 0 for name in fail}

    def _maybe_fail(self, name: str) -> None:
        left = self.failing.get(name, 0)
        if left != 0:
            self.failing[name] = left - 1 if left > 0 else left
            self.raised[name] += 1
            raise OperationalError(f"injected: {name}", {}, Exception("database is locked"))

    def record_artifact(self, *args: Any, **kwargs: Any) -> Any:
        self._maybe_fail("record_artifact")
        return super().record_artifact(*args, **kwargs)

    def complete(self, *args: Any, **kwargs: Any) -> bool:
        self._maybe_fail("complete")
        return super().complete(*args, **kwargs)

    def cancel_requested(self, owner: str) -> list[int]:
        self._maybe_fail("cancel_requested")
        return super().cancel_requested(owner)


def make(store: Store, queue: RunQueue | None = None, delay_s: float = 0.2, **settings: Any) -> Dispatcher:
    s = DispatcherSettings(**{**FAST.__dict__, **settings})
    return Dispatcher(queue or store.queue, store.artifacts, s, pipeline=FakePipeline(str(store.markers), delay_s))


def step_through_errors(d: Dispatcher, store: Store, ids: list[int], timeout_s: float = 90.0) -> dict[int, Any]:
    """Step like Dispatcher.run does: a failing turn is logged and the loop goes on."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            d.step()
        except OperationalError:
            time.sleep(0.05)
        runs = store.runs(ids)
        if all(r.status in ("succeeded", "failed", "cancelled") for r in runs.values()):
            return runs
    raise AssertionError(f"runs not finished: {[(r.id, r.status) for r in store.runs(ids).values()]}")


def test_database_failing_while_a_build_is_recorded_retries_its_runs(store: Store) -> None:
    # two runs share one dataset; recording it fails once: both must be retried and finish,
    # none left running on a build that is no longer in flight
    ids = store.add_sweep([smoke(horizon=1, seed=4), smoke(horizon=3, seed=4)])
    queue = FlakyQueue(store.queue, {"record_artifact": 1})
    runs = drain(make(store, queue), store, ids)
    assert queue.raised["record_artifact"] == 1
    assert {r.status for r in runs.values()} == {"succeeded"}
    assert sorted(r.attempts for r in runs.values()) == [2, 2]
    assert all("injected: record_artifact" in (r.error or "") for r in runs.values())
    assert {i: len(r) for i, r in store.results(ids).items()} == {i: 1 for i in ids}


def test_a_result_that_cannot_be_stored_is_kept_and_sent_again(store: Store) -> None:
    ids = store.add_sweep([smoke(seed=6)], max_attempts=1)
    queue = FlakyQueue(store.queue, {"complete": 2})
    d = make(store, queue)
    runs = step_through_errors(d, store, ids)
    assert queue.raised["complete"] == 2
    run = runs[ids[0]]
    # one attempt, so before the fix a lost result ended the run "failed: worker lost"
    assert run.status == "succeeded" and run.attempts == 1 and run.error is None
    assert len(store.results(ids)[ids[0]]) == 1
    assert d.live == {}


def test_a_failing_loop_phase_does_not_cost_healthy_runs_their_leases(store: Store) -> None:
    # every turn's cancellation check fails; the stage takes 2.5 leases' time to finish
    ids = store.add_sweep([smoke(seed=8)])
    queue = FlakyQueue(store.queue, {"cancel_requested": -1})
    d = make(store, queue, delay_s=5.0, lease_s=2.0)
    runs = step_through_errors(d, store, ids)
    assert queue.raised["cancel_requested"] > 10
    run = runs[ids[0]]
    assert run.status == "succeeded" and run.attempts == 1  # never lost its lease


def test_a_hung_stage_is_cancelled_past_its_bound_and_the_run_retried(store: Store) -> None:
    ids = store.add_sweep([smoke(label="hang", seed=9)], max_attempts=2)
    d = make(store, stage_time_scale=0.0, stage_time_min_s=3.0)
    started = time.monotonic()
    runs = drain(d, store, ids, timeout_s=60)
    run = runs[ids[0]]
    assert run.status == "failed" and run.attempts == 2
    assert (run.error or "").count("ran past its time bound of 3 s") == 2
    assert time.monotonic() - started < 45  # two bounded tries and a backoff, not 600 s of sleep
    pid_file = store.markers / "hang-9.pid"
    wait_for(lambda: pid_file.exists() and pid_file.read_text().strip() != "", 30, "the hung task's pid")
    pid = int(pid_file.read_text())
    wait_for(lambda: not _alive(pid), 30, "the hung task's worker process to be killed")
    assert d.cache.in_flight == {}


def test_the_bound_comes_from_the_budget() -> None:
    from higoc.config import ExperimentConfig
    from workers.stage_cache import stage_time_bound_s

    small = ExperimentConfig.model_validate({"task": "roundabout", "preset": "standard", "algo": "cql"})
    big = ExperimentConfig.model_validate(
        {"task": "roundabout", "preset": "standard", "algo": "cql", "policy": {"steps": 1_000_000}}
    )
    assert stage_time_bound_s("policy", small, 10.0, 600.0) < stage_time_bound_s("policy", big, 10.0, 600.0)
    assert stage_time_bound_s("policy", big, 10.0, 600.0) >= 10 * 1_000_000 * 0.01
    assert stage_time_bound_s("dataset", small, 0.0, 600.0) == 600.0
    # a sac dataset may train its SAC run first: 30,000 env steps and updates, at most 0.1 s each
    sac = ExperimentConfig.model_validate(
        {"task": "roundabout", "preset": "standard", "algo": "cql", "data": {"behaviour": "sac"}}
    )
    assert stage_time_bound_s("dataset", sac, 1.0, 0.0) > stage_time_bound_s("dataset", small, 1.0, 0.0) + 3000


def test_a_crashed_worker_costs_its_run_one_attempt_in_the_store(store: Store) -> None:
    # Ray does not retry behind the store's back: the crash is an attempt, and its error kept
    ids = store.add_sweep([smoke(label="crash-once", seed=5)])
    d = make(store)
    pid_file = store.markers / "crash-5.pid"
    # the file appears before its content: wait for the pid itself
    wait_for(
        lambda: (d.step(), pid_file.exists() and pid_file.read_text().strip() != "")[1],
        60,
        "the policy task to report its pid",
    )
    os.kill(int(pid_file.read_text()), signal.SIGKILL)
    runs = drain(d, store, ids)
    run = runs[ids[0]]
    assert run.status == "succeeded" and run.attempts == 2
    assert "stage policy" in (run.error or "")


def test_a_dispatcher_stopped_past_its_lease_and_continued_finishes_nothing_twice(
    ray_session: Any, store: Store
) -> None:
    ids = store.add_sweep([smoke(horizon=h, seed=s) for h in (1, 3) for s in (0, 1)])
    address = ray_session.gcs_address
    first = start_dispatcher(store, "d1.log", [*FAKE_ARGS, "--lease", "3"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="1.5")
    second = None
    try:
        wait_for(
            lambda: any(r.status == "running" for r in store.runs(ids).values()),
            90,
            "the first dispatcher to hold runs",
        )
        os.kill(first.pid, signal.SIGSTOP)  # a VM paused, a process swapped out
        second = start_dispatcher(
            store, "d2.log", [*FAKE_ARGS, "--lease", "3"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="0.1"
        )
        wait_for(
            lambda: {r.status for r in store.runs(ids).values()} == {"succeeded"},
            120,
            "the second dispatcher to finish every run",
        )
        os.kill(first.pid, signal.SIGCONT)  # it wakes up with stale leases and late results
        time.sleep(8)
    finally:
        os.kill(first.pid, signal.SIGCONT)
        code_first = stop(first)
        if second is not None:
            assert stop(second) == 0, (store.root / "d2.log").read_text()[-3000:]
    assert code_first == 0, (store.root / "d1.log").read_text()[-3000:]
    assert {i: len(r) for i, r in store.results(ids).items()} == {i: 1 for i in ids}
    runs = store.runs(ids)
    assert all(r.status == "succeeded" for r in runs.values())
    assert any(r.attempts >= 2 for r in runs.values())  # taken over while the first slept


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_two_dispatchers_on_one_sweep_run_every_run_once_with_valid_artifacts(store: Store) -> None:
    import json
    import threading
    from pathlib import Path

    ids = store.add_sweep([smoke(horizon=h, seed=s) for h in (1, 3, 5) for s in (0, 1, 2)])
    first, second = make(store, delay_s=0.3), make(store, delay_s=0.3)
    stops = []
    for d in (first, second):
        stop_event = threading.Event()
        thread = threading.Thread(target=d.run, args=(stop_event,), daemon=True)
        thread.start()
        stops.append((stop_event, thread))
    try:
        wait_for(
            lambda: {r.status for r in store.runs(ids).values()} == {"succeeded"},
            120,
            "both dispatchers to finish the sweep",
        )
    finally:
        for stop_event, thread in stops:
            stop_event.set()
            thread.join(30)
    assert {i: len(r) for i, r in store.results(ids).items()} == {i: 1 for i in ids}
    assert first.counts["completed"] > 0 and second.counts["completed"] > 0  # both worked
    assert first.counts["completed"] + second.counts["completed"] == len(ids)
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from service.store import Artifact

    with Session(store.engine()) as s:
        artifacts = list(s.scalars(select(Artifact)))
    assert artifacts
    for a in artifacts:
        assert json.loads(Path(a.path).read_text())  # every recorded artifact is whole
        assert Path(a.path).stat().st_size == a.size_bytes


def test_a_process_killed_mid_write_leaves_no_artifact_under_its_name(store: Store, tmp_path: Any) -> None:
    # higoc.atomic writes a temporary name and renames: a kill -9 half-way leaves no file under
    # the artifact's name, so nothing partial is recorded or reused; the stage is rebuilt
    import subprocess
    import sys
    import textwrap

    from workers.stage_cache import StageCache

    cache = StageCache(store.queue, store.artifacts, FakePipeline(str(store.markers)))
    target = cache.artifact_path("dataset", "k" * 32)
    code = textwrap.dedent(f"""
        import time
        from higoc.atomic import write_atomic
        def slow(fh):
            fh.write(b"x" * 1_000_000)
            fh.flush()
            print("half", flush=True)
            time.sleep(60)
            fh.write(b"y")
        write_atomic({str(target)!r}, slow)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "half"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    assert not target.exists()
    leftovers = list(target.parent.iterdir())
    assert leftovers and all(p.name != target.name for p in leftovers)  # the half-written temp
    assert cache.lookup("dataset", "k" * 32) is None


def test_a_dispatcher_killed_with_its_machine_costs_its_runs_no_attempt(ray_session: Any, store: Store) -> None:
    # a machine stopped mid-study (kill -9, no SIGTERM handler runs): the next dispatcher on the
    # host gives the dead one's runs back at once and uncounted, instead of waiting out a 600 s
    # lease and then charging an attempt (max_attempts 1: a charged attempt would fail them)
    ids = store.add_sweep([smoke(seed=s) for s in (0, 1)], max_attempts=1)
    address = ray_session.gcs_address
    first = start_dispatcher(
        store, "k1.log", [*FAKE_ARGS, "--lease", "600"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="60"
    )
    try:
        wait_for(
            lambda: all(r.status == "running" for r in store.runs(ids).values()),
            90,
            "the first dispatcher to hold both runs",
        )
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait(30)
    assert {r.status for r in store.runs(ids).values()} == {"running"}  # nothing gave them back
    second = start_dispatcher(
        store, "k2.log", [*FAKE_ARGS, "--lease", "600"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="0.1"
    )
    try:
        wait_for(
            lambda: {r.status for r in store.runs(ids).values()} == {"succeeded"},
            90,
            "the second dispatcher to finish them",
        )
    finally:
        assert stop(second) == 0
    assert {r.attempts for r in store.runs(ids).values()} == {1}
    assert "their dispatcher on this host is gone" in (store.root / "k2.log").read_text()


def test_a_stopped_dispatcher_gives_its_runs_back_without_charging_an_attempt(ray_session: Any, store: Store) -> None:
    # a deploy or restart (SIGTERM) must not cost a run an attempt, nor make it wait out a lease
    ids = store.add_sweep([smoke(seed=s) for s in (0, 1)], max_attempts=1)
    address = ray_session.gcs_address
    first = start_dispatcher(
        store, "d1.log", [*FAKE_ARGS, "--lease", "600"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="60"
    )
    try:
        wait_for(
            lambda: all(r.status == "running" for r in store.runs(ids).values()),
            90,
            "the first dispatcher to hold both runs",
        )
    finally:
        code = stop(first)
    assert code == 0, (store.root / "d1.log").read_text()[-3000:]
    runs = store.runs(ids)
    assert {r.status for r in runs.values()} == {"queued"}  # at once, not after a 600 s lease
    assert {r.attempts for r in runs.values()} == {0}
    assert "given back: queued" in (store.root / "d1.log").read_text()
    second = start_dispatcher(
        store, "d2.log", [*FAKE_ARGS, "--lease", "5"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="0.1"
    )
    try:
        wait_for(
            lambda: {r.status for r in store.runs(ids).values()} == {"succeeded"},
            90,
            "the second dispatcher to finish them",
        )
    finally:
        assert stop(second) == 0
    assert {r.attempts for r in store.runs(ids).values()} == {1}  # max_attempts 1 was enough


def test_a_stage_waiting_behind_its_upstream_is_not_hung(store: Store) -> None:
    # every stage takes 1.2 s and is bounded at 3 s: the evaluation, submitted with the rest
    # at the claim, starts 3.6 s later, behind the dataset, goal model and policy. Its bound
    # counts from its start (its task's started marker), so the run succeeds on its first try
    ids = store.add_sweep([smoke(algo="higoc", label="slow", seed=10)], max_attempts=1)
    d = make(store, delay_s=1.2, stage_time_scale=0.0, stage_time_min_s=3.0)
    runs = drain(d, store, ids, timeout_s=90)
    run = runs[ids[0]]
    assert run.status == "succeeded" and run.attempts == 1, run.error
    assert d.cache.in_flight == {}
