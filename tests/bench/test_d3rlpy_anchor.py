"""bench.d3rlpy_anchor on the project side: the dataset export d3rlpy reads, the TorchScript
policy wrapper evaluated through our protocol, and the verdict.

CI does not build d3rlpy's venv (var/d3rlpy-venv: about 70 s and 1.2 GB here, from the package
registry), so these tests stop at the process boundary: the exported Minari dataset is read by
d3rlpy_train.py's own reader (minari's, which this venv has too) and checked against what d3rlpy
2.8.1's MDPDataset does with it (episodes cut where terminals or timeouts is 1, a step's next
observation the following row), and the policy is a TorchScript traced here the
way d3rlpy's ``save_policy`` traces one (observation scaler, then the actor). The end-to-end
run with d3rlpy is `make bench-anchor` (BENCHMARKS.md)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # bench/ is scripts beside the packages, not an installed package

from bench.d3rlpy_anchor import (  # noqa: E402
    TorchScriptAgent,
    anchor_dataset_id,
    dataset_config,
    ensure_dataset,
    evaluate_agent,
    export_for_d3rlpy,
    merge_results,
    minari_config,
    summary_rows,
    verdict,
)
from bench.d3rlpy_train import minari_arrays  # noqa: E402
from higoc.data.datasets import load_dataset  # noqa: E402
from higoc.envs.evaluation import evaluate  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The smoke preset's medium roundabout data, built by higoc's data stage as the anchor builds it."""
    workdir = tmp_path_factory.mktemp("anchor")
    cfg = dataset_config("roundabout", "medium", "scripted", "smoke")
    path = ensure_dataset(cfg, workdir)
    assert path.name == f"dataset-{cfg.dataset_key()}.npz"  # run_local's name: our learners read this file
    assert ensure_dataset(cfg, workdir) == path  # built once
    return path


def test_the_export_is_the_dataset_as_d3rlpy_cuts_it(
    dataset_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both sides read one Minari file: d3rlpy's venv through bench/d3rlpy_train.minari_arrays
    (minari's reader, as d3rlpy's get_minari reads a Box dataset), ours through data.behaviour
    minari; each gets the dataset's very arrays."""
    ds = load_dataset(dataset_path)
    key = dataset_path.name.removeprefix("dataset-").removesuffix(".npz")
    cfg = dataset_config("roundabout", "medium", "scripted", "smoke")
    root = tmp_path / "minari"
    info = export_for_d3rlpy(ds, root, anchor_dataset_id(cfg), key)
    assert info["dataset_id"].startswith("higoc-anchor/roundabout/scripted-medium-") and info["root"] == str(root)
    assert export_for_d3rlpy(ds, root, anchor_dataset_id(cfg), key) == info  # written once, then reused
    with pytest.raises(ValueError, match="stage key"):
        export_for_d3rlpy(ds, root, anchor_dataset_id(cfg), "0" * 32)

    arrays = minari_arrays(str(root), info["dataset_id"])  # what d3rlpy_train.py hands MDPDataset
    assert sorted(arrays) == ["actions", "observations", "rewards", "terminals", "timeouts"]
    assert all(a.dtype == np.float32 and len(a) == ds.num_transitions for a in arrays.values())
    np.testing.assert_array_equal(arrays["observations"], ds.observations)
    np.testing.assert_array_equal(arrays["actions"], ds.actions)
    np.testing.assert_array_equal(arrays["rewards"], ds.rewards)
    # d3rlpy ends an episode after each step whose terminal or timeout is 1: our episodes, exactly
    ends = np.flatnonzero(arrays["terminals"] + arrays["timeouts"] > 0)
    np.testing.assert_array_equal(ends + 1, ds.episode_starts[1:])
    # a crash is d3rlpy's terminal (no bootstrap), time running out is not
    np.testing.assert_array_equal(arrays["terminals"] > 0, ds.terminals)
    assert info["episodes"] == ds.num_episodes == len(ends) and info["terminal_episodes"] == int(ds.terminals.sum())

    # our learners' data stage on the same file: the arrays and the references of the .npz
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ours = minari_config(cfg, info["dataset_id"])
    built = ensure_dataset(ours, tmp_path / "ours")
    mine = load_dataset(built)
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "collisions"):
        np.testing.assert_array_equal(getattr(mine, name), getattr(ds, name))
    assert (mine.meta.random_return, mine.meta.expert_return) == (ds.meta.random_return, ds.meta.expert_return)
    assert mine.meta.references()["references_from"] == "dataset"

    broken = load_dataset(dataset_path)
    broken.next_observations[0] += 1.0  # d3rlpy would read the next row instead: refused
    with pytest.raises(ValueError, match="next observation"):
        export_for_d3rlpy(broken, tmp_path / "broken", "higoc-anchor/broken-v0", key)
    assert not (tmp_path / "broken" / "higoc-anchor").exists()


