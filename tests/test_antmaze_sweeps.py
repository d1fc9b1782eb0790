"""The AntMaze studies of issue 36 as sweep requests: Table III on our antmaze data
(examples/sweeps/table3-antmaze.json) and the imitation check before it
(examples/sweeps/antmaze-imitation-check.json). Every run reads the one goal-reaching ant the
repository trains ahead (examples/behaviour/ant-goal-sac.json), so none trains another."""

from __future__ import annotations

import json
from pathlib import Path

from higoc.config import ExperimentConfig
from service.sweeps import expand

REPO = Path(__file__).resolve().parents[1]
ANT = ExperimentConfig.model_validate(json.loads((REPO / "examples/behaviour/ant-goal-sac.json").read_text()))


def cells_of(name: str) -> list[ExperimentConfig]:
    sweep = json.loads((REPO / "examples" / "sweeps" / name).read_text())
    return [c.config for c in expand(sweep["base"], sweep["grid"], 1000)]


def test_table_iii_on_antmaze_is_the_papers_six_cells_five_methods_five_seeds() -> None:
    cfgs = cells_of("table3-antmaze.json")
    assert len(cfgs) == 150
    cells = {(c.task, c.data.behaviour) for c in cfgs if c.data is not None}
    assert cells == {
        ("antmaze-umaze", "directed"),
        ("antmaze-umaze", "diverse"),
        ("antmaze-medium", "play"),
        ("antmaze-medium", "diverse"),
        ("antmaze-large", "play"),
        ("antmaze-large", "diverse"),
    }
    assert {c.label for c in cfgs} == {"BC", "CQL", "IQL", "IRIS", "HiGoC"}
    assert {c.preset for c in cfgs} == {"standard"} and {c.seed for c in cfgs} == {0, 1, 2, 3, 4}
    assert {c.behaviour_key() for c in cfgs} == {ANT.behaviour_key()}
    # six datasets, one per cell, shared by the cell's methods and seeds
    assert len({c.dataset_key() for c in cfgs}) == 6


def test_the_imitation_check_is_bc_and_gcbc_on_medium_and_large_diverse() -> None:
    cfgs = cells_of("antmaze-imitation-check.json")
    assert sorted((c.task, c.algo, c.seed) for c in cfgs) == sorted(
        (t, a, s) for t in ("antmaze-medium", "antmaze-large") for a in ("bc", "gcbc") for s in (0, 1, 2)
    )
    assert {c.data.behaviour for c in cfgs if c.data is not None} == {"diverse"}
    assert {c.behaviour_key() for c in cfgs} == {ANT.behaviour_key()}
    # the check trains on Table III's own datasets of those cells
    table3 = {c.dataset_key() for c in cells_of("table3-antmaze.json")}
    assert {c.dataset_key() for c in cfgs} <= table3
