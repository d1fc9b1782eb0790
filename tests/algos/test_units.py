"""Unit tests of the algorithm parts on synthetic tensors and toy datasets (no environments)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from higoc.algos.cql import CQLTrainer, TrainBatch, make_cql_nets
from higoc.algos.goal_models import (
    fit_goal_model,
    goal_model_checkpoint,
    goal_model_from_checkpoint,
    make_goal_model,
)
from higoc.algos.nets import Diverged, EnsembleCritic, Normalizer
from higoc.config import GoalModelSettings, PolicySettings

torch.set_num_threads(1)


def _policy_settings(**kw: object) -> PolicySettings:
    base = dict(
        steps=10,
        hidden_dim=64,
        hidden_layers=2,
        batch_size=128,
        actor_lr=3e-4,
        critic_lr=3e-4,
        discount=0.9,
        tau=0.005,
        cql_alpha=1.0,
        n_action_samples=8,
        metrics_every=50,
    )
    base.update(kw)
    return PolicySettings(**base)  # type: ignore[arg-type]


def test_ensemble_critic_matches_per_member_computation() -> None:
    torch.manual_seed(0)
    c = EnsembleCritic(5, 2, 16, 2, ensemble=2)
    x = torch.randn(4, 5)
    a = torch.randn(4, 3, 2)
    q = c(x, a)  # (E, B, n)
    assert q.shape == (2, 4, 3)
    for e in range(2):
        inp = torch.cat([x.unsqueeze(1).expand(4, 3, 5), a], -1)  # (B, n, 7)
        w0 = torch.cat([c.w_state[e], c.w_action[e]], 0)
        h = torch.relu(inp @ w0 + c.b0[e])
        h = torch.relu(h @ c.weights[0][e] + c.biases[0][e])
        ref = (h @ c.w_out[e] + c.b_out[e]).squeeze(-1)
        assert torch.allclose(q[e], ref, atol=1e-5)


def _toy_batch(rng: np.random.Generator, n: int) -> TrainBatch:
    # 1-d state, 1-d action: the behaviour policy only ever takes actions near +0.5
    obs = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
    act = (0.5 + 0.05 * rng.standard_normal((n, 1))).clip(-1, 1).astype(np.float32)
    nxt = (obs + 0.1 * act).astype(np.float32)
    rew = np.zeros(n, dtype=np.float32)
    return TrainBatch.from_numpy(obs, act, nxt, rew, np.zeros(n, dtype=np.float32))


def test_cql_pushes_out_of_data_actions_below_data_actions() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    settings = _policy_settings(cql_alpha=5.0)
    nets = make_cql_nets(1, 1, settings, goal_conditioned=False, goal_period=1, normalizer=Normalizer(1))
    trainer = CQLTrainer(nets, settings, seed=0)
    trainer.fit(lambda _s: _toy_batch(rng, 128), steps=300)
    with torch.no_grad():
        x = nets.features(torch.linspace(-1, 1, 11).unsqueeze(1), None, None)  # (11, 1)
        q_data = nets.critic(x, torch.full((11, 1, 1), 0.5)).mean(0)  # (11, 1)
        q_ood = nets.critic(x, torch.full((11, 1, 1), -0.8)).mean(0)
    assert (q_ood < q_data - 0.5).all(), (q_data.squeeze(), q_ood.squeeze())


def test_cql_without_regulariser_does_not_separate_them() -> None:
    # the same run with cql_alpha = 0 shows the gap above is the conservative term's doing
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    settings = _policy_settings(cql_alpha=0.0)
    nets = make_cql_nets(1, 1, settings, goal_conditioned=False, goal_period=1, normalizer=Normalizer(1))
    CQLTrainer(nets, settings, seed=0).fit(lambda _s: _toy_batch(rng, 128), steps=300)
    with torch.no_grad():
        x = nets.features(torch.linspace(-1, 1, 11).unsqueeze(1), None, None)
        gap = (nets.critic(x, torch.full((11, 1, 1), 0.5)) - nets.critic(x, torch.full((11, 1, 1), -0.8))).mean()
    assert float(gap) < 0.5


def test_nan_batch_raises_diverged_with_the_step() -> None:
    rng = np.random.default_rng(0)
    settings = _policy_settings()
    nets = make_cql_nets(1, 1, settings, goal_conditioned=False, goal_period=1, normalizer=Normalizer(1))
    trainer = CQLTrainer(nets, settings, seed=0)

    def batches(step: int) -> TrainBatch:
        b = _toy_batch(rng, 16)
        if step == 3:
            b.rewards[0] = float("nan")
        return b

    with pytest.raises(Diverged, match="diverged at step 3") as err:
        trainer.fit(batches, steps=5)
    assert err.value.step == 3


def test_huge_learning_rate_diverges() -> None:
    rng = np.random.default_rng(0)
    settings = _policy_settings(critic_lr=1e12, actor_lr=1e12)
    nets = make_cql_nets(1, 1, settings, goal_conditioned=False, goal_period=1, normalizer=Normalizer(1))
    with pytest.raises(Diverged, match=r"diverged at step \d+"):
        CQLTrainer(nets, settings, seed=0).fit(lambda _s: _toy_batch(rng, 64), steps=200)


def _gm_settings(**kw: object) -> GoalModelSettings:
    base = dict(steps=400, latent_dim=2, hidden_dim=64, batch_size=128, lr=1e-3, kl_weight=0.5)
    base.update(kw)
    return GoalModelSettings(**base)  # type: ignore[arg-type]


def _pairs(batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    # next goal = context + a step of length 0.3 in a random direction (2-d)
    c = rng.uniform(-2, 2, size=(batch, 2)).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, size=batch)
    g = c + 0.3 * np.stack([np.cos(ang), np.sin(ang)], 1)
    return c, g.astype(np.float32)


def test_cvae_learns_context_dependent_goals_and_vae_does_not() -> None:
    torch.manual_seed(0)
    norm = Normalizer(2)
    errs = {}
    for kind in ("cvae", "vae"):
        gm = make_goal_model(2, kind, _gm_settings(), norm)
        fit_goal_model(gm, _pairs, _gm_settings(), seed=0, metrics_every=100)
        ctx = torch.tensor([[1.0, 1.0]]).expand(200, 2)
        samples = gm.sample(ctx, torch.Generator().manual_seed(1))
        errs[kind] = float((samples - ctx).norm(dim=1).mean().detach())
    assert errs["cvae"] < 0.6, errs  # sampled next goals stay near the context
    assert errs["vae"] > 1.0, errs  # the VAE ignores it and samples the whole space


def test_perturb_moves_goals_and_is_seeded() -> None:
    torch.manual_seed(0)
    gm = make_goal_model(2, "cvae", _gm_settings(steps=100), Normalizer(2))
    fit_goal_model(gm, _pairs, _gm_settings(steps=100), seed=0, metrics_every=100)
    c, g = _pairs(64, np.random.default_rng(3))
    p1 = gm.perturb(g, c, np.random.default_rng(5), scale=1.0)
    p2 = gm.perturb(g, c, np.random.default_rng(5), scale=1.0)
    assert p1.shape == g.shape and p1.dtype == np.float32
    np.testing.assert_array_equal(p1, p2)
    assert np.linalg.norm(p1 - g, axis=1).mean() > 0.05


def test_ensemble_critic_single_action_path_matches_batched_path() -> None:
    torch.manual_seed(0)
    c = EnsembleCritic(5, 2, 16, 3, ensemble=2)
    x, a = torch.randn(4, 5), torch.randn(4, 2, 2)
    both = c(x, a)  # batched path (n = 2)
    for j in range(2):
        assert torch.allclose(c(x, a[:, j : j + 1])[..., 0], both[..., j], atol=1e-5)


@pytest.mark.parametrize("backup_entropy", [False, True])
def test_entropy_enters_the_td_target_only_with_backup_entropy(backup_entropy: bool) -> None:
    from higoc.algos.cql import critic_loss

    rng = np.random.default_rng(0)
    batch = _toy_batch(rng, 64)
    targets = []
    for temperature in (0.01, 10.0):
        settings = _policy_settings(backup_entropy=backup_entropy, initial_temperature=temperature)
        torch.manual_seed(0)
        nets = make_cql_nets(1, 1, settings, goal_conditioned=False, goal_period=1, normalizer=Normalizer(1))
        assert float(nets.log_alpha.detach().exp()) == pytest.approx(temperature)
        _, _, metrics = critic_loss(batch, nets, settings, torch.Generator().manual_seed(0))
        targets.append(float(metrics["critic/target"]))
    if backup_entropy:
        assert abs(targets[1] - targets[0]) > 0.1  # -alpha log pi(a'|s') moves the target
    else:
        assert targets[1] == targets[0]  # the reward's own value: alpha does not enter


def test_the_temperature_tunes_the_actor_towards_target_entropy() -> None:
    """SAC's temperature rises while the actor's entropy is below its target and falls while
    above: a target far above the actor's reach drives alpha up, one far below drives it down."""
    alphas = {}
    for target in (None, 5.0, -10.0):
        torch.manual_seed(0)
        rng = np.random.default_rng(0)
        settings = _policy_settings(target_entropy=target)
        nets = make_cql_nets(1, 1, settings, goal_conditioned=False, goal_period=1, normalizer=Normalizer(1))
        trainer = CQLTrainer(nets, settings, seed=0)
        assert trainer.target_entropy == (-1.0 if target is None else target)  # None: -act_dim
        trainer.fit(lambda _s, rng=rng: _toy_batch(rng, 128), steps=200)
        alphas[target] = float(nets.log_alpha.detach().exp())
    assert alphas[5.0] > 1.05 > 0.95 > alphas[-10.0]  # from 1.0 at step 0, each its own way