class _Actor(torch.nn.Module):
    """A policy as d3rlpy's save_policy traces it: standard observation scaler, MLP, tanh."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean))
        self.register_buffer("std", torch.as_tensor(std))
        self.net = torch.nn.Sequential(
            torch.nn.Linear(obs_dim, 32), torch.nn.ReLU(), torch.nn.Linear(32, act_dim), torch.nn.Tanh()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std)


class _EagerAgent:
    def __init__(self, module: torch.nn.Module) -> None:
        self.module = module

    def reset(self, obs: np.ndarray) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.module(torch.as_tensor(obs[None])).numpy()[0]


def test_a_torchscript_policy_is_evaluated_by_our_protocol(dataset_path: Path, tmp_path: Path) -> None:
    """The wrapper acts as the module does; its evaluation is run_evaluation's: the dataset's
    references, evaluation seed = training seed (the episodes our learners of that seed get)."""
    ds = load_dataset(dataset_path)
    obs_dim, act_dim = ds.observations.shape[1], ds.actions.shape[1]
    torch.manual_seed(0)
    actor = _Actor(ds.observations.mean(0), ds.observations.std(0) + 1e-3, obs_dim, act_dim).eval()
    traced = torch.jit.trace(actor, torch.rand(1, obs_dim))
    path = tmp_path / "policy.pt"
    traced.save(str(path))

    agent = TorchScriptAgent.load(path)
    action = agent.act(ds.observations[0])
    assert action.shape == (act_dim,) and action.dtype == np.float32
    np.testing.assert_allclose(action, _EagerAgent(actor).act(ds.observations[0]), rtol=0, atol=1e-6)

    res = evaluate_agent(agent, "roundabout", ds.meta, episodes=2, seed=1)
    ref = evaluate(_EagerAgent(actor), "roundabout", 2, 1, ds.meta.random_return, ds.meta.expert_return)
    assert res["episodes"] == 2 and res["lengths"] == ref.lengths
    np.testing.assert_allclose(res["returns"], ref.returns, rtol=1e-6)
    span = ds.meta.expert_return - ds.meta.random_return
    assert res["normalized_score"] == pytest.approx(100 * (res["mean_return"] - ds.meta.random_return) / span)


def _rows(source: str, learner: str, returns_by_seed: dict[int, list[float]]) -> list[dict[str, Any]]:
    return [
        {
            "source": source,
            "learner": learner,
            "task": "roundabout",
            "quality": "medium",
            "behaviour": "scripted",
            "seed": seed,
            "normalized_score": float(np.mean(r)),  # references 0 and 100: NS = return
            "collision_rate": 0.5,
            "mean_return": float(np.mean(r)),
            "returns": r,
        }
        for seed, r in returns_by_seed.items()
    ]


def test_the_verdict_reads_paired_episodes() -> None:
    bc = _rows("d3rlpy", "BC", {0: [60.0, 70.0, 80.0], 1: [50.0, 60.0, 70.0]})
    iql_ties = _rows("d3rlpy", "IQL", {0: [40.0, 90.0, 80.0], 1: [50.0, 60.0, 75.0]})
    cql_loses = _rows("d3rlpy", "CQL", {0: [20.0, 31.0, 40.0], 1: [10.0, 21.0, 30.0]})
    v = verdict("roundabout", "medium", bc + iql_ties + cql_loses, 0.0, 100.0)
    assert v["d3rlpy_beating_bc"] == [] and "the dataset is why" in v["line"]
    assert v["d3rlpy_vs_bc"]["CQL"]["outcome"] == "loses to" and v["d3rlpy_vs_bc"]["IQL"]["outcome"] == "ties"

    iql_beats = _rows("d3rlpy", "IQL", {0: [70.0, 81.0, 90.0], 1: [61.0, 70.0, 80.0]})
    ours_bc = _rows("higoc", "BC", {0: [60.0, 70.0, 80.0], 1: [50.0, 60.0, 70.0]})
    ours_iql = _rows("higoc", "IQL", {0: [50.0, 71.0, 60.0], 1: [40.0, 61.0, 50.0]})
    v = verdict("roundabout", "medium", bc + iql_beats + ours_bc + ours_iql, 0.0, 100.0)
    assert v["d3rlpy_beating_bc"] == ["IQL"] and "our learners are why" in v["line"]
    v = verdict("roundabout", "medium", bc + iql_beats, 0.0, 100.0)
    assert "run ours" in v["line"]

    (line,) = [s for s in summary_rows(bc) if s["learner"] == "BC"]
    assert line["ns_mean"] == pytest.approx(65.0) and line["ns_std"] == pytest.approx(np.std([70.0, 60.0], ddof=1))


def test_merging_refuses_another_budget() -> None:
    settings = {"task": "roundabout", "behaviour": "scripted", "preset": "standard", "steps": 5000}
    rows = _rows("d3rlpy", "BC", {0: [1.0, 2.0]})
    datasets: dict[str, dict[str, Any]] = {}
    earlier = {
        "settings": settings,
        "datasets": {"roundabout expert": {}},
        "rows": _rows("d3rlpy", "BC", {0: [9.0], 1: [3.0]}),
    }
    merge_results(earlier, settings, datasets, rows)
    assert [r["seed"] for r in rows] == [0, 1] and rows[0]["returns"] == [1.0, 2.0]  # this run's seed 0 kept
    assert list(datasets) == ["roundabout expert"]
    with pytest.raises(ValueError, match="steps"):
        merge_results({**earlier, "settings": {**settings, "steps": 100}}, settings, datasets, rows)
