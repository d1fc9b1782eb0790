"""Service benchmark: time to accept a 1,000-run sweep over HTTP (real uvicorn on 127.0.0.1,
SQLite file) and to build an ablation table over 10,000 results.

    .venv/bin/python bench/service_bench.py [--small] [--runs N] [--results N]

The last line printed is a JSON object: {"sweep_1000_accept_s": ..., "table_10000_s": ...}
(keys keep their names at other sizes; "sweep_runs" and "table_results" say what was run).
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import uvicorn  # noqa: E402
from sqlalchemy import insert, select, update  # noqa: E402
from sqlalchemy.orm import Session  # noqa: E402

from service.app import create_app  # noqa: E402
from service.server import server_config  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.store import Result, Run, make_engine, utcnow  # noqa: E402

TOKEN = "bench-token"


def serve(settings: Settings) -> tuple[uvicorn.Server, threading.Thread, str]:
    """The app under a real uvicorn on 127.0.0.1 (a free port), in a thread; its base URL
    (http://127.0.0.1:PORT). Stop it with ``server.should_exit = True``."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(server_config(create_app(settings), settings, log_level="warning"))  # as `higoc api`
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    return server, thread, f"http://127.0.0.1:{port}"


def _grid(n: int) -> dict[str, Any]:
    """A HiGoC grid of exactly n cells: horizon x goal period x seeds."""
    if n % 20 == 0:
        return {"horizon": [1, 3, 5, 7, 9], "goal_period": [4, 8, 12, 20], "seed": list(range(n // 20))}
    return {"seed": list(range(n))}


def _fill_results(db_url: str, sweep_id: int, rng: np.random.Generator) -> int:
    engine = make_engine(db_url)
    try:
        with Session(engine) as s, s.begin():
            ids = list(s.scalars(select(Run.id).where(Run.sweep_id == sweep_id)))
            now = utcnow()
            scores = rng.normal(70.0, 10.0, size=len(ids))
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
                        "returns": [float(sc)],
                        "extra": {},
                        "created_at": now,
                    }
                    for rid, sc in zip(ids, scores, strict=True)
                ],
            )
            s.execute(update(Run).where(Run.sweep_id == sweep_id).values(status="succeeded", finished_at=now))
        return len(ids)
    finally:
        engine.dispose()


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true", help="tiny sizes, for the test suite")
    p.add_argument("--runs", type=int, default=None, help="cells of the accepted sweep (1000)")
    p.add_argument("--results", type=int, default=None, help="results in the table (10000)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported")
    args = p.parse_args(argv)
    n_runs = args.runs or (40 if args.small else 1000)
    n_results = args.results or (200 if args.small else 10_000)
    repeats = 1 if args.small else args.repeats
    rng = np.random.default_rng(0)

    with tempfile.TemporaryDirectory(prefix="higoc-bench-") as tmp:
        db_url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        settings = Settings(
            database_url=db_url, api_token=TOKEN, max_runs=max(n_runs, n_results), max_body_bytes=4 << 20
        )
        server, thread, root = serve(settings)
        base = root + "/api/v1"
        try:
            with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=600) as c:
                accept: list[float] = []
                for i in range(repeats):
                    body = {
                        "name": f"bench-{i}",
                        "base": {"task": "roundabout", "preset": "standard"},
                        "grid": _grid(n_runs),
                    }
                    t0 = time.perf_counter()
                    resp = c.post("/sweeps", json=body)
                    accept.append(time.perf_counter() - t0)
                    resp.raise_for_status()
                    assert resp.json()["runs"] == n_runs, resp.json()["runs"]

                body = {
                    "name": "bench-table",
                    "base": {"task": "roundabout", "preset": "standard"},
                    "grid": _grid(n_results),
                }
                sweep_id = c.post("/sweeps", json=body).raise_for_status().json()["id"]
                filled = _fill_results(db_url, sweep_id, rng)
                params = {"rows": "horizon", "cols": "goal_period", "metric": "normalized_score"}
                table_s: list[float] = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    out = c.get(f"/sweeps/{sweep_id}/table", params={**params, "format": "json"})
                    table_s.append(time.perf_counter() - t0)
                    out.raise_for_status()
                    n_total = sum(cell["n"] for row in out.json()["cells"] for cell in row if cell)
                    assert n_total == filled, (n_total, filled)
                t0 = time.perf_counter()
                c.get(f"/sweeps/{sweep_id}/table", params={**params, "format": "latex"}).raise_for_status()
                latex_s = time.perf_counter() - t0
        finally:
            server.should_exit = True
            thread.join(timeout=10)

    result = {
        "sweep_1000_accept_s": round(float(np.median(accept)), 4),
        "table_10000_s": round(float(np.median(table_s)), 4),
        "table_latex_s": round(latex_s, 4),
        "sweep_runs": n_runs,
        "table_results": filled,
        "repeats": repeats,
        "database": "sqlite",
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
