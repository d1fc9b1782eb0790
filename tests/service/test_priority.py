"""A sweep's priority: the queue claims a higher priority's runs first, then the oldest; set at
submission (REST body, `higoc sweep submit --priority`) or later (PATCH /sweeps/{id}, `higoc
sweep priority`), never part of the request an Idempotency-Key stands for. Real SQLite (and
PostgreSQL when configured) and the real uvicorn of the API tests."""

from __future__ import annotations

import json
import time
import uuid
from pathlib import Path

import httpx
import pytest
from sqlalchemy import Engine, select, text
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from service import sweep_records
from service.errors import NotFound
from service.queue import RunQueue
from service.store import Run, Sweep, current_revision, downgrade, make_engine, upgrade
from service.sweeps import expand
from workers.cli import app

from .conftest import TOKEN, Server, add_runs
from .test_api import _sweep as _body


def _sweep_at(engine: Engine, priority: int, n: int = 2) -> list[int]:
    cells = expand({"task": "roundabout", "preset": "smoke"}, {"seed": list(range(n))}, n)
    _, ids, _ = sweep_records.create_sweep(
        engine, "p", {"name": "p", "uid": uuid.uuid4().hex}, cells, None, priority=priority
    )
    return ids


def test_claims_higher_priority_first_then_oldest(engine: Engine, queue: RunQueue) -> None:
    old = add_runs(engine, 3)  # priority 0
    urgent = _sweep_at(engine, 5)
    later = _sweep_at(engine, 5)
    low = _sweep_at(engine, -1)
    got = queue.claim("w", 60, limit=5)
    # both priority-5 sweeps before the older priority-0 one, each in id order
    assert [c.id for c in got] == urgent + later + old[:1]
    assert [c.priority for c in got] == [5, 5, 5, 5, 0]
    # a sweep raised later: its queued runs move ahead; the one already held keeps its lease
    assert sweep_records.set_priority(engine, _sweep_of(engine, low[0]), 9) == 2
    assert [c.id for c in queue.claim("w", 60, limit=5)] == low + old[1:]
    with Session(engine) as s:
        assert {r.priority for r in s.scalars(select(Run).where(Run.id.in_(low)))} == {9}
    with pytest.raises(NotFound):
        sweep_records.set_priority(engine, 987654, 1)


def _sweep_of(engine: Engine, run_id: int) -> int:
    with Session(engine) as s:
        run = s.get(Run, run_id)
        assert run is not None and run.sweep_id is not None
        return run.sweep_id


def test_expired_lease_of_a_priority_run_is_claimed_first(engine: Engine, queue: RunQueue) -> None:
    old = add_runs(engine, 2)
    (urgent,) = _sweep_at(engine, 3, n=1)
    (first,) = queue.claim("lost", lease_seconds=0.05, limit=1)
    assert first.id == urgent
    time.sleep(0.3)
    assert [c.id for c in queue.claim("w", 60, limit=2)] == [urgent, old[0]]


def test_priority_over_the_api(api: httpx.Client) -> None:
    key = uuid.uuid4().hex
    body = _body(priority=7)
    made = api.post("/sweeps", json=body, headers={"Idempotency-Key": key})
    assert made.status_code == 201, made.text
    sid = made.json()["id"]
    try:
        shown = api.get(f"/sweeps/{sid}").json()
        assert shown["priority"] == 7
        assert "priority" not in shown["request"]  # the science the key stands for, not the order
        listed = {s["id"]: s for s in api.get("/sweeps", params={"limit": 1000}).json()["items"]}
        assert listed[sid]["priority"] == 7
        # the same key with another priority is the same request: the first sweep, unchanged
        again = api.post("/sweeps", json={**body, "priority": 1}, headers={"Idempotency-Key": key})
        assert again.status_code == 200 and again.json()["id"] == sid
        assert api.get(f"/sweeps/{sid}").json()["priority"] == 7

        patched = api.patch(f"/sweeps/{sid}", json={"priority": -3})
        assert patched.status_code == 200, patched.text
        assert patched.json() == {"sweep_id": sid, "priority": -3, "queued": 2}
        assert api.get(f"/sweeps/{sid}").json()["priority"] == -3
        runs = api.get("/runs", params={"sweep_id": sid}).json()["items"]
        assert len(runs) == 2

        # bad input names the field and the rule, and changes nothing
        for bad, rule in (
            ({"priority": 5000}, "less than or equal to 1000"),
            ({"priority": -1001}, "greater than or equal to -1000"),
            ({"priority": "high"}, "valid integer"),
        ):
            resp = api.patch(f"/sweeps/{sid}", json=bad)
            assert resp.status_code == 422, resp.text
            (d,) = resp.json()["detail"]
            assert d["loc"] == ["body", "priority"] and rule in d["msg"]
        resp = api.patch(f"/sweeps/{sid}", json={"priority": 1, "name": "renamed"})
        assert resp.status_code == 422 and resp.json()["detail"][0]["loc"] == ["body", "name"]
        resp = api.patch(f"/sweeps/{sid}", json={})
        assert resp.status_code == 422 and resp.json()["detail"][0]["loc"] == ["body", "priority"]
        assert api.get(f"/sweeps/{sid}").json()["priority"] == -3
        assert api.patch("/sweeps/987654", json={"priority": 1}).status_code == 404

        resp = api.post("/sweeps", json=_body(priority=1001))
        assert resp.status_code == 422
        assert resp.json()["detail"][0]["loc"] == ["body", "priority"]
    finally:
        api.post(f"/sweeps/{sid}/cancel")  # the shared server's later claims never see them


