"""`higoc data inspect PATH` on small real datasets recorded by `higoc collect` (smoke sizes)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from higoc.data.datasets import load_dataset
from higoc.envs.evaluation import normalized_score

REPO = Path(__file__).resolve().parents[2]

FIELDS = (
    "dataset",
    "task",
    "quality",
    "behaviour",
    "episodes",
    "transitions",
    "seed",
    "behaviour return",
    "behaviour NS",
    "collision rate",
    "success rate",
    "action spread",
    "coverage",
    "reference episodes",
    "random return",
    "expert return",
)


def _higoc(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "SDL_VIDEODRIVER": "dummy"}
    return subprocess.run(
        [sys.executable, "-m", "workers.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


def _fields(stdout: str) -> dict[str, str]:
    """'name  value' lines, the name padded to one width: split at the first run of 2 spaces."""
    out = {}
    for line in stdout.splitlines():
        name, _, value = line.partition("  ")
        out[name.strip()] = value.strip()
    return out


@pytest.mark.parametrize(("task", "quality"), [("roundabout", "expert"), ("pointmaze-umaze", "medium")])
def test_inspect_prints_the_header_and_coverage_of_a_collected_dataset(tmp_path: Path, task: str, quality: str) -> None:
    path = tmp_path / "d.npz"
    # the smoke preset's sizes: 4 episodes, 3 reference episodes
    proc = _higoc(
        ["collect", "--task", task, "--quality", quality, "--episodes", "4", "--reference-episodes", "3"]
        + ["--out", str(path), "--no-progress"],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    proc = _higoc(["data", "inspect", str(path)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    f = _fields(proc.stdout)
    assert set(FIELDS) <= set(f), proc.stdout
    ds = load_dataset(path)
    m = ds.meta
    assert (f["task"], f["quality"], f["behaviour"]) == (task, quality, m.behaviour)
    assert int(f["episodes"]) == 4 and int(f["transitions"]) == ds.num_transitions
    assert float(f["behaviour return"]) == pytest.approx(m.behaviour_return, abs=1e-3)
    ns = normalized_score(m.behaviour_return, m.random_return, m.expert_return)
    assert float(f["behaviour NS"].split()[0]) == pytest.approx(ns, abs=0.05)
    assert float(f["collision rate"]) == pytest.approx(m.behaviour_collision_rate, abs=1e-3)
    assert float(f["success rate"]) == pytest.approx(m.behaviour_success_rate, abs=1e-3)
    assert int(f["reference episodes"]) == 3
    assert float(f["random return"].split()[0]) == pytest.approx(m.random_return, abs=1e-3)
    assert float(f["expert return"].split()[0]) == pytest.approx(m.expert_return, abs=1e-3)
    assert "uniform random" in f["random return"] and "expert" in f["expert return"]
    spread = float(f["action spread"].split()[0])
    assert 0.0 <= spread < 0.577
    cells = int(f["coverage"].split()[0])
    assert 1 <= cells <= ds.num_transitions
    if task.startswith("pointmaze"):
        assert "% of the maze's 7 free cells" in f["coverage"]
    else:
        assert "cells of 2 m x 2 m" in f["coverage"]


def test_inspect_names_a_file_that_is_not_a_dataset(tmp_path: Path) -> None:
    proc = _higoc(["data", "inspect", str(tmp_path / "missing.npz")], tmp_path)
    assert proc.returncode == 2 and "no such file" in proc.stderr


def test_inspect_of_a_text_file_says_it_is_not_a_dataset(tmp_path: Path) -> None:
    """A file that is no .npz at all (the README) gets a message naming it, not numpy's
    "Cannot load file containing pickled data"."""
    proc = _higoc(["data", "inspect", str(REPO / "README.md")], tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "README.md: not a higoc dataset" in proc.stderr
    assert "pickle" not in proc.stderr and "Traceback" not in proc.stderr


def test_behaviour_train_puts_the_sac_run_where_the_dataset_stage_reads_it(tmp_path: Path) -> None:
    """`higoc behaviour train CONFIG --artifacts ROOT` trains the config's SAC run at
    ROOT/behaviour/<behaviour key>.pt; the dataset stage at the service's path then records from
    it without training again (the run file is read, not rewritten)."""
    import json

    from higoc import pipeline
    from higoc.artifacts import store_artifact_path
    from higoc.config import ExperimentConfig

    values = {"task": "roundabout", "preset": "smoke", "algo": "bc", "quality": "expert", "data": {"behaviour": "sac"}}
    cfg_file = tmp_path / "c.json"
    cfg_file.write_text(json.dumps(values))
    root = tmp_path / "artifacts"
    proc = _higoc(["behaviour", "train", str(cfg_file), "--artifacts", str(root), "--no-progress"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    cfg = ExperimentConfig.model_validate(values)
    run = root / "behaviour" / f"{cfg.behaviour_key()}.pt"
    assert run.is_file() and "done:" in proc.stderr
    before = run.stat().st_mtime_ns, run.read_bytes()
    dataset = store_artifact_path(root, "dataset", cfg.dataset_key())
    pipeline.build_dataset(cfg, dataset)
    assert load_dataset(dataset).meta.behaviour.startswith("SAC stochastic policy")
    assert (run.stat().st_mtime_ns, run.read_bytes()) == before
    bad = tmp_path / "scripted.json"
    bad.write_text(json.dumps({**values, "data": {"behaviour": "scripted"}}))
    refused = _higoc(["behaviour", "train", str(bad), "--artifacts", str(root)], tmp_path)
    assert refused.returncode == 2 and "data.behaviour: must be 'sac'" in refused.stderr

    # `higoc behaviour show`: the run's curve as the artifact holds it, the rules' marks, a figure
    out, fig = tmp_path / "curve.json", tmp_path / "curve.png"
    shown = _higoc(
        ["behaviour", "show", str(cfg_file), "--artifacts", str(root), "--json", str(out), "--plot", str(fig)], tmp_path
    )
    assert shown.returncode == 0, shown.stderr[-2000:]
    import torch

    stored = torch.load(run, weights_only=True)
    curve = json.loads(out.read_text())
    assert curve["finished"] and curve["key"] == cfg.behaviour_key()
    assert curve["steps"] == [p["env_steps"] for p in stored["curve"]]
    assert curve["returns"] == [p["mean_return"] for p in stored["curve"]]
    rows = [line for line in shown.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert len(rows) == len(stored["curve"])
    assert sum(" expert" in r for r in rows) == 1 and f"expert: checkpoint {curve['expert']}" in shown.stdout
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    missing = _higoc(["behaviour", "show", str(cfg_file), "--artifacts", str(tmp_path / "empty")], tmp_path)
    assert missing.returncode == 1 and f"no SAC run {cfg.behaviour_key()}" in missing.stderr
    refused = _higoc(["behaviour", "show", str(bad), "--artifacts", str(root)], tmp_path)
    assert refused.returncode == 2 and "data.behaviour: must be 'sac'" in refused.stderr

    # `higoc behaviour pack` / `unpack`: the run moves to another store with its buffer as its
    # actions, and is laid back whole (replayed and checked), where the dataset stage reads it
    packed = _higoc(
        ["behaviour", "pack", str(cfg_file), "--artifacts", str(root), "--out", str(tmp_path / "study")], tmp_path
    )
    assert packed.returncode == 0, packed.stderr[-2000:]
    small = tmp_path / "study" / f"{cfg.behaviour_key()}.packed.pt"
    assert "packed the run of SAC run" in packed.stdout and small.stat().st_size < run.stat().st_size
    other = tmp_path / "other"
    laid = _higoc(["behaviour", "unpack", str(small), "--artifacts", str(other)], tmp_path)
    assert laid.returncode == 0 and f"at {other / 'behaviour' / run.name}" in laid.stdout, laid.stderr[-2000:]
    again = torch.load(other / "behaviour" / run.name, weights_only=True)
    for name, values_ in stored["buffer"].items():
        assert torch.equal(again["buffer"][name], values_), name
    kept = _higoc(["behaviour", "unpack", str(small), "--artifacts", str(other)], tmp_path)
    assert kept.returncode == 0 and "kept the store's run" in kept.stdout
    nothing = _higoc(
        ["behaviour", "pack", str(cfg_file), "--artifacts", str(tmp_path / "empty"), "--out", str(tmp_path / "x")],
        tmp_path,
    )
    assert nothing.returncode == 1 and "no SAC run at" in nothing.stderr
    notpacked = _higoc(["behaviour", "unpack", str(run), "--artifacts", str(other)], tmp_path)
    assert notpacked.returncode == 1 and "not a packed SAC run" in notpacked.stderr


def test_collect_sends_an_antmaze_to_its_ant_instead_of_a_traceback(tmp_path: Path) -> None:
    """There is no scripted ant: `higoc collect` on an antmaze says where its data comes from."""
    proc = _higoc(["collect", "--task", "antmaze-medium", "--behaviour", "diverse", "--no-progress"], tmp_path)
    assert proc.returncode == 2, proc.stderr
    said = " ".join(proc.stderr.replace("\u2502", " ").split())  # typer's error box, unwrapped
    assert "antmaze-medium has no scripted behaviour" in said
    assert "`higoc behaviour train examples/behaviour/ant-goal-sac.json --artifacts DIR`" in said
    assert "Traceback" not in proc.stderr and not (tmp_path / "data").exists()
