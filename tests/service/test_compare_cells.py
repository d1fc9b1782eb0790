"""Comparisons that cannot mislead, over the real uvicorn and through the CLI: --where filters
on compare, table, export and plot; a --field comparison pairs runs only within one cell
otherwise equal and refuses to pool labels unless asked; no verdict below 5 paired seeds."""

from __future__ import annotations

import csv
import uuid
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from service.compare import MIN_SEEDS_TO_CALL
from service.queue import Metric, RunQueue, RunResult
from service.store import make_engine
from workers.cli import app

from .conftest import TOKEN, Server, finish_sweep

SEEDS = range(5)


def _score(label: str, horizon: int, seed: int) -> float:
    """HiGoC gains exactly 2 from H = 1 to H = 3 at every seed, IRIS 6; IRIS sits far above, so
    pooling the labels per seed (as a comparison by seed alone does) is visibly wrong."""
    if label == "HiGoC":
        return 10.0 + seed + (2.0 if horizon == 3 else 0.0)
    return 40.0 + 2 * seed + (6.0 if horizon == 3 else 0.0)


@pytest.fixture(scope="module")
def cells(server: Server) -> int:
    """HiGoC and IRIS at H = 1 and 3, seeds 0-4, every run succeeded (20 runs); IRIS logs an
    eval/normalized_score point at step = its 4 evaluation episodes, as the evaluation stage does."""
    body = {
        "name": f"cells-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke", "quality": "medium", "policy": {"steps": 30}},
        "grid": [
            {"algo": "higoc", "label": "HiGoC", "horizon": [1, 3], "seed": list(SEEDS)},
            {"algo": "iris", "label": "IRIS", "horizon": [1, 3], "seed": list(SEEDS)},
        ],
    }
    engine = make_engine(server.db_url)
    try:
        with server.client() as c:
            resp = c.post("/sweeps", json=body)
            assert resp.status_code == 201, resp.text
            sweep_id = int(resp.json()["id"])
        queue = RunQueue(engine)
        owner = f"cells-{uuid.uuid4().hex}"
        for run in queue.claim(owner, 600, limit=100, sweep_id=sweep_id):
            cfg = run.config
            score = _score(cfg["label"], cfg["horizon"], cfg["seed"])
            curve = [Metric(st, "actor/alpha", 0.1) for st in (10, 20, 30)]
            curve.append(Metric(4, "eval/normalized_score", score))
            assert queue.complete(run.id, owner, RunResult(score, score, 0.0, 0.0, 4, [score] * 4), curve)
    finally:
        engine.dispose()
    return sweep_id


@pytest.fixture(scope="module")
def finished(server: Server) -> int:
    engine = make_engine(server.db_url)
    try:
        with server.client() as c:
            return finish_sweep(c, RunQueue(engine), f"few-seeds-{uuid.uuid4().hex[:6]}")
    finally:
        engine.dispose()