def test_priority_needs_the_token(anon: httpx.Client, api: httpx.Client) -> None:
    sid = api.post("/sweeps", json=_body()).json()["id"]
    try:
        assert anon.patch(f"/sweeps/{sid}", json={"priority": 5}).status_code == 401
        assert api.get(f"/sweeps/{sid}").json()["priority"] == 0
    finally:
        api.post(f"/sweeps/{sid}/cancel")


def test_priority_commands(server: Server, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HIGOC_URL", server.url)
    monkeypatch.setenv("HIGOC_API_TOKEN", TOKEN)
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(_body(priority=2)))
    runner = CliRunner()
    out = runner.invoke(app, ["sweep", "submit", str(path)])
    assert out.exit_code == 0, out.output
    from_file = json.loads(out.output.strip().splitlines()[-1])["id"]
    out = runner.invoke(app, ["sweep", "submit", str(path), "--priority", "40"])
    assert out.exit_code == 0, out.output
    from_option = json.loads(out.output.strip().splitlines()[-1])["id"]
    with server.client() as c:
        try:
            assert c.get(f"/sweeps/{from_file}").json()["priority"] == 2
            assert c.get(f"/sweeps/{from_option}").json()["priority"] == 40
            out = runner.invoke(app, ["sweep", "priority", str(from_file), "12"])
            assert out.exit_code == 0, out.output
            assert f"sweep {from_file}: priority 12 (2 queued runs)" in out.output
            assert c.get(f"/sweeps/{from_file}").json()["priority"] == 12
            shown = runner.invoke(app, ["sweep", "show", str(from_file)])
            assert "priority 12" in shown.output
            bad = runner.invoke(app, ["sweep", "priority", str(from_file), "4000"])
            assert bad.exit_code == 1 and "HTTP 422" in bad.output and "priority" in bad.output
            assert c.get(f"/sweeps/{from_file}").json()["priority"] == 12
        finally:
            c.post(f"/sweeps/{from_file}/cancel")
            c.post(f"/sweeps/{from_option}/cancel")


def test_upgrade_keeps_rows_at_priority_zero(db_url: str) -> None:
    # a store made before priorities: its sweeps and runs come through at 0, in their order
    downgrade(db_url, "0001")
    engine = make_engine(db_url)
    cfg = expand({"task": "roundabout", "preset": "smoke"}, {"seed": [0]}, 1)[0].config
    d = cfg.to_dict()
    try:
        with engine.begin() as conn:
            sweep_id = conn.execute(
                text(
                    "INSERT INTO sweeps (name, request, request_hash, created_at) "
                    "VALUES ('old', '{}', 'h', '2026-12-01 00:00:00') RETURNING id"
                )
            ).scalar_one()
            run_id = conn.execute(
                text(
                    "INSERT INTO runs (sweep_id, config, config_hash, group_key, status, attempts, max_attempts, "
                    "run_after, cancel_requested, created_at, task, quality, algo, label, preset, seed) VALUES "
                    "(:sweep, :config, :hash, :group, 'queued', 0, 3, '2026-12-01 00:00:00', false, "
                    "'2026-12-01 00:00:00', 'roundabout', :quality, :algo, :label, 'smoke', 0) RETURNING id"
                ),
                {
                    "sweep": sweep_id,
                    "config": json.dumps(d),
                    "hash": cfg.config_hash(),
                    "group": cfg.group_key(),
                    "quality": d["quality"],
                    "algo": d["algo"],
                    "label": d["label"],
                },
            ).scalar_one()
    finally:
        engine.dispose()
    upgrade(db_url)
    assert current_revision(db_url) == "0002"
    engine = make_engine(db_url)
    try:
        with Session(engine) as s:
            sweep = s.get(Sweep, sweep_id)
            run = s.get(Run, run_id)
            assert sweep is not None and sweep.priority == 0 and sweep.name == "old"
            assert run is not None and run.priority == 0 and run.status == "queued"
        # a row written without a priority (an older writer) gets 0 from the server's default
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO sweeps (name, request, request_hash, created_at) "
                    "VALUES ('new', '{}', 'h2', '2026-12-02 00:00:00')"
                )
            )
        with Session(engine) as s:
            assert s.scalars(select(Sweep.priority).where(Sweep.name == "new")).one() == 0
        (claimed,) = RunQueue(engine).claim("w", 60)
        assert claimed.id == run_id and claimed.priority == 0
    finally:
        engine.dispose()
