"""The durable run queue against a real SQLite file and (when configured) a real PostgreSQL:
leases, compare-and-set completion, retries with backoff, cancellation, artifacts, and
concurrent claimers."""

from __future__ import annotations

import threading
import time
from datetime import timedelta

import pytest
from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session

from service import sweep_records
from service.errors import InvalidTransition, NotFound
from service.queue import Metric, RunQueue, RunResult, retry_delay
from service.store import MetricRow, Result, Run, utcnow

from .conftest import add_runs

RESULT = RunResult(
    normalized_score=71.5,
    mean_return=80.0,
    collision_rate=0.1,
    success_rate=0.0,
    episodes=2,
    returns=[79.0, 81.0],
    extra={"env_steps": 220},
)


def _run(engine: Engine, run_id: int) -> Run:
    with Session(engine) as s:
        run = s.get(Run, run_id)
        assert run is not None
        return run


def test_claim_sets_lease_and_attempts(engine: Engine, queue: RunQueue) -> None:
    ids = add_runs(engine, 3)
    got = queue.claim("w1", lease_seconds=60, limit=2)
    assert [c.id for c in got] == ids[:2]  # oldest first
    c = got[0]
    assert c.attempts == 1 and c.max_attempts == 3 and c.lease_owner == "w1"
    assert c.config["seed"] == 0 and c.config["task"] == "roundabout"
    assert c.lease_expires_at > utcnow() + timedelta(seconds=50)
    run = _run(engine, c.id)
    assert run.status == "running" and run.lease_owner == "w1" and run.attempts == 1
    # held runs are not claimable by anyone else while the lease lives
    assert [r.id for r in queue.claim("w2", 60, limit=5)] == [ids[2]]
    assert queue.claim("w3", 60) == []


def test_renew_and_complete_cas(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1)
    (c,) = queue.claim("w1", 60)
    assert queue.renew(rid, "w1", 120)
    assert not queue.renew(rid, "other", 120)
    assert queue.add_metrics(rid, "w1", [Metric(10, "critic/td_loss", 1.5), Metric(20, "critic/td_loss", 1.0)])
    assert not queue.add_metrics(rid, "other", [Metric(30, "critic/td_loss", 0.5)])
    assert not queue.complete(rid, "other", RESULT)
    assert queue.complete(rid, "w1", RESULT, [Metric(30, "eval/normalized_score", 71.5)])
    # a second completion (even by the owner) is dropped: status is no longer running
    assert not queue.complete(rid, "w1", RESULT)
    assert not queue.renew(rid, "w1", 60)
    run = _run(engine, rid)
    assert run.status == "succeeded" and run.finished_at is not None
    with Session(engine) as s:
        assert s.scalar(select(func.count()).select_from(Result).where(Result.run_id == rid)) == 1
        res = s.scalars(select(Result).where(Result.run_id == rid)).one()
        assert res.normalized_score == 71.5 and res.returns == [79.0, 81.0]
        assert res.extra == {"env_steps": 220}
        names = sorted(s.scalars(select(MetricRow.name).where(MetricRow.run_id == rid)))
        assert names == ["critic/td_loss", "critic/td_loss", "eval/normalized_score"]


def test_expired_lease_reclaimed_and_stale_completion_dropped(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1)
    (first,) = queue.claim("stale", lease_seconds=0.05)
    time.sleep(0.15)
    assert queue.reclaim_expired() == 1
    assert _run(engine, rid).status == "queued"
    (second,) = queue.claim("fresh", lease_seconds=60)
    assert second.id == rid and second.attempts == 2
    # the stale worker wakes up: its renew, metrics, failure and completion are all refused
    assert not queue.renew(rid, "stale", 60)
    assert not queue.add_metrics(rid, "stale", [Metric(1, "critic/td_loss", 9.9)])
    assert queue.fail(rid, "stale", "boom") is None
    assert not queue.complete(rid, "stale", RESULT)
    assert queue.complete(rid, "fresh", RESULT)
    with Session(engine) as s:
        assert s.scalar(select(func.count()).select_from(MetricRow)) == 0
        assert s.scalar(select(Result.normalized_score).where(Result.run_id == rid)) == 71.5
    assert _run(engine, rid).lease_owner == "fresh"


def test_claim_takes_over_expired_lease_without_reclaim(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1)
    queue.claim("a", lease_seconds=0.05)
    time.sleep(0.15)
    (c,) = queue.claim("b", lease_seconds=60)
    assert c.id == rid and c.lease_owner == "b" and c.attempts == 2
    assert not queue.complete(rid, "a", RESULT)


