"""The policy stage for several seeds at once (higoc.pipeline.batched) against each seed's
stage alone (higoc.pipeline.build_policy), through the real pipeline on a real pointmaze
dataset: in fp32 every member's checkpoint holds the weights the seed trains alone (float
rounding apart), its metrics and learning curve are the same, and a member that diverges fails
alone. Members may share a seed (HiGoC beside HiGoC-no-noise, a CVAE beside a VAE goal model):
each still writes what it writes alone. Also which configs train stacked, and that no batch
Table I's sweep can be cut into is refused."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from higoc import pipeline
from higoc.config import ExperimentConfig
from higoc.errors import Diverged
from higoc.pipeline.batched import batch_key, build_policies, check_batch
from service.sweeps import expand

REPO = Path(__file__).resolve().parents[2]

torch.set_num_threads(1)

TASK = "pointmaze-umaze"
SEEDS = (0, 1, 2)


def _cfg(seed: int, **kw: Any) -> ExperimentConfig:
    base: dict[str, Any] = {
        "task": TASK,
        "preset": "smoke",
        "seed": seed,
        "evaluation": {"episodes": 1},
        "policy": {"steps": 12, "metrics_every": 4},
        "goal_model_train": {"steps": 12},
    }
    for k, v in kw.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            base[k] = {**base[k], **v}
        else:
            base[k] = v
    return ExperimentConfig.model_validate(base)


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "dataset.npz"
    pipeline.build_dataset(_cfg(0), path)
    return path


def _state(path: Path) -> dict[str, torch.Tensor]:
    ckpt = torch.load(path, weights_only=True)
    out = {}
    for entry in ("cql", "gcbc", "bc", "iql"):
        if entry in ckpt:
            out.update({f"{entry}.{k}": v for k, v in ckpt[entry]["state_dict"].items()})
    return out


VARIANTS: dict[str, dict[str, Any]] = {
    "cql": {"algo": "cql"},
    "higoc": {"algo": "higoc"},
    "higoc-curve": {"algo": "higoc", "policy": {"eval_every": 6, "eval_episodes": 1}},
    "iris": {"algo": "iris"},
    "bc": {"algo": "bc", "policy": {"eval_every": 6, "eval_episodes": 1}},
    "gcbc": {"algo": "gcbc", "policy": {"eval_every": 6, "eval_episodes": 1}},
    "iql": {"algo": "iql", "policy": {"eval_every": 6, "eval_episodes": 1}},
    "cql-lagrange": {"algo": "cql", "policy": {"cql_target_gap": -50.0, "reward_scale": 4.0, "reward_shift": 2.0}},
}


def _goal_models(cfgs: list[ExperimentConfig], dataset_path: Path, tmp_path: Path) -> list[Path | None]:
    """Each config's goal model where its policy stage reads one, built once per goal-model key."""
    gms: list[Path | None] = []
    for c in cfgs:
        if c.policy_reads_goal_model:
            p = tmp_path / f"gm-{c.goal_model_key()}.pt"
            if not p.exists():
                pipeline.build_goal_model(c, dataset_path, p)
            gms.append(p)
        else:
            gms.append(None)
    return gms


def _assert_members_as_alone(
    cfgs: list[ExperimentConfig], gms: list[Path | None], dataset_path: Path, tmp_path: Path
) -> list[Path]:
    """build_policies over ``cfgs``: every member's checkpoint, metrics and curve those of its
    config trained alone; returns the members' checkpoints."""
    together: list[list[tuple[str, int, float]]] = [[] for _ in cfgs]
    outs = [tmp_path / f"together-{k}.pt" for k in range(len(cfgs))]
    sinks = [lambda n, s, v, k=k: together[k].append((n, s, v)) for k in range(len(cfgs))]
    outcomes = build_policies(cfgs, dataset_path, gms, outs, sinks)
    assert outcomes == [None] * len(cfgs)
    for k, c in enumerate(cfgs):
        alone: list[tuple[str, int, float]] = []
        p = tmp_path / f"alone-{k}.pt"
        pipeline.build_policy(c, dataset_path, gms[k], p, lambda n, s, v, alone=alone: alone.append((n, s, v)))
        pipeline.check_artifact("policy", outs[k])
        a, b = _state(p), _state(outs[k])
        assert a.keys() == b.keys()
        worst = max(float((a[n] - b[n]).abs().max()) for n in a)
        assert worst < 1e-4, f"member {k} (seed {c.seed}): largest weight difference {worst}"
        assert [(n, s) for n, s, _ in together[k]] == [(n, s) for n, s, _ in alone]
        np.testing.assert_allclose([v for *_, v in together[k]], [v for *_, v in alone], rtol=1e-3, atol=1e-4)
        if c.policy is not None and c.policy.eval_every > 0:
            assert any(n.startswith("curve/") for n, _, _ in alone)
        assert torch.load(outs[k], weights_only=True)["policy_key"] == c.policy_key()
    return outs


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_members_write_what_each_seed_writes_alone(variant: str, dataset_path: Path, tmp_path: Path) -> None:
    cfgs = [_cfg(seed, **VARIANTS[variant]) for seed in SEEDS]
    assert len({batch_key(c) for c in cfgs}) == 1 and batch_key(cfgs[0]) is not None
    outs = _assert_members_as_alone(cfgs, _goal_models(cfgs, dataset_path, tmp_path), dataset_path, tmp_path)
    # the members are different policies
    s0, s1 = _state(outs[0]), _state(outs[1])
    assert max(float((s0[n] - s1[n]).abs().max()) for n in s0) > 1e-3


