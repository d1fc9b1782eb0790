"""Curves that show learning: the default metric is the evaluation score when one was logged,
eval/* points sit at the policy's last gradient step (not at their episode count), a legend's
n counts seeds, and `higoc plot`'s legend stays clear of the x-axis title."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import httpx
import pytest
from typer.testing import CliRunner

from service import plots
from service.queue import Metric, RunQueue, RunResult
from service.store import make_engine
from workers.cli import app

from .conftest import TOKEN, Server

POLICY_STEPS = 30
EVAL_EPISODES = 4


@pytest.fixture(scope="module")
def evaluated(server: Server) -> int:
    """HiGoC at two qualities x 3 seeds (6 runs, 3 seeds), BC x 3 seeds: training curves
    (actor/alpha, sorted first) and the evaluation stage's eval/normalized_score, logged at
    step = its episode count as the stage does; no curve/normalized_score."""
    body = {
        "name": f"eval-curves-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke", "policy": {"steps": POLICY_STEPS}},
        "grid": [
            {"algo": "higoc", "label": "HiGoC", "quality": ["medium", "expert"], "seed": [0, 1, 2]},
            {"algo": "bc", "label": "BC", "quality": "medium", "seed": [0, 1, 2]},
        ],
    }
    engine = make_engine(server.db_url)
    try:
        with server.client() as c:
            resp = c.post("/sweeps", json=body)
            assert resp.status_code == 201, resp.text
            sweep_id = int(resp.json()["id"])
        queue = RunQueue(engine)
        owner = f"eval-{uuid.uuid4().hex}"
        for run in queue.claim(owner, 600, limit=100, sweep_id=sweep_id):
            score = 20.0 + run.config["seed"]
            curve = [Metric(st, "actor/alpha", 1.0 / st) for st in (10, 20, 30)]
            curve.append(Metric(EVAL_EPISODES, "eval/normalized_score", score))
            assert queue.complete(run.id, owner, RunResult(score, score, 0.0, 0.0, 4, [score] * 4), curve)
    finally:
        engine.dispose()
    return sweep_id


def test_the_default_curve_is_the_evaluation_score_at_the_last_gradient_step(api: httpx.Client, evaluated: int) -> None:
    js = api.get(f"/sweeps/{evaluated}/curves").json()
    assert js["names"][0] == "actor/alpha"
    assert js["metric"] == "eval/normalized_score"
    higoc, bc = js["groups"]
    assert higoc["label"] == "HiGoC" and higoc["steps"] == [POLICY_STEPS] and higoc["mean"] == [21.0]
    assert higoc["runs"] == 6 and higoc["seeds"] == 3 and bc["seeds"] == 3
    assert "last gradient step" in js["note"]
    train = api.get(f"/sweeps/{evaluated}/curves", params={"metric": "actor/alpha"}).json()
    assert train["groups"][0]["steps"] == [10, 20, 30] and train["note"] is None


def _overlap(a: Any, b: Any) -> bool:
    return bool(a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1)


def test_plot_legend_counts_seeds_and_clears_the_axis_title(
    server: Server, evaluated: int, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    with server.client() as c:
        data = c.get(f"/sweeps/{evaluated}/curves").json()
    plt = plots._pyplot()
    with plt.rc_context(plots.STYLE):
        fig = plots.curves_figure(data)
        fig.canvas.draw()
        (ax,) = fig.axes
        legend = ax.get_legend()
        assert [t.get_text() for t in legend.get_texts()] == ["HiGoC (n=3)", "BC (n=3)"]
        renderer = fig.canvas.get_renderer()
        box = legend.get_window_extent(renderer)
        assert not _overlap(box, ax.xaxis.label.get_window_extent(renderer))
        assert not _overlap(box, ax.get_window_extent(renderer))  # outside the axes: covers no line
        assert box.x1 <= fig.bbox.x1  # and inside the picture
        (line, _) = ax.get_lines()
        assert list(line.get_xdata()) == [POLICY_STEPS]
        plt.close(fig)
    monkeypatch.setenv("HIGOC_URL", server.url)
    monkeypatch.setenv("HIGOC_API_TOKEN", TOKEN)
    png = tmp_path / "curves.png"
    out = CliRunner().invoke(app, ["plot", str(evaluated), "--out", str(png)])
    assert out.exit_code == 0, out.output
    assert png.stat().st_size > 1000
