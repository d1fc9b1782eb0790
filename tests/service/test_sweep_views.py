"""The sweep views behind the dashboard, the CLI and `higoc plot`, over the real uvicorn: cancel
a sweep, tables over group fields and with intervals, grouped learning curves, paired
comparisons and IQMs, the per-run export and the queue's leases."""

from __future__ import annotations

import csv
import io
import math
import statistics
import uuid

import httpx
import pytest

from service.queue import RunQueue

from .conftest import CURVE_STEPS, FINISHED_SCORES, Server, finish_sweep


@pytest.fixture(scope="module")
def finished(server: Server) -> int:
    from service.store import make_engine

    engine = make_engine(server.db_url)
    try:
        with server.client() as c:
            return finish_sweep(c, RunQueue(engine), f"views-{uuid.uuid4().hex[:6]}")
    finally:
        engine.dispose()


def _small_sweep(api: httpx.Client, n: int = 3) -> int:
    body = {
        "name": f"cancel-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": {"seed": list(range(n))},
    }
    resp = api.post("/sweeps", json=body)
    assert resp.status_code == 201, resp.text
    return int(resp.json()["id"])


def test_cancel_a_sweep_then_retry_it(api: httpx.Client, anon: httpx.Client, server_queue: RunQueue) -> None:
    sweep_id = _small_sweep(api)
    (running,) = server_queue.claim(f"w-{uuid.uuid4().hex}", 60, limit=1, sweep_id=sweep_id)
    assert anon.post(f"/sweeps/{sweep_id}/cancel").status_code == 401
    out = api.post(f"/sweeps/{sweep_id}/cancel")
    assert out.status_code == 200, out.text
    body = out.json()
    assert body["flagged"] == [running.id] and len(body["cancelled"]) == 2
    counts = api.get(f"/sweeps/{sweep_id}").json()["counts"]
    assert counts["cancelled"] == 2 and counts["running"] == 1 and counts["queued"] == 0
    run = api.get(f"/runs/{running.id}").json()
    assert run["status"] == "running" and run["cancel_requested"] is True
    again = api.post(f"/sweeps/{sweep_id}/cancel").json()  # nothing queued is left: idempotent
    assert again["cancelled"] == [] and again["flagged"] == [running.id]
    assert sorted(api.post(f"/sweeps/{sweep_id}/retry").json()["requeued"]) == sorted(body["cancelled"])
    assert api.get("/runs", params={"sweep_id": sweep_id}).json()["total"] == 3  # nothing deleted
    assert api.post("/sweeps/987654/cancel").status_code == 404


def test_table_rows_over_a_group_field(api: httpx.Client, finished: int) -> None:
    js = api.get(f"/sweeps/{finished}/table", params={"rows": "policy.steps", "cols": "label"}).json()
    assert js["rows"] == ["policy.steps"] and js["row_values"] == [[20], [30], [40]]
    assert js["col_values"] == [["HiGoC"], ["CQL"]]
    higoc = [v for k, v in FINISHED_SCORES.items() if k[0] == "HiGoC"]
    assert js["cells"][1][0]["n"] == 6 and math.isclose(js["cells"][1][0]["mean"], statistics.fmean(higoc))
    assert js["cells"][0][1] == {"mean": 50.0, "std": 10.0, "n": 3}
    assert js["cells"][2][1]["n"] == 2 and js["cells"][2][1]["mean"] == 50.0  # one run cancelled
    assert js["cells"][0][0] is None and js["cells"][2][0] is None  # HiGoC has no 20-step runs: missing
    assert js["interval"] == "std" and js["intervals"] is None


def test_table_intervals_in_place_of_the_std(api: httpx.Client, finished: int) -> None:
    params = {"rows": "horizon", "cols": "label", "interval": "ci"}
    js = api.get(f"/sweeps/{finished}/table", params=params).json()
    assert js["interval"] == "ci" and js["row_values"] == [[1], [3], [None]]
    low, high = js["intervals"][0][0]  # horizon 1: 60, 70, 80
    assert js["cells"][0][0]["mean"] == 70.0 and 60.0 <= low < 70.0 < high <= 80.0
    assert js["intervals"][0][1] is None  # a missing cell has no interval
    md = api.get(f"/sweeps/{finished}/table", params={**params, "format": "markdown"}).text
    assert f"| 1 | 70.0 [{low:.1f}, {high:.1f}] (n=3) | - |" in md and "bootstrap" in md
    assert "±" not in md.split("\n\n")[0]


