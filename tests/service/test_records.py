"""The API's queries (run filters, run detail with curves, tables, queue stats, idempotent
sweep insert) on SQLite and, when configured, PostgreSQL."""

from __future__ import annotations

import pytest
from sqlalchemy import Engine

from service import records
from service.errors import Conflict, NotFound
from service.queue import Metric, RunQueue, RunResult
from service.sweeps import expand
from service.tables import build_table


def test_filters_detail_table_and_stats(engine: Engine, queue: RunQueue) -> None:
    cells = expand({"task": "roundabout", "preset": "smoke"},
                   [{"algo": "higoc", "horizon": [1, 3], "goal_noise_prob": [0.0, 0.2], "seed": [0, 1]},
                    {"algo": "cql", "seed": [0, 1]}], 100)
    req = {"name": "r", "n": len(cells)}
    sweep_id, ids, created = records.create_sweep(engine, "r", req, cells, "key-1")
    assert created and len(ids) == 10
    again = records.create_sweep(engine, "r", req, cells, "key-1")
    assert again == (sweep_id, ids, False)
    with pytest.raises(Conflict):
        records.create_sweep(engine, "r", {"other": 1}, cells, "key-1")

    def total(**f: object) -> int:
        return records.list_runs(engine, {"sweep_id": sweep_id, **f}, 100, 0)[1]

    assert total(algo="cql") == 2 and total(horizon=3) == 4
    assert total(goal_noise_prob=0.0, seed=1) == 2 and total(label="higoc", beta=1.0) == 8
    assert total(status="queued") == 10 and total(status="running") == 0

    owner = "w"
    claimed = queue.claim(owner, 60, limit=10, sweep_id=sweep_id)
    for i, c in enumerate(claimed):
        assert queue.complete(c.id, owner, RunResult(float(i), 0.0, 0.0, 0.0, 1, [0.0]),
                              [Metric(5, "critic/td_loss", float(i)), Metric(1, "critic/td_loss", 9.0)])
    detail = records.run_detail(engine, ids[0])
    assert detail["result"]["normalized_score"] == 0.0
    assert detail["curve"] == {"critic/td_loss": [[1, 9.0], [5, 0.0]]}
    with pytest.raises(NotFound):
        records.run_detail(engine, 10**9)

    t = build_table(records.table_rows(engine, sweep_id, "normalized_score"), "normalized_score",
                    ["algo"], ["horizon"])
    assert t.row_keys == [("higoc",), ("cql",)] and t.col_keys == [(1,), (3,), (None,)]
    cql = t.cell(("cql",), (None,))
    assert cql is not None and cql.n == 2 and cql.mean == 8.5  # results 8 and 9
    assert records.queue_stats(engine)["counts"]["succeeded"] == 10
    assert records.queue_stats(engine)["oldest_queued_age_s"] is None
    items, n = records.list_sweeps(engine, 10, 0)
    assert n == 1 and items[0]["counts"]["succeeded"] == 10
