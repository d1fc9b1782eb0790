"""Dashboard benchmark: a sweep page over a 5,000-run sweep. The sweep, its results and two
learning curves per run are written straight into a SQLite file through the store; a real
uvicorn on 127.0.0.1 serves it; each request the sweep page makes on load is timed, and
(with --browser) the whole page in headless Chromium until its table and charts are drawn.

    .venv/bin/python -m bench.dashboard_bench [--small] [--runs N] [--points N] [--browser]

The last line printed is a JSON object; "page_requests_s" is the page's HTML plus every JSON
request it makes on load, one after another (the browser makes them in parallel).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from sqlalchemy import insert, select, update  # noqa: E402
from sqlalchemy.orm import Session  # noqa: E402

from bench.service_bench import serve  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.store import MetricRow, Result, Run, make_engine, upgrade, utcnow, write_engine  # noqa: E402
from service.sweep_records import create_sweep  # noqa: E402
from service.sweeps import expand  # noqa: E402


def _grid(n: int) -> list[dict[str, Any]]:
    """n cells: 4/5 HiGoC over H x N, 1/5 CQL over a training budget (policy.steps), seeds."""
    seeds = max(n // 10, 1)
    return [
        {"algo": "higoc", "label": "HiGoC", "horizon": [1, 3, 5, 7], "goal_period": [4, 8], "seed": list(range(seeds))},
        {"algo": "cql", "label": "CQL", "policy.steps": [1000, 2000], "seed": list(range(seeds))},
    ]


def build(db_url: str, n_runs: int, points: int, rng: np.random.Generator) -> tuple[int, int]:
    """The sweep, a result for every run but a few, and `points` steps of two curves each."""
    upgrade(db_url)
    engine = make_engine(db_url)
    try:
        base = {"task": "roundabout", "preset": "standard", "quality": "medium"}
        grid = _grid(n_runs)
        cells = expand(base, grid, n_runs)
        sweep_id, ids, _ = create_sweep(
            engine, "bench-dashboard", {"name": "bench-dashboard", "base": base, "grid": grid}, cells, None
        )
        now = utcnow()
        done = ids[: len(ids) - len(ids) // 50]  # 2 % left queued: missing cells stay possible
        scores = rng.normal(70.0, 10.0, size=len(done))
        with Session(write_engine(engine)) as s, s.begin():
            s.execute(
                insert(Result),
                [
                    {
                        "run_id": rid,
                        "normalized_score": float(sc),
                        "mean_return": float(sc),
                        "collision_rate": 0.1,
                        "success_rate": 0.0,
                        "episodes": 20,
                        "returns": [float(sc)] * 20,
                        "extra": {},
                        "created_at": now,
                    }
                    for rid, sc in zip(done, scores, strict=True)
                ],
            )
            s.execute(update(Run).where(Run.id.in_(select(Result.run_id))).values(status="succeeded", finished_at=now))
            steps = np.linspace(1000, 10_000, points).astype(int)
            rows = []
            for rid, sc in zip(done, scores, strict=True):
                for k, st in enumerate(steps):
                    rows.append(
                        {
                            "run_id": rid,
                            "step": int(st),
                            "name": "curve/normalized_score",
                            "value": float(sc * (k + 1) / points),
                        }
                    )
                    rows.append({"run_id": rid, "step": int(st), "name": "critic/loss", "value": float(1.0 / (k + 1))})
            for i in range(0, len(rows), 50_000):
                s.execute(insert(MetricRow), rows[i : i + 50_000])
        return sweep_id, len(rows)
    finally:
        engine.dispose()


# Debian's chromium under Playwright, headless, offline: no sandbox (containers), no GPU, and
# none of the background traffic a first run starts (also the dashboard tests' and figures')
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _median_s(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(float(np.median(times)), 4)


def _browser_load_s(url: str, repeats: int) -> float | None:
    exe = shutil.which("chromium")
    if exe is None:
        return None
    from playwright.sync_api import sync_playwright

    times = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(url)  # a first load warms plotly.min.js into the cache, as a second visit
        page.wait_for_selector("#chart-loss[data-drawn]", timeout=60_000)
        for _ in range(repeats):
            t0 = time.perf_counter()
            page.goto(url)
            page.wait_for_selector("#ablation", timeout=60_000)
            page.wait_for_selector("#chart-score[data-drawn]", timeout=60_000)
            page.wait_for_selector("#chart-loss[data-drawn]", timeout=60_000)
            times.append(time.perf_counter() - t0)
        browser.close()
    return round(float(np.median(times)), 3)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true", help="tiny sizes, for the test suite")
    p.add_argument("--runs", type=int, default=None, help="runs in the sweep (5000)")
    p.add_argument("--points", type=int, default=None, help="logged steps per curve and run (10)")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats; the median is reported")
    p.add_argument("--browser", action="store_true", help="also time the page in headless chromium")
    args = p.parse_args(argv)
    n_runs = args.runs or (100 if args.small else 5000)
    points = args.points or (3 if args.small else 10)
    repeats = 1 if args.small else args.repeats
    rng = np.random.default_rng(0)

    with tempfile.TemporaryDirectory(prefix="higoc-bench-") as tmp:
        db_url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        t0 = time.perf_counter()
        sweep_id, metric_rows = build(db_url, n_runs, points, rng)
        build_s = time.perf_counter() - t0
        server, thread, base = serve(Settings(database_url=db_url, max_runs=max(n_runs, 5000)))
        try:
            with httpx.Client(base_url=base, timeout=600) as c:

                def get(path: str, **params: Any) -> Any:
                    resp = c.get(path, params=params)
                    resp.raise_for_status()
                    return resp

                api = f"/api/v1/sweeps/{sweep_id}"
                # what the sweep page asks for on load (service/static/dashboard.js, sweepPage)
                loads: dict[str, Callable[[], Any]] = {
                    "html": lambda: get(f"/ui/sweeps/{sweep_id}"),
                    "sweep": lambda: get(api),
                    "table": lambda: get(f"{api}/table", rows="quality,horizon", cols="label", interval="std"),
                    "curves_score": lambda: get(f"{api}/curves", group_by="label"),
                    "curves_loss": lambda: get(f"{api}/curves", group_by="label", metric="critic/loss"),
                    "iqm": lambda: get(f"{api}/iqm", field="label", reps=2000),  # PAGE_REPS
                    # the page pairs runs within cells otherwise equal: HiGoC at H = 3 against H = 1 (its N cells)
                    "compare": lambda: get(f"{api}/compare", field="horizon", a="3", b="1", reps=2000),
                    "runs": lambda: get("/api/v1/runs", sweep_id=sweep_id, limit=200),
                }
                for fn in loads.values():
                    fn()  # warm: first-query planning, the OS page cache
                timed = {name: _median_s(fn, repeats) for name, fn in loads.items()}
                table = get(f"{api}/table", rows="quality,horizon", cols="label").json()
                n_total = sum(cell["n"] for row in table["cells"] for cell in row if cell)
                extra = {
                    "table_group_field_s": _median_s(
                        lambda: get(f"{api}/table", rows="policy.steps,horizon", cols="label"), repeats
                    ),
                    "table_ci_s": _median_s(
                        lambda: get(f"{api}/table", rows="quality,horizon", cols="label", interval="ci"), repeats
                    ),
                    "export_csv_s": _median_s(lambda: get(f"{api}/export"), 1),
                }
                browser_s = _browser_load_s(f"{base}/ui/sweeps/{sweep_id}", repeats) if args.browser else None
        finally:
            server.should_exit = True
            thread.join(timeout=10)

    result: dict[str, Any] = {
        "page_requests_s": round(sum(timed.values()), 4),
        **{f"{k}_s": v for k, v in timed.items()},
        **extra,
        "browser_page_load_s": browser_s,
        "runs": n_runs,
        "results_in_table": n_total,
        "metric_rows": metric_rows,
        "build_s": round(build_s, 2),
        "repeats": repeats,
        "database": "sqlite",
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
