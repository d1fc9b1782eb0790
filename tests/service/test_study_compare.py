"""`higoc study compare` (service/study.py bundle_comparisons): a paired comparison per cell,
printed from a bundle as docs print their verdicts, on a real SQLite store saved to a real
bundle. The scores are chosen so the right answer is known by hand."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.queue import RunQueue, RunResult
from service.store import make_engine, upgrade
from service.study import bundle_comparisons, save_study
from service.sweep_records import create_sweep
from service.sweeps import expand
from workers.cli import app

SEEDS = [0, 1, 2, 3, 4]


def score(label: str, quality: str, seed: int) -> float:
    """HiGoC beats CQL by exactly 10 at every seed; on medium data CQL has only seeds 0 and 1."""
    base = 50.0 + 3.0 * seed + (5.0 if quality == "medium" else 0.0)
    return base + {"HiGoC": 10.0, "CQL": 0.0, "HiGoC+V": 7.0}[label]


def finish(queue: RunQueue, sweep_id: int, cells: list, ids: list[int]) -> None:
    claimed = queue.claim("w", 600, limit=len(ids), sweep_id=sweep_id)
    assert sorted(c.id for c in claimed) == sorted(ids)
    for cell, rid in zip(cells, ids, strict=True):
        c = cell.config
        if c.label == "CQL" and c.quality == "medium" and c.seed >= 2:
            continue  # left queued: a cell where one side has 2 of its 5 seeds
        ns = score(str(c.label), c.quality, c.seed)
        assert queue.complete(rid, "w", RunResult(ns, ns, 0.0, 0.0, 4, [ns] * 4, {}), [])


@pytest.fixture()
def bundle(tmp_path: Path) -> Path:
    url = f"sqlite:///{tmp_path / 'store.db'}"
    upgrade(url)
    engine = make_engine(url)
    queue = RunQueue(engine)
    base = {"task": "roundabout", "preset": "smoke"}
    grid = [
        {"algo": ["higoc"], "label": ["HiGoC"], "quality": ["expert", "medium"], "seed": SEEDS},
        {"algo": ["cql"], "label": ["CQL"], "quality": ["expert", "medium"], "seed": SEEDS},
    ]
    cells = expand(base, grid, 100)
    sid, ids, _ = create_sweep(engine, "main", {"name": "main", "base": base, "grid": grid}, cells, None)
    finish(queue, sid, cells, ids)
    # a variant in a sweep of its own (as Table III's terminal value), expert data only
    vgrid = {"algo": ["higoc"], "label": ["HiGoC+V"], "quality": ["expert"], "seed": SEEDS}
    vcells = expand(base, vgrid, 100)
    vid, vids, _ = create_sweep(engine, "variant", {"name": "variant", "base": base, "grid": vgrid}, vcells, None)
    finish(queue, vid, vcells, vids)
    save_study(engine, tmp_path / "artifacts", tmp_path / "b", [sid, vid])
    engine.dispose()
    return tmp_path / "b"


def test_each_cell_its_paired_difference_and_the_cells_together(bundle: Path) -> None:
    out = bundle_comparisons(bundle, "label", "HiGoC", "CQL", ["quality"], sweeps=[1])
    assert [c.cell for c in out] == [("expert",), ("medium",), None]
    expert, medium, together = out
    assert expert.result is not None and expert.missing is None
    d = expert.result["difference"]
    assert d["mean"] == pytest.approx(10.0) and d["low"] == pytest.approx(10.0) and d["high"] == pytest.approx(10.0)
    assert d["seeds"] == 5 and d["prob_improvement"] == 1.0 and d["verdict"] == "holds"
    assert expert.result["a"]["mean"] == pytest.approx(66.0) and expert.result["b"]["mean"] == pytest.approx(56.0)
    # medium: paired over the 2 seeds CQL has, each side's mean over those seeds alone
    assert medium.result is not None
    assert medium.result["difference"]["seeds"] == 2
    assert medium.result["difference"]["verdict"] == "n = 2: too few seeds to call"
    assert medium.result["a"]["mean"] == pytest.approx(66.5) and medium.result["b"]["mean"] == pytest.approx(56.5)
    # together: both cells, a seed's difference averaged over the cells that have it
    assert together.result is not None and together.result["difference"]["mean"] == pytest.approx(10.0)
    assert together.result["difference"]["seeds"] == 5 and together.result["difference"]["cells"] == 2


def test_a_variant_in_another_sweep_pairs_with_the_main_sweeps_runs(bundle: Path) -> None:
    out = bundle_comparisons(bundle, "label", "HiGoC+V", "HiGoC", ["quality"], sweeps=[1, 2])
    expert = next(c for c in out if c.cell == ("expert",))
    assert expert.result is not None and expert.result["difference"]["mean"] == pytest.approx(-3.0)
    assert expert.result["difference"]["verdict"] == "does not hold"
    medium = next(c for c in out if c.cell == ("medium",))
    assert medium.missing == "no HiGoC+V result yet"


def test_the_cli_prints_a_markdown_table_docs_can_hold(
    bundle: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["study", "compare", str(bundle), "HiGoC", "CQL", "--by", "quality", "--sweep", "1"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0] == "| quality | HiGoC | CQL | HiGoC - CQL | 95 % interval | P(HiGoC > CQL) | seeds | verdict |"
    assert "| expert | 66.0 | 56.0 | +10.0 | [+10.0, +10.0] | 1.00 | 5 | holds |" in lines
    assert "| medium | 66.5 | 56.5 | +10.0 | [+10.0, +10.0] | 1.00 | 2 | n = 2: too few seeds to call |" in lines
    assert any(
        line.startswith("| paired cells together |") and "| +10.0 | [+10.0, +10.0] | 1.00 | 5 | holds |" in line
        for line in lines
    )
    # a docs block of it is refreshed by `higoc study docs`, and --check passes after
    monkeypatch.chdir(tmp_path)
    page = tmp_path / "page.md"
    marker = "<!-- higoc study compare b HiGoC CQL --by quality --sweep 1 -->"
    page.write_text(f"{marker}\nold\n<!-- end higoc -->\n", encoding="utf-8")
    assert runner.invoke(app, ["study", "docs", str(page)]).exit_code == 0
    assert page.read_text(encoding="utf-8") == f"{marker}\n{res.output.rstrip()}\n<!-- end higoc -->\n"
    assert runner.invoke(app, ["study", "docs", str(page), "--check"]).exit_code == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["HiGoC", "CQL", "--by", "nope"], "--by/--field: unknown or missing field 'nope'"),
        (["HiGoC", "CQL", "--by", "label"], "--by: 'label' is the field compared"),
        (["HiGoC", "HiGoC", "--by", "quality"], "b: A and B must differ"),
        (["HiGoC", "CQL", "--by", "quality", "--sweep", "9"], "sweep 9: not in the bundle"),
    ],
)
def test_bad_arguments_name_the_option_and_the_rule(bundle: Path, args: list[str], message: str) -> None:
    res = CliRunner().invoke(app, ["study", "compare", str(bundle), *args])
    assert res.exit_code == 1 and message in res.output, res.output
