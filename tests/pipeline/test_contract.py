"""Contract of every algorithm through the real pipeline on a real (small) pointmaze dataset:
fit a few steps, save, load, act; same actions after load. Plus divergence and artifact checks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from higoc import pipeline
from higoc.algos.cql import cql_checkpoint, cql_from_checkpoint, make_cql_nets
from higoc.algos.nets import Normalizer
from higoc.config import ExperimentConfig
from higoc.data.datasets import load_dataset
from higoc.envs.evaluation import normalized_score
from higoc.pipeline import learners as pipeline_learners

torch.set_num_threads(1)

TASK = "pointmaze-umaze"
VARIANTS = {
    "higoc-cvae": {"algo": "higoc", "goal_model": "cvae"},
    "higoc-vae": {"algo": "higoc", "goal_model": "vae"},
    "higoc-no-noise": {"algo": "higoc", "goal_noise_prob": 0.0},
    "cql": {"algo": "cql"},
    "iris": {"algo": "iris"},
    "iris-bcq": {"algo": "iris", "policy": {"steps": 12, "metrics_every": 5, "iris_value": "bcq"}},
    "bc": {"algo": "bc"},
    "gcbc": {"algo": "gcbc"},
    "iql": {"algo": "iql"},
    "higoc-iql": {"algo": "higoc", "policy": {"steps": 12, "metrics_every": 5, "low_level": "iql"}},
    "higoc-curve": {"algo": "higoc", "policy": {"steps": 12, "metrics_every": 5, "eval_every": 6, "eval_episodes": 1}},
}
# CQL-Lagrange and reward scaling on each CQL-family critic: flat, goal-conditioned, IRIS's task value
_LAGRANGE = {"steps": 12, "metrics_every": 5, "cql_target_gap": -50.0, "reward_scale": 4.0, "reward_shift": 2.0}
VARIANTS.update({f"{algo}-lagrange": {"algo": algo, "policy": _LAGRANGE} for algo in ("cql", "higoc", "iris")})


def _cfg(**kw: object) -> ExperimentConfig:
    base: dict[str, object] = {
        "task": TASK,
        "preset": "smoke",
        "seed": 0,
        "evaluation": {"episodes": 1},
        "policy": {"steps": 12, "metrics_every": 5},
        "goal_model_train": {"steps": 12},
    }
    base.update(kw)
    return ExperimentConfig.model_validate(base)


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "dataset.npz"
    meta = pipeline.build_dataset(_cfg(), path)
    assert meta["task"] == TASK and meta["episodes"] == _cfg().data.episodes  # type: ignore[union-attr]
    pipeline.check_artifact("dataset", path)
    return path


def _rollout_actions(agent: object, observations: np.ndarray) -> np.ndarray:
    agent.reset(observations[0])  # type: ignore[attr-defined]
    return np.stack([agent.act(o) for o in observations])  # type: ignore[attr-defined]


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_fit_save_load_act(variant: str, dataset_path: Path, tmp_path: Path) -> None:
    cfg = _cfg(**VARIANTS[variant])
    metrics: list[tuple[str, int, float]] = []

    def sink(name: str, step: int, value: float) -> None:
        metrics.append((name, step, value))

    gm_path = None
    if cfg.goal_model_key() is not None:
        gm_path = tmp_path / "goal_model.pt"
        pipeline.build_goal_model(cfg, dataset_path, gm_path, sink)
        pipeline.check_artifact("goal_model", gm_path)
        assert {n for n, _, _ in metrics} >= {"goal_model/loss", "goal_model/kl", "goal_model/recon"}
    pol_path = tmp_path / "policy.pt"
    pipeline.build_policy(cfg, dataset_path, gm_path if cfg.policy_reads_goal_model else None, pol_path, sink)
    pipeline.check_artifact("policy", pol_path)
    names = {n for n, _, _ in metrics}
    imitation = cfg.algo in ("bc", "gcbc")
    first = "bc/loss" if imitation else "critic/td_loss"
    bcq = cfg.policy.iris_value == "bcq"  # type: ignore[union-attr]
    iql = cfg.algo == "iql" or cfg.policy.low_level == "iql"  # type: ignore[union-attr]
    if imitation:
        assert "critic/td_loss" not in names
    elif iql:
        assert {"critic/td_loss", "value/loss", "value/v", "actor/loss", "actor/weight", "actor/entropy"} <= names
        assert "critic/cql_gap" not in names
        loaded_iql = pipeline.load_policy(pol_path)
        assert loaded_iql.cql is None and loaded_iql.iql is not None
        # HiGoC's IQL low level is goal-conditioned on [s, g - s, k / N], flat IQL is not
        assert loaded_iql.iql.spec.goal_conditioned is (cfg.algo == "higoc")
    elif bcq:
        assert {"vae/loss", "vae/kl", "critic/td_loss", "critic/q_data", "actor/loss", "actor/perturbation"} <= names
        assert "critic/cql_gap" not in names
        loaded = pipeline.load_policy(pol_path)
        assert loaded.cql is None and loaded.bcq is not None and loaded.gcbc is not None
    else:
        assert {"critic/td_loss", "critic/cql_gap", "critic/cql_alpha", "actor/entropy", "actor/alpha"} <= names
        lagrange = cfg.policy.cql_target_gap is not None  # type: ignore[union-attr]
        assert ("critic/cql_dual_loss" in names) is lagrange
        dual = pipeline.load_policy(pol_path).cql.log_alpha_prime.detach()  # type: ignore[union-attr]
        # the gap sits far above tau = -50: alpha' grows every step and the checkpoint keeps it
        assert (float(dual) > 0) is lagrange and (float(dual) == 0) is not lagrange
    if cfg.algo == "iris":
        assert "gcbc/loss" in names
    steps = sorted({s for n, s, _ in metrics if n == first})
    assert steps == [5, 10, 12]  # every metrics_every steps and at the end
    assert all(np.isfinite(v) for _, _, v in metrics)
    curve_steps = sorted({s for n, s, _ in metrics if n == "curve/normalized_score"})
    assert curve_steps == ([6, 12] if cfg.policy.eval_every else [])  # type: ignore[union-attr]
    # weights_only loading is the contract; the checkpoint says which code trained its critic
    ckpt = torch.load(pol_path, weights_only=True)
    if cfg.algo in ("higoc", "cql", "iris") and not (bcq or iql):  # the learners with a CQL critic
        critic = pipeline.load_policy(pol_path).cql.critic  # type: ignore[union-attr]
        assert ckpt["critic_path"] == pipeline.critic_path(cfg.policy.compute_dtype, critic, 2)  # type: ignore[union-attr]
        assert ckpt["critic_path"].startswith(cfg.policy.compute_dtype)  # type: ignore[union-attr]

    obs = np.random.default_rng(0).normal(size=(9, 6)).astype(np.float32)
    a1 = _rollout_actions(pipeline.load_agent(cfg, gm_path, pol_path), obs)
    a2 = _rollout_actions(pipeline.load_agent(cfg, gm_path, pol_path), obs)
    assert a1.shape == (9, 2) and np.all(np.abs(a1) <= 1.0)
    np.testing.assert_array_equal(a1, a2)

    result = pipeline.run_evaluation(cfg, dataset_path, gm_path, pol_path, sink)
    assert result["episodes"] == 1 and np.isfinite(result["mean_return"])
    # the result names what its normalized score is relative to (the service's tables print it)
    refs = result["references"]
    assert refs == load_dataset(dataset_path).meta.references() and refs["relative_to"] == "expert"
    assert refs["task"] == TASK and "BFS waypoint follower" in refs["expert"]
    ns = normalized_score(result["mean_return"], refs["random_return"], refs["expert_return"])
    assert result["normalized_score"] == pytest.approx(ns)
    names = {n for n, _, _ in metrics}
    assert {"eval/normalized_score", "eval/success_rate"} <= names
    if cfg.algo == "higoc":
        assert {"planner/plans", "planner/mean_plan_ms"} <= names


def test_checkpoint_round_trip_keeps_actions(tmp_path: Path) -> None:
    cfg = _cfg()
    nets = make_cql_nets(6, 2, cfg.policy, True, 4, Normalizer(6, np.ones(6), 2 * np.ones(6)))  # type: ignore[arg-type]
    torch.save(cql_checkpoint(nets), tmp_path / "c.pt")
    loaded = cql_from_checkpoint(torch.load(tmp_path / "c.pt", weights_only=True))
    obs, goals = torch.randn(5, 6), torch.randn(5, 6)
    k = torch.tensor([1.0, 2.0, 3.0, 4.0, 4.0])
    assert torch.equal(nets.act_mean(obs, goals, k), loaded.act_mean(obs, goals, k))
    assert torch.equal(loaded.normalizer.std, torch.full((6,), 2.0))


def test_poisoned_training_stops_with_diverged(dataset_path: Path, tmp_path: Path) -> None:
    cfg = _cfg(algo="cql", policy={"steps": 50, "critic_lr": 1e12, "actor_lr": 1e12, "metrics_every": 5})
    out = tmp_path / "policy.pt"
    with pytest.raises(pipeline.Diverged, match=r"^diverged at step \d+$"):
        pipeline.build_policy(cfg, dataset_path, None, out, None)
    assert not out.exists()  # no artifact, so no score


def test_check_artifact_refuses_broken_files(tmp_path: Path) -> None:
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(pipeline.ArtifactError, match="policy artifact"):
        pipeline.check_artifact("policy", bad)
    with pytest.raises(pipeline.ArtifactError, match="missing"):
        pipeline.check_artifact("goal_model", tmp_path / "nope.pt")
    with pytest.raises(ValueError, match="kind"):
        pipeline.check_artifact("weights", bad)


def test_perturb_scale_script_measures_a_trained_goal_model(dataset_path: Path, tmp_path: Path) -> None:
    cfg = _cfg()
    gm_path = tmp_path / "goal_model.pt"
    pipeline.build_goal_model(cfg, dataset_path, gm_path, None)
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "bench.perturb_scale",
            "--dataset",
            str(dataset_path),
            "--goal-model",
            str(gm_path),
            "--task",
            TASK,
            "--goal-period",
            str(cfg.goal_period),
            "--pairs",
            "64",
        ],
        cwd=repo,
        env={**os.environ, "PYTHONPATH": str(repo)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["pairs"] == 64 and out["perturb_scale"] > 0
    # the perturbation moves goals (eps is never all zero) and every distance is finite
    assert out["perturbed_median"] > 0 and out["segment_median"] > 0
    assert all(np.isfinite(v) for v in out.values())


def test_loading_artifacts_leaves_the_default_generator_alone(dataset_path: Path, tmp_path: Path) -> None:
    # a higoc policy with eta > 0 loads the goal model before initialising its networks: that
    # load must not move torch's generator, or eta = 0 and eta > 0 start from other weights
    cfg = _cfg(**VARIANTS["higoc-cvae"])
    gm_path = tmp_path / "goal_model.pt"
    pipeline.build_goal_model(cfg, dataset_path, gm_path, None)
    pol_path = tmp_path / "policy.pt"
    pipeline.build_policy(cfg, dataset_path, gm_path, pol_path, None)
    torch.manual_seed(123)
    expected = torch.rand(4)
    torch.manual_seed(123)
    pipeline.load_goal_model(gm_path)
    pipeline.load_policy(pol_path)
    assert torch.equal(torch.rand(4), expected)


def test_goal_noise_variants_of_one_seed_start_from_the_same_policy_weights(dataset_path: Path) -> None:
    # the initial networks of build_policy, for eta = 0 and eta > 0 at one seed: equal
    from higoc.algos import cql

    captured: list[dict[str, torch.Tensor]] = []
    original = cql.CQLTrainer.__init__

    def capture(self: cql.CQLTrainer, nets: cql.CQLNets, settings: object, seed: int) -> None:
        captured.append({k: v.clone() for k, v in nets.state_dict().items()})
        original(self, nets, settings, seed)  # type: ignore[arg-type]

    gm_path = dataset_path.parent / "goal_model_for_init.pt"
    pipeline.build_goal_model(_cfg(**VARIANTS["higoc-cvae"]), dataset_path, gm_path, None)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline_learners, "CQLTrainer", type("T", (cql.CQLTrainer,), {"__init__": capture}))
        for variant, gm in (("higoc-no-noise", None), ("higoc-cvae", gm_path)):
            pipeline.build_policy(
                _cfg(**VARIANTS[variant]), dataset_path, gm, dataset_path.parent / f"{variant}.pt", None
            )
    assert len(captured) == 2 and captured[0].keys() == captured[1].keys()
    assert all(torch.equal(captured[0][k], captured[1][k]) for k in captured[0])


def test_undirected_maze_data_builds_from_the_config_and_trains(tmp_path: Path) -> None:
    cfg = _cfg(algo="higoc", data={"behaviour": "diverse", "episodes": 2})
    assert cfg.dataset_key() != _cfg(algo="higoc").dataset_key()
    path = tmp_path / "diverse.npz"
    meta = pipeline.build_dataset(cfg, path)
    pipeline.check_artifact("dataset", path)
    assert meta["behaviour_source"] == "diverse" and meta["transitions"] == 2000
    assert meta["start_near_start_fraction"] == 0.0
    # the learners read long episodes that end only in timeouts
    gm_path = tmp_path / "goal_model.pt"
    pipeline.build_goal_model(cfg, path, gm_path)
    for algo_cfg, gm in ((cfg, gm_path), (_cfg(algo="cql", data={"behaviour": "diverse", "episodes": 2}), None)):
        pol_path = tmp_path / f"{algo_cfg.algo}.pt"
        pipeline.build_policy(algo_cfg, path, gm, pol_path)
        result = pipeline.run_evaluation(algo_cfg, path, gm, pol_path)
        assert result["episodes"] == 1 and np.isfinite(result["normalized_score"])