@pytest.fixture()
def cli_env(server: Server, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIGOC_URL", server.url)
    monkeypatch.setenv("HIGOC_API_TOKEN", TOKEN)


def _cli(*args: str, code: int = 0) -> str:
    out = CliRunner().invoke(app, list(args))
    assert out.exit_code == code, out.output
    return out.output


def test_a_field_comparison_pairs_within_one_label_and_refuses_to_pool(api: httpx.Client, cells: int) -> None:
    url = f"/sweeps/{cells}/compare"
    base = {"field": "horizon", "a": "3", "b": "1", "reps": 500}
    refused = api.get(url, params=base)
    assert refused.status_code == 422, refused.text
    d = refused.json()["detail"][0]
    assert d["loc"] == ["query", "pool"]
    assert "HiGoC, IRIS" in d["msg"] and "--where label=HiGoC" in d["msg"]

    one = api.get(url, params={**base, "where": "label=HiGoC"}).json()
    x = one["difference"]
    assert [p["difference"] for p in x["per_seed"]] == [2.0] * 5
    assert x["mean"] == 2.0 and x["cells"] == 1 and x["labels"] == ["HiGoC"] and x["verdict"] == "holds"
    assert one["where"] == ["label=HiGoC"] and one["a"]["runs"] == 5 and one["b"]["runs"] == 5

    # pooled on request: each label's H3 - H1 taken within the label, then averaged per seed
    pooled = api.get(url, params={**base, "pool": "true"}).json()["difference"]
    assert pooled["mean"] == 4.0 and pooled["cells"] == 2 and pooled["labels"] == ["HiGoC", "IRIS"]

    # a label comparison: IRIS's own fields (algo, its policy settings) change with the label,
    # and the cells pair on the horizon: IRIS - HiGoC = (30 + s) at H = 1, (34 + s) at H = 3
    lab = api.get(url, params={"field": "label", "a": "IRIS", "b": "HiGoC", "reps": 500}).json()["difference"]
    assert lab["cells"] == 2 and "algo" in lab["differs_with"]
    assert [p["difference"] for p in lab["per_seed"]] == [32.0 + s for s in SEEDS]


def test_where_filters_every_view_and_names_bad_filters(api: httpx.Client, cells: int) -> None:
    table = api.get(
        f"/sweeps/{cells}/table", params={"rows": "horizon", "cols": "label", "where": ["label=IRIS", "horizon=3"]}
    ).json()
    assert (
        table["col_values"] == [["IRIS"]]
        and table["row_values"] == [[3]]
        and table["where"]
        == [
            "label=IRIS",
            "horizon=3",
        ]
    )
    assert table["cells"][0][0]["mean"] == 50.0 and table["cells"][0][0]["n"] == 5
    iqm = api.get(f"/sweeps/{cells}/iqm", params={"field": "label", "where": "horizon=1", "reps": 200}).json()
    assert [(i["value"], i["runs"]) for i in iqm["items"]] == [("HiGoC", 5), ("IRIS", 5)]
    rows = api.get(f"/sweeps/{cells}/export", params={"format": "json", "where": "policy.steps=30"}).json()
    assert len(rows) == 20
    assert api.get(f"/sweeps/{cells}/export", params={"format": "json", "where": "policy.steps=31"}).json() == []
    for bad, msg in [("nope=1", "unknown field 'nope'"), ("label", "expected field=value")]:
        resp = api.get(f"/sweeps/{cells}/table", params={"where": bad})
        assert resp.status_code == 422 and resp.json()["detail"][0]["loc"] == ["query", "where"], resp.text
        assert msg in resp.json()["detail"][0]["msg"]


def test_no_verdict_below_five_paired_seeds(api: httpx.Client, finished: int, cells: int) -> None:
    assert MIN_SEEDS_TO_CALL == 5
    three = api.get(f"/sweeps/{finished}/compare", params={"field": "horizon", "a": "3", "b": "1", "reps": 500})
    d = three.json()["difference"]
    # 10, 11, 12 at every seed: the interval lies above 0, yet 3 seeds call nothing
    assert d["seeds"] == 3 and d["low"] > 0 and d["verdict"] == "n = 3: too few seeds to call"
    assert d["min_seeds"] == 5
    five = api.get(
        f"/sweeps/{cells}/compare", params={"field": "horizon", "a": "3", "b": "1", "where": "label=IRIS"}
    ).json()
    assert five["difference"]["seeds"] == 5 and five["difference"]["verdict"] == "holds"


def test_the_cli_filters_and_says_when_seeds_are_too_few(cli_env: None, cells: int, finished: int) -> None:
    refused = _cli("compare", str(cells), "3", "1", "--field", "horizon", "--reps", "200", code=1)
    assert "several labels (HiGoC, IRIS" in refused and "--where label=HiGoC" in refused
    out = _cli("compare", str(cells), "3", "1", "--field", "horizon", "--where", "label=HiGoC", "--reps", "200")
    assert "runs with label=HiGoC" in out
    assert "paired over 5 seeds in 1 cell (HiGoC): +2.00" in out and out.rstrip().count("holds") == 1
    pooled = _cli("compare", str(cells), "3", "1", "--field", "horizon", "--pool", "--reps", "200")
    assert "in 2 cells (HiGoC, IRIS): +4.00" in pooled
    few = _cli("compare", str(finished), "3", "1", "--field", "horizon", "--reps", "200")
    assert "(n = 3); P(improvement) 1.00; n = 3: too few seeds to call" in few
    assert "holds" not in few
    table = _cli("table", str(cells), "--rows", "horizon", "--cols", "label", "--where", "label=IRIS")
    assert "IRIS" in table and "HiGoC" not in table
    bad = _cli("table", str(cells), "--where", "horizon", code=1)
    assert "expected field=value" in bad


def test_export_and_plot_take_where(cli_env: None, cells: int, tmp_path: Path) -> None:
    out = tmp_path / "runs.csv"
    assert "wrote 10 runs" in _cli("export", str(cells), "--out", str(out), "--where", "horizon=3")
    with out.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["horizon"] for r in rows} == {"3"} and len(rows) == 10
    png = tmp_path / "c.png"
    _cli("plot", str(cells), "--out", str(png), "--where", "label=IRIS")
    assert png.stat().st_size > 1000