def test_fail_backs_off_then_fails_with_error_kept(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1, max_attempts=2)
    queue.claim("w", 60)
    before = utcnow()
    assert queue.fail(rid, "w", "first error", retry_delay_s=30.0) == "queued"
    run = _run(engine, rid)
    assert run.error == "first error" and run.lease_owner is None
    # backoff 30 s * 2**(1-1): not claimable yet
    assert run.run_after >= before + timedelta(seconds=29)
    assert queue.claim("w", 60) == []
    with Session(engine) as s, s.begin():
        s.execute(update(Run).where(Run.id == rid).values(run_after=utcnow()))
    (again,) = queue.claim("w", 60)
    assert again.attempts == 2
    assert queue.fail(rid, "w", "Diverged: at step 17") == "failed"
    run = _run(engine, rid)
    # the errors of both attempts are kept, newest last
    assert run.status == "failed" and run.error == "first error\n\n[attempt 2] Diverged: at step 17"
    assert queue.claim("w", 60) == []
    assert retry_delay(5.0, 1) == 5.0 and retry_delay(5.0, 3) == 20.0
    assert retry_delay(5.0, 30) == 3600.0


def test_non_retryable_failure_ends_the_run_at_once(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1, max_attempts=3)
    queue.claim("w", 60)
    assert queue.fail(rid, "w", "diverged at step 5", retryable=False) == "failed"
    run = _run(engine, rid)
    assert run.status == "failed" and run.attempts == 1 and run.error == "diverged at step 5"
    assert queue.claim("w", 60) == []


def test_expired_lease_on_last_attempt_fails(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1, max_attempts=1)
    queue.claim("lost", lease_seconds=0.05)
    time.sleep(0.15)
    assert queue.claim("b", 60) == []
    run = _run(engine, rid)
    assert run.status == "failed" and "lease expired" in (run.error or "")


def test_cancel_transitions(engine: Engine, queue: RunQueue) -> None:
    queued, running, done = add_runs(engine, 3)
    assert queue.request_cancel(queued) == "cancelled"
    assert _run(engine, queued).status == "cancelled"
    claimed = queue.claim("w", 60, limit=2)
    assert [c.id for c in claimed] == [running, done]  # the cancelled run is not claimed
    assert queue.complete(done, "w", RESULT)
    assert queue.request_cancel(running) == "running"
    assert queue.cancel_requested("w") == [running]
    assert queue.cancel_requested("someone-else") == []
    assert not queue.mark_cancelled(running, "someone-else")
    assert queue.mark_cancelled(running, "w")
    assert _run(engine, running).status == "cancelled"
    for rid in (queued, running, done):
        with pytest.raises(InvalidTransition):
            queue.request_cancel(rid)
    with pytest.raises(NotFound):
        queue.request_cancel(10**9)


def test_requeue_sweep_spares_succeeded(engine: Engine, queue: RunQueue) -> None:
    ok, bad, cancelled, waiting = add_runs(engine, 4, max_attempts=1)
    queue.claim("w", 60, limit=2)
    queue.complete(ok, "w", RESULT)
    assert queue.fail(bad, "w", "boom") == "failed"
    queue.request_cancel(cancelled)
    sweep_id = _run(engine, ok).sweep_id
    assert sweep_id is not None
    assert sweep_records.requeue_sweep(engine, sweep_id) == [bad, cancelled]
    assert [_run(engine, r).status for r in (ok, bad, cancelled, waiting)] == [
        "succeeded",
        "queued",
        "queued",
        "queued",
    ]
    assert _run(engine, bad).attempts == 0
    assert queue.counts()["succeeded"] == 1


def test_cancel_sweep_stops_what_has_not_finished(engine: Engine, queue: RunQueue) -> None:
    done, running, waiting, other = add_runs(engine, 3) + add_runs(engine, 1, name="other")
    sweep_id = _run(engine, done).sweep_id
    assert sweep_id is not None
    queue.claim("w", 60, limit=2, sweep_id=sweep_id)
    assert queue.complete(done, "w", RESULT)
    assert sweep_records.cancel_sweep(engine, sweep_id) == ([waiting], [running])
    assert [_run(engine, r).status for r in (done, running, waiting, other)] == [
        "succeeded",
        "running",
        "cancelled",
        "queued",
    ]  # another sweep's run is untouched
    assert _run(engine, running).cancel_requested and not _run(engine, done).cancel_requested
    assert queue.cancel_requested("w") == [running]
    assert sweep_records.cancel_sweep(engine, sweep_id) == ([], [running])  # nothing new to cancel
    assert queue.mark_cancelled(running, "w")
    assert sweep_records.cancel_sweep(engine, sweep_id) == ([], [])
    assert sweep_records.cancel_sweep(engine, 10**9) == ([], [])


