"""SAC behaviour policies (higoc.algos.sac, higoc.pipeline.behaviour): the checkpoint rules on
hand-written curves, the soft TD loss against its equation, and a sac dataset built end to end
through build_dataset on the real roundabout, its SAC run cached and shared."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from higoc.algos.cql import TrainBatch
from higoc.algos.sac import REFERENCE_PATH, make_sac_nets, sac_critic_loss, select_expert, select_medium, train_sac
from higoc.config import ExperimentConfig, SACSettings
from higoc.data.datasets import load_dataset
from higoc.kernels import sac_update_paths
from higoc.kernels.native import cpu_flags
from higoc.pipeline import build_dataset
from higoc.pipeline.behaviour import behaviour_path

torch.set_num_threads(1)


# -- the rules -----------------------------------------------------------------------------


def test_expert_is_the_best_of_the_last_window_and_flattening_is_judged_on_the_span() -> None:
    # checkpoint 0 (untrained) is high by chance: never the expert while trained ones exist
    returns = [90.0, 20.0, 40.0, 60.0, 75.0, 80.0, 79.0, 81.0, 78.0]
    expert, converged = select_expert(returns, window=3, tolerance=0.05, random_return=20.0)
    assert expert == 7  # 81.0 among the last three (79, 81, 78)
    # last three mean 79.33 vs previous three 71.67: +7.67 > 0.05 * (81 - 20) = 3.05
    assert not converged
    expert, converged = select_expert(returns, window=3, tolerance=0.15, random_return=20.0)
    assert expert == 7 and converged  # 7.67 < 0.15 * 61 = 9.15
    # fewer than 2M trained checkpoints: never flattened; the expert is still the best of the last M
    assert select_expert([20.0, 30.0, 50.0, 40.0], window=3, tolerance=1.0, random_return=20.0) == (2, False)
    # a curve that falls at the end has flattened (the last window is no better)
    assert select_expert([0, 10, 50, 60, 55, 40, 30, 35], window=3, tolerance=0.0, random_return=0.0) == (5, True)


def test_medium_is_the_earliest_checkpoint_in_the_band_around_halfway() -> None:
    # random 20, expert 80: halfway 50, band 0.15 -> [41, 59]
    returns = [45.0, 30.0, 42.0, 55.0, 70.0, 80.0]
    # checkpoint 0 (45, in band) is the untrained actor: not an early-stopped policy
    assert select_medium(returns, expert=5, random_return=20.0, expert_return=80.0, band=0.15) == (2, True)
    # a narrower band [47, 53]: none inside; the closest to halfway is 55 (distance 5 vs 8)
    assert select_medium(returns, expert=5, random_return=20.0, expert_return=80.0, band=0.05) == (3, False)
    # only checkpoints up to the expert count: a later one in the band is not the medium
    late = [20.0, 30.0, 80.0, 70.0, 50.0]
    assert select_medium(late, expert=2, random_return=20.0, expert_return=80.0, band=0.15) == (1, False)
    # negative returns (a maze's -1 per step): halfway between -300 and -100 is -200
    maze = [-300.0, -290.0, -210.0, -150.0, -100.0]
    assert select_medium(maze, expert=4, random_return=-300.0, expert_return=-100.0, band=0.1) == (2, True)


def test_sac_critic_loss_is_the_soft_td_error_of_its_equation() -> None:
    settings = SACSettings(env_steps=10, warmup_steps=1, checkpoint_every=10, checkpoint_episodes=1, hidden_dim=16)
    torch.manual_seed(0)
    nets = make_sac_nets(3, 2, settings)
    rng = np.random.default_rng(0)
    batch = TrainBatch.from_numpy(
        rng.normal(size=(5, 3)), rng.uniform(-1, 1, (5, 2)), rng.normal(size=(5, 3)), rng.normal(size=5), np.eye(5)[1]
    )
    loss, _ = sac_critic_loss(batch, nets, 0.9, torch.Generator().manual_seed(3))
    # the same target by hand, with the same draw of a' ~ pi(. | s')
    a_next, logp = nets.actor.sample(batch.next_observations, 1, torch.Generator().manual_seed(3))
    with torch.no_grad():
        q_next = torch.minimum(*nets.target_critic(batch.next_observations, a_next)[:, :, 0])  # (B,)
        y = batch.rewards + 0.9 * (1 - batch.dones) * (q_next - math.exp(0.0) * logp[:, 0])
        q = nets.critic(batch.observations, batch.actions.unsqueeze(1))[:, :, 0]  # (E, B)
        expected = 0.5 * ((q - y) ** 2).mean()
    assert torch.allclose(loss, expected, atol=1e-6)


# -- a sac dataset through the pipeline ------------------------------------------------------

_TINY_SAC = {
    "env_steps": 600,
    "warmup_steps": 200,
    "hidden_dim": 32,
    "batch_size": 64,
    "checkpoint_every": 200,
    "checkpoint_episodes": 2,
}


def _cfg(quality: str, **sac: object) -> ExperimentConfig:
    return ExperimentConfig(
        task="roundabout",
        algo="bc",
        preset="smoke",
        quality=quality,  # type: ignore[arg-type]
        data={"behaviour": "sac", "episodes": 3, "reference_episodes": 2, "sac": {**_TINY_SAC, **sac}},
    )


def test_sac_datasets_share_one_cached_run_and_medium_replay_is_its_buffer(tmp_path: Path) -> None:
    artifacts = tmp_path / "artifacts"
    expert_cfg, medium_cfg, replay_cfg = _cfg("expert"), _cfg("medium"), _cfg("medium-replay")
    assert expert_cfg.behaviour_key() == medium_cfg.behaviour_key() == replay_cfg.behaviour_key()
    run_file = behaviour_path(expert_cfg, artifacts / "dataset" / "x.npz")
    assert run_file == artifacts / "behaviour" / f"{expert_cfg.behaviour_key()}.pt"

    meta = build_dataset(expert_cfg, artifacts / "dataset" / f"{expert_cfg.dataset_key()}.npz")
    assert run_file.is_file()
    stat = run_file.stat()
    run = torch.load(run_file, weights_only=True)
    curve = run["curve"]
    assert [p["env_steps"] for p in curve] == [0, 200, 400, 600]
    assert run["buffer"]["observations"].shape == (600, 35)

    src = meta["source"]
    assert src["kind"] == "sac" and src["run_key"] == expert_cfg.behaviour_key()
    # the expert rule on this curve (best of the last 3 trained checkpoints)
    best = max(range(1, 4), key=lambda i: (curve[i]["mean_return"], -i))
    assert src["env_steps"] == src["expert_env_steps"] == curve[best]["env_steps"]
    assert src["checkpoint_return"] == curve[best]["mean_return"]
    assert meta["episodes"] == 3 and meta["behaviour"].startswith("SAC stochastic policy at")

    # the other qualities reuse the run: the file is not rewritten
    medium = build_dataset(medium_cfg, artifacts / "dataset" / f"{medium_cfg.dataset_key()}.npz")
    replay_path = artifacts / "dataset" / f"{replay_cfg.dataset_key()}.npz"
    replay = build_dataset(replay_cfg, replay_path)
    after = run_file.stat()
    assert (after.st_mtime_ns, after.st_ino, after.st_size) == (stat.st_mtime_ns, stat.st_ino, stat.st_size)
    # NS = 100 is the SAC expert on the reference episodes, whichever quality
    assert medium["expert_return"] == replay["expert_return"] == meta["expert_return"]
    assert medium["random_return"] == meta["random_return"]
    assert medium["source"]["env_steps"] == medium["source"]["medium_env_steps"] <= src["expert_env_steps"]

    # medium-replay: every env step up to the medium checkpoint, warm-up included, in order
    ds = load_dataset(replay_path)
    steps = replay["source"]["medium_env_steps"]
    assert ds.num_transitions == replay["transitions"] == steps
    buffer_obs = run["buffer"]["observations"].numpy()
    np.testing.assert_array_equal(ds.observations, buffer_obs[:steps])
    assert ds.timeouts[-1] or ds.terminals[-1]

    # other rules pick checkpoints of the same run: a new dataset key, the same run key
    other = _cfg("medium", medium_band=0.5)
    assert other.behaviour_key() == medium_cfg.behaviour_key()
    assert other.dataset_key() != medium_cfg.dataset_key()


def test_stop_when_flat_ends_the_run_at_the_first_flattened_checkpoint_and_only_then() -> None:
    # the same run to its budget and stopped by the rule: one curve up to the stop, one buffer
    # prefix, and the stop at the first checkpoint whose curve so far the rule calls flattened
    rule = {"expert_window": 1, "expert_tolerance": 1.0}
    full = train_sac("roundabout", SACSettings(**{**_TINY_SAC, "checkpoint_every": 100, **rule}), seed=3)
    stopped = train_sac(
        "roundabout", SACSettings(**{**_TINY_SAC, "checkpoint_every": 100, **rule, "stop_when_flat": True}), seed=3
    )
    returns = [p["mean_return"] for p in full["curve"]]
    flat_at = [k for k in range(1, len(returns)) if select_expert(returns[: k + 1], 1, 1.0, full["random_return"])[1]]
    assert flat_at and flat_at[0] * 100 < 600, (returns, full["random_return"])  # it stops early here
    k = flat_at[0]
    assert full["stopped_flat"] is None
    assert stopped["stopped_flat"] == stopped["curve"][-1]["env_steps"] == 100 * k

    def no_clock(curve: list[dict[str, float]]) -> list[dict[str, float]]:
        return [{n: v for n, v in p.items() if n != "wall_s"} for p in curve]

    assert no_clock(stopped["curve"]) == no_clock(full["curve"][: k + 1])
    rows = stopped["buffer"]["observations"].shape[0]
    assert rows == 100 * k
    torch.testing.assert_close(stopped["buffer"]["observations"], full["buffer"]["observations"][:rows])
    # the rule's fields are the run's own then: another tolerance is another run
    off, on = _cfg("expert", **rule), _cfg("expert", **rule, stop_when_flat=True)
    assert off.behaviour_key() == _cfg("expert").behaviour_key()  # default: the key of every earlier run
    assert on.behaviour_key() != off.behaviour_key()
    assert (
        _cfg("expert", expert_window=1, expert_tolerance=0.5, stop_when_flat=True).behaviour_key() != on.behaviour_key()
    )
    assert _cfg("expert", **rule, stop_when_flat=True, medium_band=0.3).behaviour_key() == on.behaviour_key()


def test_sac_settings_mean_nothing_for_scripted_data() -> None:
    with pytest.raises(ValueError, match="data.sac"):
        ExperimentConfig(task="roundabout", algo="bc", data={"sac": _TINY_SAC})
    cfg = ExperimentConfig(task="roundabout", algo="bc", data={"behaviour": "sac"})
    assert cfg.data is not None and cfg.data.sac is not None and cfg.data.sac.env_steps > 0
    scripted = ExperimentConfig(task="roundabout", algo="bc")
    assert scripted.behaviour_key() is None
    with pytest.raises(ValueError, match="warmup_steps"):
        _cfg("expert", warmup_steps=600)


# the learning checks' run: 6,000 env steps on roundabout, checkpoints every 2,000 on 5 episodes
LEARNING_RUN = SACSettings(
    env_steps=6000,
    warmup_steps=500,
    hidden_dim=128,
    batch_size=128,
    lr=3e-4,
    discount=0.99,
    checkpoint_every=2000,
    checkpoint_episodes=5,
)


@pytest.mark.slow  # about 90 s of one core
def test_sac_learns_to_drive_the_roundabout_longer_than_the_random_policy() -> None:
    # measured on the reward of task version 2 (speed pays; one core, AVX2): the deterministic
    # return at 2,000 / 4,000 / 6,000 env steps is 14.0 / 31.6 / 29.3 for seed 0 (15.5-25.8,
    # 20.9-28.3 and 21.4-23.3 over seeds 1-2), the untrained actor 17.7 and the random policy
    # 13.6 on the same checkpoint episodes: margins of 11.5-15.6 against the asserted 8
    settings = LEARNING_RUN
    run = train_sac("roundabout", settings, seed=0)
    untrained, final = run["curve"][0]["mean_return"], run["curve"][-1]["mean_return"]
    assert final > run["random_return"] + 8.0, (final, run["random_return"])
    assert final > untrained + 8.0, (final, untrained)


@pytest.mark.slow  # about 70 s of one core, both paths
@pytest.mark.skipif(not {"avx2", "fma"} <= cpu_flags(), reason="the CPU lacks AVX2 and FMA")
def test_the_fused_update_learns_as_the_pytorch_update_does() -> None:
    # the run above on both update paths (higoc.kernels.sac_fp32 and SACTrainer's PyTorch update):
    # they part at the first update by rounding, so their curves are two samples of one
    # learner's. Measured (task version 2, one core, AVX2), returns at 2,000 / 4,000 / 6,000 env
    # steps, seed 0: fused 12.5 / 28.1 / 22.8, PyTorch 14.0 / 31.6 / 29.3 (random 13.6); seed 1:
    # fused 14.1 / 22.2 / 25.3 (random 9.0). The mean of the last two checkpoints: fused 25.4
    # against PyTorch 30.4 at seed 0, apart by less than the PyTorch runs' own spread over seeds
    # (21.2-30.4), and 11.8 above the random policy; asserted: within 8 of each other, and 8 above
    settings = LEARNING_RUN
    fused = train_sac("roundabout", settings, seed=0, paths=sac_update_paths())
    ref = train_sac("roundabout", settings, seed=0)
    assert fused["update_path"].startswith("float32, fused sac (") and ref["update_path"] == REFERENCE_PATH

    def late(run: dict[str, Any]) -> float:
        return float(np.mean([p["mean_return"] for p in run["curve"][-2:]]))

    assert fused["random_return"] == ref["random_return"]  # the same checkpoint episodes
    assert late(fused) > fused["random_return"] + 8.0, (late(fused), fused["random_return"])
    assert abs(late(fused) - late(ref)) < 8.0, (late(fused), late(ref))


def test_foreach_adam_and_the_written_out_temperature_gradient_step_as_torch_does() -> None:
    # SACTrainer's shortcuts leave every number as it was (the behaviour key does not change)
    from higoc.algos.sac import ForeachAdam, temperature_grad

    gen = torch.Generator().manual_seed(0)
    params = [torch.randn(2, 35, 16, generator=gen), torch.randn(2, 1, 16, generator=gen), torch.zeros(())]
    ours = [p.clone() for p in params]
    theirs = [torch.nn.Parameter(p.clone()) for p in params]
    mine, adam = ForeachAdam(ours, 3e-4), torch.optim.Adam(theirs, lr=3e-4, foreach=True)
    for it in range(60):
        logp = torch.randn(37, generator=gen) * 2.0
        grads = [torch.randn(p.shape, generator=gen) * (it % 7 != 3) for p in params[:2]]
        for p, g in zip(theirs[:2], grads, strict=True):
            p.grad = g.clone()
        loss = -(theirs[2] * (logp + -2.0)).mean()  # higoc.algos.cql.temperature_loss
        theirs[2].grad = torch.autograd.grad(loss, [theirs[2]])[0]
        adam.step()
        mine.step([*grads, temperature_grad(logp, -2.0)])
    for a, b in zip(ours, theirs, strict=True):
        assert torch.equal(a, b.detach())
    assert mine.steps == 60


def test_the_update_path_enters_no_key_and_the_table1_runs_checkpoint_names_the_path_it_resumes_on() -> None:
    # the path a run's updates take is recorded in its checkpoints, not hashed into its key: the
    # Table I SAC run's key is the one its committed checkpoint was written under, whichever
    # update trained it (the PyTorch one wrote no path: a checkpoint of older code continues on
    # it, tests/algos/test_sac_resume.py; the run in training now is on the fused update)
    import json

    studies = Path(__file__).resolve().parents[2] / "studies" / "behaviour"
    cfg = ExperimentConfig.model_validate(json.loads((studies / "table1-roundabout-sac.json").read_text()))
    assert cfg.behaviour_key() == "d870cdbe0ddf4d7bdeda9bf9f8032ad0"
    # the finished run's packed copy, or while it trains its packed resumable checkpoint
    found = [studies / f"d870cdbe0ddf4d7bdeda9bf9f8032ad0{end}" for end in (".packed.pt", ".pt.resume.packed.pt")]
    ckpt = torch.load(next(f for f in found if f.exists()), weights_only=True)
    assert ckpt["key"] == cfg.behaviour_key()
    path = str(ckpt.get("update_path", REFERENCE_PATH))  # what train_sac resumes it on
    assert path == REFERENCE_PATH or re.fullmatch(r"float32, fused sac \((avx2|avx512f)\)", path), path


def test_the_crash_penalty_enters_the_td_target_only() -> None:
    # data.sac.crash_penalty: the TD target's reward of a crash step is the task's less the
    # penalty; what the buffer records (medium-replay's rewards, the curve) stays the task's
    from types import SimpleNamespace

    from higoc.algos.sac import ReplayBuffer

    def step(crashed: bool) -> SimpleNamespace:
        return SimpleNamespace(terminated=crashed, truncated=False, crashed=crashed, success=False)

    rewards = [1.0, 2.0, 3.0, 4.0]
    crashed = [False, True, False, True]
    buffers = [ReplayBuffer(4, 3, 2, 4, crash_penalty=p) for p in (0.0, 10.0)]
    for buf in buffers:
        for r, c in zip(rewards, crashed, strict=True):
            buf.add(np.zeros(3, np.float32), np.zeros(2, np.float32), r, np.zeros(3, np.float32), step(c))
    plain, penalised = buffers
    for buf in buffers:
        assert buf.arrays()["rewards"].tolist() == rewards
    rng = np.random.default_rng(0)
    idx = np.random.default_rng(0).integers(0, 4, size=4)
    got = penalised.sample(4, rng).rewards.numpy()
    want = np.array([rewards[i] - (10.0 if crashed[i] else 0.0) for i in idx], np.float32)
    np.testing.assert_array_equal(got, want)
    assert plain.sample(4, np.random.default_rng(0)).rewards.numpy().tolist() == [rewards[i] for i in idx]
    # a resumed run's buffer (restored from the recorded arrays) penalises the same steps
    restored = ReplayBuffer(4, 3, 2, 4, crash_penalty=10.0)
    restored.restore({k: v.copy() for k, v in penalised.arrays().items()})
    np.testing.assert_array_equal(restored.sample(4, np.random.default_rng(0)).rewards.numpy(), want)
    with pytest.raises(ValidationError, match="crash_penalty"):
        ExperimentConfig(task="roundabout", preset="smoke", data={"behaviour": "sac", "sac": {"crash_penalty": -1}})