def test_table_refuses_unknown_fields_naming_them(api: httpx.Client, finished: int) -> None:
    for rows, name in (("policy.nope", "policy.nope"), ("policy", "policy"), ("steps", "steps")):
        bad = api.get(f"/sweeps/{finished}/table", params={"rows": rows})
        assert bad.status_code == 422
        d = bad.json()["detail"][0]
        assert d["loc"] == ["query", "rows"] and f"unknown field {name!r}" in d["msg"] and "policy.steps" in d["msg"]
    assert api.get(f"/sweeps/{finished}/table", params={"interval": "sem"}).json()["detail"][0]["loc"] == [
        "query",
        "interval",
    ]


def test_curves_grouped_with_mean_and_band_over_seeds(api: httpx.Client, finished: int) -> None:
    js = api.get(f"/sweeps/{finished}/curves", params={"group_by": "label"}).json()
    assert js["metric"] == "curve/normalized_score" and js["names"] == ["critic/loss", "curve/normalized_score"]
    (higoc,) = [g for g in js["groups"] if g["label"] == "HiGoC"]
    assert higoc["runs"] == 6 and higoc["steps"] == list(CURVE_STEPS) and higoc["n"] == [6, 6, 6]
    finals = [v for k, v in FINISHED_SCORES.items() if k[0] == "HiGoC"]
    assert math.isclose(higoc["mean"][-1], statistics.fmean(finals))
    assert math.isclose(higoc["std"][-1], statistics.stdev(finals))
    by_h = api.get(f"/sweeps/{finished}/curves", params={"group_by": "label,horizon", "metric": "critic/loss"}).json()
    assert [g["label"] for g in by_h["groups"]] == [
        "label=HiGoC, horizon=1",
        "label=HiGoC, horizon=3",
        "label=CQL, horizon=-",
    ]
    # critic/loss = 10 / step + seed: at step 10 over seeds 0, 1, 2 -> mean 2, std 1
    assert by_h["groups"][0]["mean"][0] == 2.0 and by_h["groups"][0]["std"][0] == 1.0
    bad = api.get(f"/sweeps/{finished}/curves", params={"metric": "actor/nope"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "metric"]
    assert "critic/loss" in bad.json()["detail"][0]["msg"]
    assert api.get(f"/sweeps/{finished}/curves", params={"group_by": "nope"}).json()["detail"][0]["loc"] == [
        "query",
        "group_by",
    ]


def test_paired_comparison_of_two_values(api: httpx.Client, finished: int) -> None:
    js = api.get(f"/sweeps/{finished}/compare", params={"field": "horizon", "a": "3", "b": "1", "reps": 2000}).json()
    d = js["difference"]
    assert d["per_seed"] == [
        {"seed": 0, "difference": 10.0},
        {"seed": 1, "difference": 11.0},
        {"seed": 2, "difference": 12.0},
    ]
    assert d["mean"] == 11.0 and 10.0 <= d["low"] < 11.0 < d["high"] <= 12.0
    assert d["prob_improvement"] == 1.0 and d["seeds"] == 3 and d["verdict"] == "n = 3: too few seeds to call"
    assert js["a"]["iqm"] == 81.0 and js["b"]["iqm"] == 70.0 and js["a"]["strata"] == 1
    # CQL varies policy.steps (20, 40), HiGoC has 30: no cell of one is otherwise equal to one of the other
    lab = api.get(f"/sweeps/{finished}/compare", params={"a": "CQL", "b": "HiGoC"})
    assert lab.status_code == 422 and "policy.steps: 20, 40 against 30" in lab.json()["detail"][0]["msg"]
    steps = api.get(
        f"/sweeps/{finished}/compare", params={"field": "policy.steps", "a": "40", "b": "20", "reps": 500}
    ).json()
    assert [p["difference"] for p in steps["difference"]["per_seed"]] == [5.0, 5.0]


def test_comparison_refusals_name_the_field(api: httpx.Client, finished: int) -> None:
    url = f"/sweeps/{finished}/compare"
    cases = [
        ({"field": "nope", "a": "1", "b": "3"}, "field", "unknown field 'nope'"),
        ({"field": "horizon", "a": "7", "b": "1"}, "a", "values in this sweep: 1, 3, -"),
        ({"field": "horizon", "a": "1", "b": "1"}, "b", "must differ"),
        ({"field": "horizon", "a": "1", "b": "3", "reps": 5}, "reps", "greater than or equal to 100"),
        ({"field": "horizon", "a": "1", "b": "3", "level": 1.5}, "level", "less than or equal to 0.999"),
        ({"field": "horizon,label", "a": "1", "b": "3"}, "field", "exactly one"),
    ]
    for params, loc, msg in cases:
        resp = api.get(url, params=params)
        assert resp.status_code == 422, (params, resp.text)
        d = resp.json()["detail"][0]
        assert d["loc"][-1] == loc and msg in d["msg"], (params, d)
    assert api.get(url, params={"b": "1"}).json()["detail"][0]["loc"] == ["query", "a"]


def test_iqm_per_value_with_stratified_interval(api: httpx.Client, finished: int) -> None:
    js = api.get(f"/sweeps/{finished}/iqm", params={"field": "label", "reps": 1000}).json()
    higoc, cql = js["items"]
    # HiGoC: 60 70 70 80 81 92 -> the middle four; CQL: 40 45 50 55 60 -> the middle three
    assert higoc["value"] == "HiGoC" and higoc["iqm"] == 75.25 and higoc["runs"] == 6 and higoc["strata"] == 2
    assert cql["value"] == "CQL" and cql["iqm"] == 50.0 and cql["runs"] == 5 and cql["strata"] == 2
    assert higoc["low"] <= higoc["iqm"] <= higoc["high"]


def test_export_one_line_per_run(api: httpx.Client, finished: int) -> None:
    resp = api.get(f"/sweeps/{finished}/export")
    assert resp.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(resp.text)))
    assert len(rows) == 12
    for col in (
        "run_id",
        "status",
        "label",
        "horizon",
        "policy.steps",
        "planner.population",
        "normalized_score",
        "final:critic/loss",
        "final:curve/normalized_score",
    ):
        assert col in rows[0], col
    done = [r for r in rows if r["status"] == "succeeded"]
    assert len(done) == 11
    assert {(r["label"], r["policy.steps"], float(r["normalized_score"])) for r in done} >= {("CQL", "40", 55.0)}
    (cancelled,) = [r for r in rows if r["status"] == "cancelled"]
    assert cancelled["normalized_score"] == "" and cancelled["final:critic/loss"] == ""
    js = api.get(f"/sweeps/{finished}/export", params={"format": "json"}).json()
    assert len(js) == 12 and js[0]["final:critic/loss"] == 10.0 / CURVE_STEPS[-1] + js[0]["seed"]


