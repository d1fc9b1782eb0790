"""Soak of the queue, the dispatcher and the API: bounded in count and time, loopback only.

    .venv/bin/python -m bench.soak [--small] [--parts claimers,kills,requests]
                                   [--postgres URL] [--runs 500] [--claimers 8]
                                   [--kills 20] [--requests 1000]

- claimers: `--claimers` processes claim and complete `--runs` runs of one sweep as fast as
  they can, on a SQLite file and (with --postgres, or HIGOC_TEST_POSTGRES_URL) on a fresh
  PostgreSQL schema. Every run must be claimed exactly once and end with one result.
- kills: `--kills` trials; each starts a dispatcher subprocess on a 6-run sweep of fast
  stand-in stages (tests/workers/worker_fakes.py) over one local Ray, kill -9s its process
  group at a random moment (0-4 s after its first claim), then lets a second dispatcher
  finish. Counted: runs lost (not succeeded)
  and results duplicated (a run with more than one result). Both must be 0.
- requests: schemathesis-generated requests from the service's own OpenAPI spec against the
  real uvicorn (as tests/service/test_schemathesis.py, with more examples), plus the hostile
  bodies of issue 14 (nesting 300 deep, lone surrogates, 64-bit integers) and of issue 23
  (booleans for numbers, duplicate keys, control characters and formula prefixes in labels,
  foreign Host headers, comparisons at the largest reps, every table and export format of a
  sweep with hostile labels, markup in labels, the /docs page and its assets) and the heaviest
  reads: /compare and /iqm at the most reps the work cap allows on a 5,000-run sweep (2 labels
  x 2,500 seeds, every run finished), one after another. And issue 35's: the run media routes
  over real links under the artifact root (a linked media folder, a file swapped with a link
  by a thread while read 300 times, a final-newline name, files vanishing while the listing is
  read 150 times, a FIFO, a 256 MiB sparse file streamed and ranged), malformed Host headers,
  and 4 slow-header and 8 slow-body connections, which must be cut within the API's request
  bound (2 s here). 5xx and answers carrying the outside file's bytes must be 0. The API runs in this
  process (a uvicorn thread), whose resident memory is sampled every 5 ms: its peak during the
  hostile set and during the heaviest reads is reported beside the figure before them.

The last line printed is one JSON object with the counts and times of each part.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
WORKERS_TESTS = ROOT / "tests" / "workers"


# -- claimers ------------------------------------------------------------------------------


def _claimer(url: str, owner: str, out: Any, start: Any) -> None:
    from service.queue import RunQueue, RunResult
    from service.store import make_engine

    queue = RunQueue(make_engine(url))
    result = RunResult(1.0, 1.0, 0.0, 0.0, 1, [1.0])
    claimed: list[int] = []
    errors = 0
    start.wait()
    idle = 0
    while idle < 20:
        try:
            got = queue.claim(owner, 300, limit=random.randint(1, 4))
        except Exception:  # noqa: BLE001 - a locked database counts, then we go on
            errors += 1
            time.sleep(0.01)
            continue
        if not got:
            idle += 1
            time.sleep(0.02)
            continue
        idle = 0
        for c in got:
            claimed.append(c.id)
            for _ in range(50):
                try:
                    assert queue.complete(c.id, owner, result, attempt=c.attempts)
                    break
                except AssertionError:
                    raise
                except Exception:  # noqa: BLE001
                    errors += 1
                    time.sleep(0.01)
    out.put((owner, claimed, errors))


def _fresh_pg(base: str) -> tuple[str, Any]:
    from sqlalchemy import create_engine, text

    schema = f"soak_{uuid.uuid4().hex[:10]}"
    admin = create_engine(base)
    with admin.begin() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    sep = "&" if "?" in base else "?"

    def drop() -> None:
        with admin.begin() as conn:
            conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
        admin.dispose()

    return f"{base}{sep}options=-csearch_path%3D{schema}", drop


def _add_runs(url: str, n: int) -> list[int]:
    from service.store import make_engine
    from service.sweep_records import create_sweep
    from service.sweeps import expand

    engine = make_engine(url)
    cells = expand({"task": "roundabout", "preset": "smoke"}, {"seed": list(range(n))}, n)
    _, ids, _ = create_sweep(engine, "soak", {"n": n, "uid": uuid.uuid4().hex}, cells, None, 3)
    engine.dispose()
    return list(ids)


def _count_results(engine: Any, ids: list[int]) -> tuple[Counter[int], Counter[str]]:
    """Results per run and runs per status, over one engine the caller keeps open."""
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from service.store import Result, Run

    with Session(engine) as s:
        per_run = Counter(s.scalars(select(Result.run_id).where(Result.run_id.in_(ids))))
        statuses = Counter(s.scalars(select(Run.status).where(Run.id.in_(ids))))
    return per_run, statuses


def soak_claimers(url: str, runs: int, claimers: int) -> dict[str, Any]:
    from service.store import make_engine, upgrade

    upgrade(url)
    ids = _add_runs(url, runs)
    ctx = mp.get_context("spawn")
    out, start = ctx.Queue(), ctx.Event()
    procs = [
        ctx.Process(target=_claimer, args=(url, f"soak-{i}-{uuid.uuid4().hex[:6]}", out, start))
        for i in range(claimers)
    ]
    for p in procs:
        p.start()
    time.sleep(2.0)  # every process imported and connected before the race starts
    t0 = time.monotonic()
    start.set()
    got = [out.get(timeout=600) for _ in procs]
    wall = time.monotonic() - t0
    for p in procs:
        p.join(60)
    claims = Counter(i for _, claimed, _ in got for i in claimed)
    engine = make_engine(url)
    per_run, statuses = _count_results(engine, ids)
    engine.dispose()
    return {
        "runs": runs,
        "claimers": claimers,
        "wall_s": round(wall, 2),
        "claimed_twice": sum(1 for i in ids if claims[i] > 1),
        "never_claimed": sum(1 for i in ids if claims[i] == 0),
        "results_per_run_max": max(per_run.values(), default=0),
        "succeeded": statuses.get("succeeded", 0),
        "db_errors_retried": sum(e for _, _, e in got),
        "per_claimer": sorted(len(c) for _, c, _ in got),
    }


# -- kill -9 of the dispatcher -------------------------------------------------------------


def _dispatcher(url: str, root: Path, log: str, ray_address: str, delay: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    env.update(
        HIGOC_DATABASE_URL=url,
        HIGOC_ARTIFACTS=str(root / "artifacts"),
        HIGOC_FAKE_MARKERS=str(root / "markers"),
        HIGOC_FAKE_DELAY=delay,
        PYTHONPATH=os.pathsep.join([str(WORKERS_TESTS), str(ROOT)]),
        PYTHONUNBUFFERED="1",
        RAY_ADDRESS=ray_address,
        RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
    )
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "workers.cli",
            "dispatcher",
            "--pipeline",
            "worker_fakes:fake_pipeline",
            "--retry-base",
            "0.2",
            "--lease",
            "3",
        ],
        cwd=str(root),
        env=env,
        stdout=open(root / log, "wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def soak_kills(trials: int, seed: int = 0) -> dict[str, Any]:
    from service.store import upgrade
    from workers import ray_runtime

    rng = random.Random(seed)
    base = Path(tempfile.mkdtemp(prefix="hgsoak-", dir="/tmp"))
    conn = ray_runtime.connect(num_cpus=2, temp_dir=base / "ray")
    lost = duplicated = runs_total = 0
    kill_at: list[float] = []
    held_at_kill: list[int] = []
    done_at_kill: list[int] = []
    t_all = time.monotonic()
    try:
        for trial in range(trials):
            root = base / f"t{trial}"
            root.mkdir()
            url = f"sqlite:///{root / 'higoc.db'}"
            upgrade(url)
            from service.store import make_engine
            from service.sweep_records import create_sweep
            from service.sweeps import expand

            engine = make_engine(url)
            cells = [
                c
                for h in (1, 3, 5)
                for s in (0, 1)
                for c in expand({"task": "roundabout", "preset": "smoke", "horizon": h, "seed": s + 10 * trial}, {}, 1)
            ]
            _, ids, _ = create_sweep(engine, f"kill-{trial}", {"trial": trial}, cells, None, 5)
            ids = list(ids)
            first = _dispatcher(url, root, "d1.log", conn.gcs_address, "0.5")
            # a random moment of the sweep: after the first claim, before or after results
            deadline = time.monotonic() + 120
            while _count_results(engine, ids)[1].get("running", 0) == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
            at = rng.uniform(0.0, 4.0)
            time.sleep(at)
            _, statuses = _count_results(engine, ids)
            os.killpg(first.pid, signal.SIGKILL)
            first.wait(30)
            kill_at.append(round(at, 2))
            held_at_kill.append(statuses.get("running", 0))
            done_at_kill.append(statuses.get("succeeded", 0))
            second = _dispatcher(url, root, "d2.log", conn.gcs_address, "0.1")
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                _, statuses = _count_results(engine, ids)
                if statuses.get("succeeded", 0) == len(ids):
                    break
                time.sleep(0.5)
            second.send_signal(signal.SIGTERM)
            try:
                second.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(second.pid, signal.SIGKILL)
            per_run, statuses = _count_results(engine, ids)
            runs_total += len(ids)
            lost += len(ids) - statuses.get("succeeded", 0)
            duplicated += sum(1 for i in ids if per_run[i] > 1)
            engine.dispose()
    finally:
        ray_runtime.shutdown()
    return {
        "trials": trials,
        "runs": runs_total,
        "runs_lost": lost,
        "results_duplicated": duplicated,
        "kill_after_first_claim_s": kill_at,
        "runs_running_at_kill": held_at_kill,
        "runs_succeeded_at_kill": done_at_kill,
        "wall_s": round(time.monotonic() - t_all, 1),
    }


# -- generated and hostile requests --------------------------------------------------------


def soak_requests(requests: int, small: bool = False) -> dict[str, Any]:
    from bench.service_bench import serve
    from service.settings import Settings

    token = "soak-token"
    tmp = Path(tempfile.mkdtemp(prefix="hgreq-"))
    settings = Settings(
        database_url=f"sqlite:///{tmp / 'higoc.db'}",
        artifacts=tmp / "artifacts",
        api_token=token,
        request_timeout_s=SLOW_BOUND_S,  # the slow clients below are cut within seconds, not the default 10
    )
    server, thread, base = serve(settings)
    statuses: Counter[int] = Counter()
    failures: list[str] = []
    t0 = time.monotonic()
    try:
        generated = _schemathesis_requests(base, token, requests, statuses, failures)
        big = _big_finished_sweep(settings.database_url, seeds=2500)  # 5,000 runs: the default max_runs
        with RssPeak() as during_hostile:
            hostile = _hostile_requests(base, token, statuses, failures)
            media = _media_requests(base, settings, tmp, statuses, failures, *((100, 50) if small else (300, 150)))
            slow = _slow_clients(base)
        with RssPeak() as during_heaviest:
            heaviest = _heaviest_reads(base, big, statuses, failures)
    finally:
        server.should_exit = True
        thread.join(10)
    return {
        "generated": generated,
        "hostile": hostile,
        "media": media,
        "slow_clients": slow,
        "heaviest_reads": {"runs": 2 * 2500, **heaviest},
        "api_rss_mib": {
            "before_hostile": during_hostile.start_mib,
            "peak_hostile": during_hostile.peak_mib,
            "peak_heaviest_reads": during_heaviest.peak_mib,
        },
        "status_5xx": sum(n for code, n in statuses.items() if code >= 500),
        "statuses": {str(k): v for k, v in sorted(statuses.items())},
        "first_5xx": failures[:3],
        "wall_s": round(time.monotonic() - t0, 1),
    }


class RssPeak:
    """The peak resident memory of this process (MiB) while the block runs, sampled every
    5 ms by a thread; ``start_mib`` is the figure as the block began."""

    def __init__(self, every_s: float = 0.005) -> None:
        import psutil

        self.proc = psutil.Process()
        self.every_s = every_s
        self.stop = threading.Event()
        self.start_mib = self.peak_mib = 0.0

    def _sample(self) -> None:
        while not self.stop.wait(self.every_s):
            self.peak_mib = max(self.peak_mib, self.proc.memory_info().rss / 2**20)

    def __enter__(self) -> RssPeak:
        self.start_mib = self.peak_mib = self.proc.memory_info().rss / 2**20
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
        self.peak_mib = round(max(self.peak_mib, self.proc.memory_info().rss / 2**20), 1)
        self.start_mib = round(self.start_mib, 1)


def _big_finished_sweep(url: str, seeds: int) -> int:
    """A sweep of 2 labels (A, B) x ``seeds`` seeds, every run finished through the queue as a
    dispatcher would (scores drawn from a fixed generator); its id."""
    import numpy as np

    from service.queue import RunQueue, RunResult
    from service.store import make_engine
    from service.sweep_records import create_sweep
    from service.sweeps import expand

    engine = make_engine(url)
    try:
        cells = expand(
            {"task": "roundabout", "preset": "smoke"}, {"label": ["A", "B"], "seed": list(range(seeds))}, 2 * seeds
        )
        sweep_id, _, _ = create_sweep(engine, "heaviest", {"name": "heaviest", "n": 2 * seeds}, cells, None)
        queue = RunQueue(engine)
        rng = np.random.default_rng(0)
        owner = f"soak-{uuid.uuid4().hex}"
        while claimed := queue.claim(owner, 600, limit=500, sweep_id=sweep_id):
            for c in claimed:
                score = float(rng.normal(50 + 5 * (c.config["label"] == "B"), 10))
                queue.complete(c.id, owner, RunResult(score, score / 2, 0.0, 0.0, 1, [score / 2]))
    finally:
        engine.dispose()
    return int(sweep_id)


def _heaviest_reads(base: str, sweep: int, statuses: Counter[int], failures: list[str]) -> dict[str, Any]:
    """/compare and /iqm on ``sweep`` at 100,000 reps (the cap's 422 names the most it allows),
    then at that most, one after another; the wall time of each."""
    import httpx

    out: dict[str, Any] = {}
    with httpx.Client(base_url=base, timeout=120) as c:
        for name, path in (
            ("compare", f"/api/v1/sweeps/{sweep}/compare?a=A&b=B"),
            ("iqm", f"/api/v1/sweeps/{sweep}/iqm"),
        ):
            r = c.get(f"{path}&reps=100000" if "?" in path else f"{path}?reps=100000")
            statuses[r.status_code] += 1
            reps = r.json()["detail"][0]["max_reps"] if r.status_code == 422 else 100_000
            t = time.monotonic()
            r = c.get(f"{path}&reps={reps}" if "?" in path else f"{path}?reps={reps}")
            statuses[r.status_code] += 1
            if r.status_code >= 500:
                failures.append(f"GET {path} reps={reps} -> {r.status_code}")
            out[name] = {"reps": reps, "status": r.status_code, "wall_s": round(time.monotonic() - t, 2)}
    return out


def _schemathesis_requests(base: str, token: str, requests: int, statuses: Counter[int], failures: list[str]) -> int:
    import schemathesis
    from hypothesis import HealthCheck, given, settings

    from service.app import create_app
    from service.settings import Settings

    schema = schemathesis.openapi.from_dict(
        create_app(Settings(database_url="sqlite:///:memory:", api_token=token)).openapi()
    )
    operations = [op.ok() for op in schema.get_all_operations()]
    per_op = max(1, -(-requests * 13 // (10 * len(operations))))  # some operations give fewer
    sent = 0
    for op in operations:

        @given(case=op.as_strategy())
        @settings(
            max_examples=per_op, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck)
        )
        def call(case: Any) -> None:
            nonlocal sent
            response = case.call(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30)
            sent += 1
            statuses[response.status_code] += 1
            if response.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path} -> {response.status_code}")

        call()
    return sent


def _hostile_requests(base: str, token: str, statuses: Counter[int], failures: list[str]) -> int:
    import httpx

    def nest(depth: int) -> str:  # written out: json.dumps itself recurses too deep
        return '{"a": ' * depth + "1" + "}" * depth

    bodies: list[bytes] = []
    for depth in (17, 64, 260, 300, 1000, 10_000):
        bodies.append(
            f'{{"name": "deep", "base": {{"task": "roundabout", "x": {nest(depth)}}}, '
            f'"grid": {{"seed": [0]}}}}'.encode()
        )
        bodies.append(
            f'{{"name": "deep", "base": {{"task": "roundabout"}}, '
            f'"grid": {{"seed": [0], "label": [{nest(depth)}]}}}}'.encode()
        )
    for text in ('"\\ud800"', '"a\\udfffb"', '"\\u0000"'):
        bodies.append(f'{{"name": {text}, "base": {{"task": "roundabout"}}, "grid": {{"seed": [0]}}}}'.encode())
        bodies.append(
            f'{{"name": "s", "base": {{"task": "roundabout", "label": {text}}}, "grid": {{"seed": [0]}}}}'.encode()
        )
    for big in (2**31, 2**53 - 1, 2**63, 2**64 + 1, -(2**63) - 1, 10**400):
        bodies.append(
            f'{{"name": "big", "base": {{"task": "roundabout"}}, "grid": {{"policy.steps": [{big}]}}}}'.encode()
        )
        bodies.append(f'{{"name": "big", "base": {{"task": "roundabout", "seed": {big}}}, "grid": {{}}}}'.encode())
    # issue 23: booleans are not numbers, a key appears once, labels are plain text
    for base_fields in ('"seed": true', '"policy": {"steps": true}', '"seed": 0, "seed": 1', '"label": "a\\rb"'):
        bodies.append(f'{{"name": "t", "base": {{"task": "roundabout", {base_fields}}}, "grid": {{}}}}'.encode())
    bodies.append(b'{"name": "t", "name": "u", "base": {"task": "roundabout"}, "grid": {}}')
    labels = [
        "=1+2",
        "+SUM(A1)",
        "-3.5",
        "@cmd",
        '\\ & % $ # _ { } ~ ^ | " ,',
        "<b>bold</b> %{y}",
        '<a href="https://evil.example/">evil</a>',
    ]
    sent = 0
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    with httpx.Client(base_url=base, timeout=60) as c:
        hostile_labels = c.post(
            "/api/v1/sweeps",
            json={"name": "labels", "base": {"task": "roundabout", "preset": "smoke"}, "grid": {"label": labels}},
            headers=headers,
        )
        sent += 1
        statuses[hostile_labels.status_code] += 1
        sweep = hostile_labels.json().get("id", 1) if hostile_labels.status_code == 201 else 1
        for body in bodies:
            r = c.post("/api/v1/sweeps", content=body, headers=headers)
            sent += 1
            statuses[r.status_code] += 1
            if r.status_code >= 500:
                failures.append(f"POST /sweeps {body[:80]!r} -> {r.status_code}")
        for big in (2**31, 2**63, 10**30):
            for path in (
                f"/api/v1/runs/{big}",
                f"/api/v1/sweeps/{big}",
                f"/api/v1/runs?sweep_id={big}",
                f"/api/v1/runs?offset={big}",
            ):
                r = c.get(path, headers=headers)
                sent += 1
                statuses[r.status_code] += 1
                if r.status_code >= 500:
                    failures.append(f"GET {path} -> {r.status_code}")
        gets: list[tuple[str, dict[str, str]]] = [
            (f"/api/v1/sweeps/{sweep}/table?rows=label&cols=seed&format={fmt}", {})
            for fmt in ("csv", "markdown", "latex")
        ]
        gets += [(f"/api/v1/sweeps/{sweep}/export", {}), (f"/api/v1/sweeps/{sweep}/export?format=json", {})]
        gets += [
            (f"/api/v1/sweeps/{sweep}/compare?a=%3D1%2B2&b=-3.5&reps=100000", {}),
            (f"/api/v1/sweeps/{sweep}/iqm?reps=100000", {}),
        ]
        # the dashboard's sweep page (its charts get the markup labels) and the docs page's own assets
        gets += [(f"/ui/sweeps/{sweep}", {}), ("/docs", {}), ("/openapi.json", {}), ("/redoc", {})]
        gets += [(f"/docs/static/{name}", {}) for name in ("swagger-ui-bundle.js", "swagger-ui.css", "favicon.png")]
        gets += [("/docs/static/..%2fapp.py", {}), ("/docs/static/index.html", {})]
        for host in ("attacker.example", "attacker.example:8000", "127.0.0.1.attacker.example", ""):
            gets += [("/api/v1/sweeps", {"Host": host}), ("/api/v1/sweeps/", {"Host": host}), ("/docs", {"Host": host})]
        for path, extra in gets:
            r = c.get(path, headers={**headers, **extra})
            sent += 1
            statuses[r.status_code] += 1
            if r.status_code >= 500:
                failures.append(f"GET {path} {extra} -> {r.status_code}")
    return sent


SLOW_BOUND_S = 2.0  # HIGOC_REQUEST_TIMEOUT_S of the soak's API


def _media_requests(
    base: str,
    settings: Any,
    tmp: Path,
    statuses: Counter[int],
    failures: list[str],
    race_reads: int = 300,
    list_reads: int = 150,
) -> dict[str, Any]:
    """Issue 35's media cases against the run media routes, over real files and links under the
    soak API's artifact root: a media folder that is a link out of the root, a file swapped
    with a link to an outside file by a thread while it is read 300 times, a name with a final
    newline, files created and deleted while the listing is read 150 times (``race_reads``,
    ``list_reads``), a FIFO, a 256 MiB sparse file streamed whole and by ranges, an SVG's
    headers; then the malformed Host headers of issue 35. Counted: answers carrying the outside file's bytes (must be 0), what
    each read of the swapped name got (the inside file, or a 404 when it met the link), the
    malformed Host headers' statuses, and each answer's status in ``statuses``."""
    import httpx

    from service.queue import RunQueue
    from service.store import make_engine

    outside = tmp / "outside"
    outside.mkdir()
    secret = b"outside the artifact root"
    (outside / "secret.png").write_bytes(secret)
    engine = make_engine(settings.database_url)
    queue = RunQueue(engine)
    from service.sweep_records import create_sweep
    from service.sweeps import expand

    cells = expand({"task": "roundabout", "preset": "smoke"}, {"seed": list(range(6))}, 6)
    _, ids, _ = create_sweep(engine, "media", {"name": "media", "uid": uuid.uuid4().hex}, cells, None, 3)
    folders: list[tuple[int, Path]] = []
    for run_id in ids:
        key = uuid.uuid4().hex
        queue.record_artifact("evaluation", key, f"evaluation/{key}.json", 1, run_id)
        queue.mark_artifact_used("evaluation", key, run_id)
        folders.append((run_id, settings.artifacts / "media" / key))
    engine.dispose()
    (linked_run, linked), (race_run, race), (odd_run, odd), (churn_run, churn), (big_run, big), _ = folders
    linked.parent.mkdir(parents=True)
    linked.symlink_to(outside, target_is_directory=True)
    for folder in (race, odd, churn, big):
        folder.mkdir()
    (odd / "y.png\n").write_bytes(b"x")
    (odd / "a.svg").write_text('<svg xmlns="http://www.w3.org/2000/svg" width="4" height="4"/>', encoding="utf-8")
    os.mkfifo(odd / "pipe.png")
    (odd / "linked.png").symlink_to(outside / "secret.png")
    size = 256 * 2**20
    with open(big / "episode-0.mp4", "wb") as f:
        f.truncate(size)  # sparse: no disk, 256 MiB to stream
    sent = outside_served = 0
    svg_headers: dict[str, str] = {}
    swap_reads: Counter[str] = Counter()

    def get(c: httpx.Client, path: str, **kw: Any) -> httpx.Response:
        nonlocal sent, outside_served
        r = c.get(path, **kw)
        sent += 1
        statuses[r.status_code] += 1
        if r.status_code >= 500:
            failures.append(f"GET {path} {kw} -> {r.status_code}")
        if secret in r.content:
            outside_served += 1
        return r

    def swap(stop: threading.Event) -> None:
        name, regular, link = race / "value-map.png", race / ".r.tmp", race / ".l.tmp"
        for _ in range(1_000_000):
            if stop.is_set():
                return
            regular.write_bytes(b"inside")
            os.replace(regular, name)
            link.symlink_to(outside / "secret.png")
            os.replace(link, name)

    def vanish(stop: threading.Event) -> None:
        for _ in range(1_000_000):
            if stop.is_set():
                return
            for i in range(40):
                (churn / f"v-{i}.png").write_bytes(b"x")
            for i in range(40):
                (churn / f"v-{i}.png").unlink()

    t0 = time.monotonic()
    with httpx.Client(base_url=base + "/api/v1", timeout=120) as c:
        get(c, f"/runs/{linked_run}/media")
        get(c, f"/runs/{linked_run}/media/secret.png")
        for name in ("y.png%0A", "a.svg", "pipe.png", "linked.png", "..%2Flinked.png", "a.svg%00"):
            r = get(c, f"/runs/{odd_run}/media/{name}")
            if name == "a.svg":
                svg_headers = {k: r.headers.get(k, "") for k in ("content-security-policy", "content-disposition")}
        get(c, f"/runs/{odd_run}/media")
        # each race alone (the API shares this process, and so its interpreter, with the racing thread)
        for racer, path, reads in (
            (swap, f"/runs/{race_run}/media/value-map.png", race_reads),
            (vanish, f"/runs/{churn_run}/media", list_reads),
        ):
            stop = threading.Event()
            thread = threading.Thread(target=racer, args=(stop,), daemon=True)
            thread.start()
            try:
                for _ in range(reads):
                    r = get(c, path)
                    if racer is swap:  # what each read of the swapped name got
                        got = "outside" if secret in r.content else "inside" if r.content == b"inside" else "other"
                        swap_reads[got if r.status_code == 200 else str(r.status_code)] += 1
            finally:
                stop.set()
                thread.join(10)
        t_big = time.monotonic()
        whole = 0
        with c.stream("GET", f"/runs/{big_run}/media/episode-0.mp4") as r:
            statuses[r.status_code] += 1
            sent += 1
            for chunk in r.iter_bytes():
                whole += len(chunk)
        big_s = time.monotonic() - t_big
        for spec in ("0-1023", f"{size - 10}-", "-1", f"{size}-"):
            get(c, f"/runs/{big_run}/media/episode-0.mp4", headers={"Range": f"bytes={spec}"})
        # several ranges are the whole file: its first block read, then the client hangs up
        with c.stream("GET", f"/runs/{big_run}/media/episode-0.mp4", headers={"Range": "bytes=0-1,4-5"}) as r:
            statuses[r.status_code] += 1
            sent += 1
            next(r.iter_bytes())
        hosts = ("127.0.0.1:1@evil.example", "localhost:@evil.example", "[::1]evil.example", "localhost:80/evil")
        host_statuses = {h: get(c, f"/runs/{odd_run}/media/a.svg", headers={"Host": h}).status_code for h in hosts}
    return {
        "requests": sent,
        "malformed_host_statuses": host_statuses,
        "swap_reads": dict(swap_reads),
        "outside_served": outside_served,
        "streamed_mib": round(whole / 2**20, 1),
        "streamed_s": round(big_s, 2),
        "svg_headers": svg_headers,
        "wall_s": round(time.monotonic() - t0, 1),
    }


def _slow_clients(base: str, header_conns: int = 4, body_conns: int = 8) -> dict[str, Any]:
    """Slow-header and slow-body connections (a byte every 0.2 s, as issue 35's) opened at
    once: how many the API cut off within its bound and 3 s, and the longest any stayed open."""
    import selectors
    import socket

    host, port = base.removeprefix("http://").split(":")
    heads = [b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 400] * header_conns
    body = b'{"name": "slow", "base": {"task": "roundabout"}, "grid": {}}' * 4
    head = f"POST /api/v1/sweeps HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: {len(body)}\r\n\r\n".encode()
    plans = heads + [head + body] * body_conns
    sel = selectors.DefaultSelector()
    socks = []
    for i, data in enumerate(plans):
        sock = socket.create_connection((host, int(port)), timeout=5)
        first = len(head) if i >= header_conns else data.index(b"X-Slow")
        sock.sendall(data[:first])
        sock.setblocking(False)
        sel.register(sock, selectors.EVENT_READ, i)
        socks.append([sock, data, first, None])
    t0 = time.monotonic()
    give_up = t0 + SLOW_BOUND_S + 20
    while time.monotonic() < give_up and any(s[3] is None for s in socks):
        for key, _ in sel.select(timeout=0.2):
            entry = socks[key.data]
            try:
                more = entry[0].recv(65536)
            except (ConnectionResetError, BlockingIOError):
                more = b""
            if not more:
                entry[3] = time.monotonic() - t0
                sel.unregister(entry[0])
        for entry in socks:
            if entry[3] is None and entry[2] < len(entry[1]):
                try:
                    entry[0].send(entry[1][entry[2] : entry[2] + 1])
                    entry[2] += 1
                except (BrokenPipeError, ConnectionResetError, BlockingIOError):
                    pass
        time.sleep(0.2)
    for entry in socks:
        entry[0].close()
    open_for = [s[3] for s in socks]
    cut = [t for t in open_for if t is not None and t <= SLOW_BOUND_S + 3]
    return {
        "connections": len(socks),
        "bound_s": SLOW_BOUND_S,
        "cut_in_time": len(cut),
        "longest_open_s": round(max((t if t is not None else float("inf")) for t in open_for), 2),
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--small", action="store_true", help="100 runs, 4 claimers, 3 kills, 200 requests, 100 and 50 media race reads"
    )
    ap.add_argument("--parts", default="claimers,kills,requests")
    ap.add_argument("--postgres", default=os.environ.get("HIGOC_TEST_POSTGRES_URL"))
    ap.add_argument("--runs", type=int, default=500)
    ap.add_argument("--claimers", type=int, default=8)
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--requests", type=int, default=1000)
    args = ap.parse_args(argv)
    if args.small:
        args.runs, args.claimers, args.kills, args.requests = 100, 4, 3, 200
    parts = set(args.parts.split(","))
    out: dict[str, Any] = {}
    if "claimers" in parts:
        tmp = Path(tempfile.mkdtemp(prefix="hgclaim-"))
        out["claimers_sqlite"] = soak_claimers(f"sqlite:///{tmp / 'higoc.db'}", args.runs, args.claimers)
        if args.postgres:
            url, drop = _fresh_pg(args.postgres)
            try:
                out["claimers_postgresql"] = soak_claimers(url, args.runs, args.claimers)
            finally:
                drop()
        else:
            out["claimers_postgresql"] = "not run: no --postgres URL (HIGOC_TEST_POSTGRES_URL)"
    if "kills" in parts:
        out["kills"] = soak_kills(args.kills)
    if "requests" in parts:
        out["requests"] = soak_requests(args.requests, args.small)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