def test_artifacts_upsert_and_use(engine: Engine, queue: RunQueue) -> None:
    r1, r2 = add_runs(engine, 2)
    assert queue.find_artifact("dataset", "abc") is None
    a = queue.record_artifact("dataset", "abc", "/var/a/ds1.npz", 100, r1)
    assert a.kind == "dataset" and a.built_by_run_id == r1 and a.size_bytes == 100
    b = queue.record_artifact("dataset", "abc", "/var/a/ds2.npz", 200, r2)
    assert b.id == a.id and b.path == "/var/a/ds2.npz" and b.size_bytes == 200
    assert b.built_by_run_id == r2 and b.created_at >= a.created_at
    found = queue.find_artifact("dataset", "abc")
    assert found is not None and found.path == "/var/a/ds2.npz"
    queue.mark_artifact_used("dataset", "abc", r1)
    queue.mark_artifact_used("dataset", "abc", r1)  # idempotent
    queue.mark_artifact_used("dataset", "abc", r2)
    from service.artifact_records import list_artifacts

    items, total = list_artifacts(engine, "dataset", 10, 0)
    assert total == 1 and items[0]["used_by"] == [r1, r2]
    with pytest.raises(NotFound):
        queue.mark_artifact_used("policy", "nope", r1)


def test_concurrent_claimers_claim_each_run_once(engine: Engine, db_url: str) -> None:
    """8 threads, each with its own engine (own connection pool), drain 500 runs."""
    from service.store import make_engine

    ids = add_runs(engine, 500)
    claims: dict[str, list[int]] = {}
    errors: list[BaseException] = []
    start = threading.Barrier(8)

    def claimer(name: str) -> None:
        eng = make_engine(db_url)
        q = RunQueue(eng)
        got: list[int] = []
        try:
            start.wait()
            while True:
                batch = q.claim(name, lease_seconds=600, limit=3)
                if not batch:
                    break
                got.extend(c.id for c in batch)
        except BaseException as exc:  # reported below; a thread cannot fail the test itself
            errors.append(exc)
        finally:
            claims[name] = got
            eng.dispose()

    threads = [threading.Thread(target=claimer, args=(f"w{i}",)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    everything = [rid for got in claims.values() for rid in got]
    assert sorted(everything) == sorted(ids)  # all claimed, none twice
    assert sum(1 for got in claims.values() if got) >= 2  # they really ran side by side
    with Session(engine) as s:
        rows = s.execute(select(Run.id, Run.lease_owner, Run.attempts, Run.status)).all()
    owner_of = {rid: name for name, got in claims.items() for rid in got}
    assert all(r.status == "running" and r.attempts == 1 and r.lease_owner == owner_of[r.id] for r in rows)


def test_non_finite_values_never_reach_the_store(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1)
    queue.claim("w", 60)
    assert queue.add_metrics(rid, "w", [Metric(1, "critic/td_loss", float("nan")), Metric(2, "critic/td_loss", 0.5)])
    bad = RunResult(float("nan"), 1.0, 0.0, 0.0, 1, [1.0])
    with pytest.raises(ValueError, match="normalized_score must be finite"):
        queue.complete(rid, "w", bad)
    with pytest.raises(ValueError, match="returns/extra"):
        queue.complete(rid, "w", RunResult(1.0, 1.0, 0.0, 0.0, 1, [float("inf")]))
    assert _run(engine, rid).status == "running"  # nothing written; it can still finish
    assert queue.complete(rid, "w", RESULT)
    with Session(engine) as s:
        assert list(s.scalars(select(MetricRow.value))) == [0.5]


def _expire(engine: Engine, run_id: int) -> None:
    with Session(engine) as s, s.begin():
        s.execute(update(Run).where(Run.id == run_id).values(lease_expires_at=utcnow() - timedelta(seconds=5)))


def test_a_result_of_an_earlier_attempt_is_dropped(engine: Engine, queue: RunQueue) -> None:
    # the same owner claims the run again after its lease ran out (a paused dispatcher that
    # came back): what it sends for the first attempt must not land on the second
    (rid,) = add_runs(engine, 1)
    (first,) = queue.claim("w1", 60)
    _expire(engine, rid)
    (second,) = queue.claim("w1", 60)
    assert (first.attempts, second.attempts) == (1, 2)
    assert not queue.renew(rid, "w1", 60, attempt=first.attempts)
    assert not queue.complete(rid, "w1", RESULT, attempt=first.attempts)
    assert queue.fail(rid, "w1", "late failure", attempt=first.attempts) is None
    assert _run(engine, rid).status == "running"
    assert queue.complete(rid, "w1", RESULT, attempt=second.attempts)
    with Session(engine) as s:
        assert s.scalar(select(func.count()).select_from(Result).where(Result.run_id == rid)) == 1


def test_every_attempts_error_is_kept(engine: Engine, queue: RunQueue) -> None:
    (rid,) = add_runs(engine, 1, max_attempts=3)
    for i in range(3):
        (c,) = queue.claim("w1", 60)
        assert c.attempts == i + 1
        queue.fail(rid, "w1", f"error of try {i + 1}", retry_delay_s=0.0, attempt=c.attempts)
    run = _run(engine, rid)
    assert run.status == "failed"
    error = run.error or ""
    assert error.startswith("error of try 1")
    assert "[attempt 2] error of try 2" in error and error.endswith("[attempt 3] error of try 3")


def test_leases_follow_the_database_clock_not_the_claimers(db_url: str, engine: Engine, queue: RunQueue) -> None:
    # a dispatcher on a host whose clock runs 10 minutes ahead must neither reclaim nor claim
    # a run whose lease, by the database's clock, is good for another minute
    import json
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    (rid,) = add_runs(engine, 1)
    queue.claim("w1", 60)
    code = textwrap.dedent(f"""
        import json
        from datetime import timedelta
        import service.queue as q, service.store as st
        real = st.utcnow
        q.utcnow = st.utcnow = lambda: real() + timedelta(minutes=10)
        queue = q.RunQueue(st.make_engine({db_url!r}))
        print(json.dumps([queue.reclaim_expired(), [c.id for c in queue.claim("skewed", 60, limit=5)]]))
    """)
    repo = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=repo, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [0, []]
    run = _run(engine, rid)
    assert run.status == "running" and run.lease_owner == "w1" and run.attempts == 1
    assert queue.renew(rid, "w1", 60)


def test_release_orphans_gives_back_only_the_runs_of_dead_local_dispatchers(engine: Engine, queue: RunQueue) -> None:
    import os
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a real pid that no longer runs
    mine, gone, remote, odd, cancelled = add_runs(engine, 5)
    queue.claim(f"box:{os.getpid()}:a1", 600, limit=1)  # alive: this process
    queue.claim(f"box:{dead.pid}:b2", 600, limit=1)
    queue.claim(f"other-box:{dead.pid}:c3", 600, limit=1)  # another host: its lease decides
    queue.claim("box:not-a-pid", 600, limit=1)
    queue.claim(f"box:{dead.pid}:e5", 600, limit=1)
    queue.request_cancel(cancelled)

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    assert queue.release_orphans("box", alive) == [gone, cancelled]
    runs = {i: _run(engine, i) for i in (mine, gone, remote, odd, cancelled)}
    assert runs[gone].status == "queued" and runs[gone].attempts == 0 and runs[gone].lease_owner is None
    assert runs[cancelled].status == "cancelled"
    assert {runs[i].status for i in (mine, remote, odd)} == {"running"}
    assert [c.id for c in queue.claim("w2", 60, limit=5)] == [gone]  # at once, no lease to wait out
    assert queue.release_orphans("box", alive) == []


def test_release_gives_a_run_back_unfinished(engine: Engine, queue: RunQueue) -> None:
    a, b = add_runs(engine, 2)
    claimed = {c.id: c for c in queue.claim("w1", 600, limit=2)}
    assert queue.release(a, "other") is None  # not its lease: nothing written
    assert queue.release(a, "w1", attempt=claimed[a].attempts + 1) is None  # not this attempt
    assert queue.release(a, "w1", attempt=claimed[a].attempts) == "queued"
    run = _run(engine, a)
    assert run.status == "queued" and run.attempts == 0 and run.lease_owner is None
    queue.request_cancel(b)
    assert queue.release(b, "w1") == "cancelled"
    assert [c.id for c in queue.claim("w2", 60, limit=5)] == [a]  # at once, no lease to wait out
