"""Draw the README's dashboard screenshot and `higoc plot` figure.

    .venv/bin/python docs/figures/make_dashboard_figures.py [--out docs/figures]
        [--db var/study/higoc.db --sweep 7]

With --db, a copy of that SQLite store (the results study's, docs/results-scripted.md) is served and
its sweep drawn: real numbers. Without it, a demo sweep whose numbers are made up (written
straight into a temporary store through the queue, as a dispatcher would) shows what the
pages and plots look like, not a result. A real uvicorn on 127.0.0.1 serves them; Debian's
chromium takes the screenshot.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from bench.dashboard_bench import CHROMIUM_ARGS  # noqa: E402
from service.queue import Metric, RunQueue, RunResult  # noqa: E402
from service.store import make_engine  # noqa: E402
from tests.service.conftest import running_api  # noqa: E402

TOKEN = "demo-" + uuid.uuid4().hex
STEPS = np.arange(1, 11) * 1000
FINAL = {"HiGoC": 78.0, "HiGoC-no-noise": 66.0, "CQL": 52.0}


def demo_sweep(client: object, queue: RunQueue) -> int:
    body = {
        "name": "roundabout: HiGoC vs its ablation vs CQL (demo numbers)",
        "base": {"task": "roundabout", "preset": "smoke", "quality": "medium", "goal_period": 4},
        "grid": [
            {"algo": "higoc", "label": "HiGoC", "horizon": [1, 3], "seed": list(range(5))},
            {
                "algo": "higoc",
                "label": "HiGoC-no-noise",
                "goal_noise_prob": 0.0,
                "horizon": [1, 3],
                "seed": list(range(5)),
            },
            {"algo": "cql", "label": "CQL", "seed": list(range(5))},
        ],
    }
    resp = client.post("/sweeps", json=body)  # type: ignore[attr-defined]
    resp.raise_for_status()
    sweep_id = int(resp.json()["id"])
    rng = np.random.default_rng(13)
    owner = "demo-" + uuid.uuid4().hex
    for c in queue.claim(owner, 600, limit=100, sweep_id=sweep_id):
        label, h, seed = c.config["label"], c.config["horizon"], c.config["seed"]
        if label == "CQL" and seed == 4:
            queue.fail(c.id, owner, "demo: worker lost", retryable=False)
            continue
        final = FINAL[label] + (4.0 if h == 3 else 0.0) + rng.normal(0, 6)
        rise = 1 - np.exp(-STEPS / 3000)
        curve = final * rise / rise[-1] + rng.normal(0, 3, size=STEPS.size)
        loss = 2.5 * np.exp(-STEPS / 2500) + 0.3 + rng.normal(0, 0.05, size=STEPS.size)
        metrics = [Metric(int(s), "curve/normalized_score", float(v)) for s, v in zip(STEPS, curve, strict=True)]
        metrics += [Metric(int(s), "critic/loss", float(v)) for s, v in zip(STEPS, loss, strict=True)]
        queue.complete(
            c.id, owner, RunResult(float(final), float(final) / 2, 0.05, 0.0, 20, [float(final) / 2] * 20), metrics
        )
    return sweep_id


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    p.add_argument("--db", type=Path, default=None, help="a SQLite store to draw (copied first)")
    p.add_argument("--sweep", type=int, default=None, help="with --db: the sweep to draw")
    args = p.parse_args()
    if (args.db is None) != (args.sweep is None):
        p.error("--db and --sweep: give both or neither")
    from playwright.sync_api import sync_playwright
    from typer.testing import CliRunner

    from workers.cli import app

    exe = shutil.which("chromium")
    if exe is None:
        raise SystemExit("chromium is not installed (make browser)")
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "demo.db"
        if args.db is not None:
            import sqlite3

            with sqlite3.connect(args.db) as src, sqlite3.connect(db) as dst:
                src.backup(dst)  # a consistent copy while a study may still be writing
        with running_api(db, TOKEN) as srv:
            _draw(args, srv, app, CliRunner, sync_playwright, exe)


def _draw(args: argparse.Namespace, srv: Any, app: Any, runner: Any, sync_playwright: Any, exe: str) -> None:
    engine = make_engine(srv.db_url)
    if args.sweep is not None:
        sweep_id = args.sweep
        # a study's table as bars: what a paper's figure shows
        plot_args = [
            "--kind",
            "bars",
            "--rows",
            "quality",
            "--group-by",
            "label",
            "--title",
            f"sweep {sweep_id}: normalized score, mean ± std over seeds (and look-aheads H)",
        ]
    else:
        with srv.client(TOKEN) as c:
            sweep_id = demo_sweep(c, RunQueue(engine))
        plot_args = ["--group-by", "label"]
    os.environ.update(HIGOC_URL=srv.url, HIGOC_API_TOKEN=TOKEN)
    picture = args.out / ("table1-bars.png" if args.sweep is not None else "curves.png")
    plot = runner().invoke(app, ["plot", str(sweep_id), "--out", str(picture), *plot_args])
    print(plot.output.strip())
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=exe,
            args=CHROMIUM_ARGS,
        )
        page = browser.new_page(viewport={"width": 1280, "height": 1120})
        page.goto(f"{srv.url}/ui/sweeps/{sweep_id}")
        page.wait_for_selector("#chart-loss[data-drawn]")
        page.wait_for_selector("#cmp-verdict")
        page.wait_for_timeout(500)
        page.screenshot(path=str(args.out / "dashboard.png"))
        browser.close()
    engine.dispose()
    print(f"wrote {args.out / 'dashboard.png'} and {picture}")


if __name__ == "__main__":
    main()