def test_members_sharing_a_seed_write_what_each_writes_alone(dataset_path: Path, tmp_path: Path) -> None:
    """Issue 33: goal_model [cvae, vae] x seed with a learning curve, and Table I's HiGoC beside
    HiGoC-no-noise, are one batch key with two members per seed. Each member still writes its
    own artifact, metrics and curve, as alone; the members of one seed start alike and part."""
    curve = {"policy": {"eval_every": 6, "eval_episodes": 1}}
    cfgs = [
        _cfg(0, algo="higoc", goal_model="cvae", **curve),
        _cfg(0, algo="higoc", goal_model="vae", **curve),
        _cfg(0, algo="higoc", goal_noise_prob=0.0, **curve),
        _cfg(1, algo="higoc", goal_model="vae", **curve),
    ]
    assert len({batch_key(c) for c in cfgs}) == 1 and batch_key(cfgs[0]) is not None
    assert len({c.policy_key() for c in cfgs}) == len(cfgs) and check_batch(cfgs)
    outs = _assert_members_as_alone(cfgs, _goal_models(cfgs, dataset_path, tmp_path), dataset_path, tmp_path)
    states = [_state(o) for o in outs]
    for k in (1, 2):  # another goal model, no goal noise: another policy of the same seed
        assert max(float((states[0][n] - states[k][n]).abs().max()) for n in states[0]) > 1e-6


def test_diverged_members_fail_at_the_step_they_fail_alone(dataset_path: Path, tmp_path: Path) -> None:
    """An explosive critic learning rate: each member's outcome is Diverged at the step its seed
    diverges alone, and writes no artifact (one member failing while the others go on is
    tests/algos/test_stacked.py's). Configs one knob apart are refused as one batch."""
    good = _cfg(0, algo="cql")
    cfgs = [_cfg(seed, algo="cql", policy={"critic_lr": 1e6, "steps": 40}) for seed in SEEDS]
    assert batch_key(cfgs[0]) != batch_key(good)
    with pytest.raises(ValueError, match="policy batch key"):
        build_policies([good, cfgs[1]], dataset_path, [None, None], [tmp_path / "a.pt", tmp_path / "b.pt"])
    outs = [tmp_path / f"m{s}.pt" for s in SEEDS]
    outcomes = build_policies(cfgs, dataset_path, [None] * 3, outs)
    for c, out, res in zip(cfgs, outs, outcomes, strict=True):
        with pytest.raises(Diverged) as alone:
            pipeline.build_policy(c, dataset_path, None, tmp_path / f"alone{c.seed}.pt")
        assert isinstance(res, Diverged) and res.step == alone.value.step and not out.exists()


def test_bf16_and_bcq_configs_train_alone(dataset_path: Path) -> None:
    assert batch_key(_cfg(0, algo="iris", policy={"iris_value": "bcq"})) is None
    # HiGoC with its IQL low level trains alone: the stacked HiGoC learns goal-conditioned CQL
    assert batch_key(_cfg(0, algo="higoc", policy={"low_level": "iql"})) is None
    assert batch_key(_cfg(0, algo="cql", policy={"compute_dtype": "bfloat16"})) is None
    assert batch_key(_cfg(0, algo="cql")) == batch_key(_cfg(5, algo="cql"))
    assert batch_key(_cfg(0, algo="cql")) != batch_key(_cfg(0, algo="bc"))
    # per-member knobs keep one batch: beta, goal noise, the horizon of the curve's planner
    h = _cfg(0, algo="higoc")
    assert batch_key(h) == batch_key(_cfg(3, algo="higoc", beta=0.5, goal_noise_prob=0.0, horizon=3))
    assert batch_key(h) != batch_key(_cfg(0, algo="higoc", goal_period=2))


def test_no_batch_of_table_one_is_refused() -> None:
    """Table I's sweep (examples/sweeps/table1-sac.json): HiGoC and HiGoC-no-noise (eta = 0)
    share seeds, datasets and N = 4, so their batch key holds two policies of each seed (HiGoC
    with N = 20 has a batch key of its own: another goal period). The
    dispatcher cuts its batches from one batch key's distinct policy keys; `check_batch` holds
    for every part of a batch that passes, so a whole batch key passing means every batch it
    can be cut into passes. (Before, members sharing a seed were refused.)"""
    raw = json.loads((REPO / "examples" / "sweeps" / "table1-sac.json").read_text())
    by_batch: dict[str, dict[str, ExperimentConfig]] = defaultdict(dict)
    for cell in expand(raw["base"], raw["grid"], max_runs=10_000):
        cfg = cell.config
        bkey = batch_key(cfg)
        if bkey is not None:
            by_batch[bkey].setdefault(cfg.policy_key(), cfg)
    shared = 0
    for members in by_batch.values():
        cfgs = list(members.values())
        seeds = [c.seed for c in cfgs]
        shared += len(seeds) - len(set(seeds))
        assert check_batch(cfgs) == (len(cfgs) > 1)
    assert shared > 0  # members of one seed share batch keys: the case that used to be refused
    # two configs of one policy stage in one batch would write one artifact twice: refused
    cfg = next(iter(next(iter(by_batch.values())).values()))
    with pytest.raises(ValueError, match="distinct policy stages"):
        check_batch([cfg, cfg])