def test_a_goal_model_checkpoint_with_the_old_perturb_std_loads_and_perturbs_by_the_given_scale() -> None:
    torch.manual_seed(0)
    gm = make_goal_model(2, "cvae", _gm_settings(steps=5), Normalizer(2))
    ckpt = goal_model_checkpoint(gm)
    assert "perturb_std" not in ckpt["spec"]  # sigma_p is the config's perturb_scale alone
    old = {**ckpt, "spec": {**ckpt["spec"], "perturb_std": 1.0}}  # as checkpoints were written before
    back = goal_model_from_checkpoint(old)
    c, g = _pairs(16, np.random.default_rng(3))
    np.testing.assert_array_equal(
        back.perturb(g, c, np.random.default_rng(5), scale=0.5), gm.perturb(g, c, np.random.default_rng(5), scale=0.5)
    )
    # the scale is the perturbation's size: twice the scale moves the goals further
    near = np.abs(
        gm.perturb(g, c, np.random.default_rng(5), scale=0.5) - gm.perturb(g, c, np.random.default_rng(5), scale=0.0)
    )
    far = np.abs(
        gm.perturb(g, c, np.random.default_rng(5), scale=1.0) - gm.perturb(g, c, np.random.default_rng(5), scale=0.0)
    )
    assert far.mean() > near.mean() > 0