def test_queue_shows_the_leases_held(api: httpx.Client, server_queue: RunQueue) -> None:
    sweep_id = _small_sweep(api, 1)
    owner = f"lease-{uuid.uuid4().hex}"
    (run,) = server_queue.claim(owner, 60, limit=1, sweep_id=sweep_id)
    js = api.get("/queue").json()
    assert js["leases_held"] == js["counts"]["running"] >= 1
    (lease,) = [x for x in js["leases"] if x["run_id"] == run.id]
    assert lease["owner"] == owner and lease["sweep_id"] == sweep_id and lease["attempts"] == 1
    server_queue.request_cancel(run.id)
    assert server_queue.mark_cancelled(run.id, owner)


def test_a_table_refuses_to_mix_precisions_unless_asked(api: httpx.Client, server_queue: RunQueue) -> None:
    """One study, one precision: bf16 CQL beside fp32 BC is refused with a 422 naming the
    parameter; with the dtype as a column, or mix_precisions=true, the table is built."""
    from service.queue import RunResult

    body = {
        "name": f"precisions-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": [
            {"algo": "cql", "label": "CQL", "policy.compute_dtype": ["bfloat16"], "seed": [0, 1]},
            {"algo": "bc", "label": "BC", "seed": [0, 1]},
        ],
    }
    resp = api.post("/sweeps", json=body)
    assert resp.status_code == 201, resp.text
    sweep_id = int(resp.json()["id"])
    owner = f"w-{uuid.uuid4().hex}"
    for c in server_queue.claim(owner, 600, limit=10, sweep_id=sweep_id):
        result = RunResult(50.0 + c.config["seed"], 10.0, 0.0, 1.0, 2, [10.0, 10.0], {})
        assert server_queue.complete(c.id, owner, result, [], c.attempts)
    params = {"rows": "quality", "cols": "label"}
    refused = api.get(f"/sweeps/{sweep_id}/table", params=params)
    assert refused.status_code == 422, refused.text
    (err,) = refused.json()["detail"]
    assert err["loc"] == ["query", "mix_precisions"] and err["precisions"] == ["bfloat16", "float32"]
    assert "policy.compute_dtype" in err["msg"]
    by_dtype = api.get(f"/sweeps/{sweep_id}/table", params={"rows": "policy.compute_dtype", "cols": "label"}).json()
    assert by_dtype["row_values"] == [["bfloat16"], ["float32"]]
    assert by_dtype["cells"][0][0]["n"] == 2 and by_dtype["cells"][0][1] is None  # CQL bf16, no BC bf16
    mixed = api.get(f"/sweeps/{sweep_id}/table", params={**params, "mix_precisions": "true"}).json()
    assert [c["n"] for c in mixed["cells"][0]] == [2, 2]
