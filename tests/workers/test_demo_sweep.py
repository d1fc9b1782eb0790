"""What `make demo` submits and prints, without running it: examples/demo-sweep.json holds the
pair the README's "CVAE beside VAE" example draws and logs a learning curve; the demo's
off-road table and the line under its tables."""

from __future__ import annotations

import json

from workers_support import REPO

from higoc.config import ExperimentConfig
from service.sweeps import expand
from workers import demo


def _cells() -> list[ExperimentConfig]:
    request = json.loads((REPO / demo.DEFAULT_SWEEP).read_text(encoding="utf-8"))
    return [c.config for c in expand(request["base"], request["grid"], 1000)]


def test_the_demo_sweep_pairs_a_vae_run_with_a_cvae_run_and_logs_a_curve() -> None:
    cells = _cells()
    runs = {i: c for i, c in enumerate(cells, start=1)}  # the ids a fresh store gives them
    # the README's `higoc plot subgoals 7 --against 17`: run 7's CVAE beside run 17's VAE, same cell
    cvae, vae = runs[7], runs[17]
    assert (cvae.goal_model, vae.goal_model) == ("cvae", "vae")
    same = ("task", "quality", "horizon", "goal_period", "seed")
    assert all(getattr(cvae, f) == getattr(vae, f) for f in same)
    assert cvae.goal_model_key() != vae.goal_model_key()  # two goal models, not one drawn twice
    assert "plot subgoals 7 --against 17" in (REPO / "README.md").read_text(encoding="utf-8")
    assert sum(c.goal_model == "vae" for c in cells) == 1  # the fewest runs: one
    # every policy logs an evaluation curve: at least 2 points, on few episodes (the 3-minute budget)
    for c in cells:
        assert 0 < c.policy.eval_every < c.policy.steps and c.policy.steps // c.policy.eval_every >= 2
        assert c.policy.eval_episodes <= 3
    assert len(cells) <= 29


def test_the_off_road_table_sits_beside_collision_and_the_ranking_note_says_what_the_demo_is() -> None:
    runs = [
        {"quality": "expert", "horizon": 3, "label": "HiGoC", "off_road_rate": 0.2, "status": "succeeded"},
        {"quality": "expert", "horizon": 3, "label": "HiGoC", "off_road_rate": 0.4, "status": "succeeded"},
        {"quality": "expert", "horizon": None, "label": "BC", "off_road_rate": 0.0, "status": "succeeded"},
        {"quality": "medium", "horizon": None, "label": "BC", "off_road_rate": None, "status": "failed"},
    ]
    table = demo.off_road_table(runs).splitlines()
    assert table[0] == "| quality | horizon | HiGoC | BC |"
    assert "| expert | 3 | 0.30 ± 0.14 (n=2) | - |" in table
    assert "| expert | - | - | 0.00 (n=1) |" in table
    assert len(table) == 4  # the failed run without a result adds no row
    assert table[2].startswith("| expert | 3 |") and table[3].startswith("| expert | - |")  # numbers, then "-"
    assert "ranking of the methods is not the finding" in demo.RANKING_NOTE
    assert "docs/results.md" in demo.RANKING_NOTE
