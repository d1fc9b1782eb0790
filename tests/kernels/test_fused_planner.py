"""The planner's fused objective (higoc.kernels.kernel_planner) computes what the reference objective of
SubgoalPlanner computes (paper eq. 4), picks the same sub-goals, and never reads stale weights."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch
from torch import Tensor

from higoc import kernels
from higoc.algos.cql import CQLNets, make_cql_nets
from higoc.algos.goal_models import GoalModel, make_goal_model
from higoc.algos.iql import make_iql_nets
from higoc.algos.nets import Normalizer
from higoc.config import GoalModelSettings, PolicySettings
from higoc.kernels import amx
from higoc.planning.agents import goal_value_fn
from higoc.planning.planner import SubgoalPlanner

OBS, ACT, N, LATENT = 9, 2, 4, 3
POP, H = 64, 4


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _normalizer(seed: int) -> Normalizer:
    rng = np.random.default_rng(seed)
    return Normalizer(OBS, rng.normal(0.0, 1.0, OBS).astype(np.float32), rng.uniform(0.5, 2.0, OBS).astype(np.float32))


def _layer(mlp: torch.nn.Module, i: int) -> torch.nn.Linear:
    layer = list(mlp.children())[i]
    assert isinstance(layer, torch.nn.Linear)
    return layer


def _models(kind: str, same_normalizer: bool, hidden_layers: int = 2) -> tuple[CQLNets, GoalModel]:
    torch.manual_seed(0)
    pol = PolicySettings(
        steps=1,
        hidden_dim=32,
        hidden_layers=hidden_layers,
        batch_size=8,
        actor_lr=1e-3,
        critic_lr=1e-3,
        discount=0.9,
        tau=0.005,
        cql_alpha=1.0,
        n_action_samples=2,
        metrics_every=1,
    )
    gms = GoalModelSettings(steps=1, latent_dim=LATENT, hidden_dim=32, batch_size=8, lr=1e-3, kl_weight=0.5)
    policy_norm = _normalizer(1)
    nets = make_cql_nets(OBS, ACT, pol, True, N, policy_norm).eval()
    gm = make_goal_model(OBS, kind, gms, policy_norm if same_normalizer else _normalizer(2)).eval()
    with torch.no_grad():  # larger output weights: values and residual steps of order one
        nets.critic.w_out.mul_(4.0)
        _layer(gm.decoder, -1).weight.mul_(3.0)
    return nets, gm


def _planner(
    nets: CQLNets,
    gm: GoalModel,
    dtype: str = "float32",
    fused: bool = True,
    value: Callable[[Tensor, Tensor], Tensor] | None = None,
) -> SubgoalPlanner:
    v = value if value is not None else goal_value_fn(nets, gm, N)
    return SubgoalPlanner(
        gm,
        v,
        H,
        POP,
        elites=8,
        iterations=3,
        init_std=1.0,
        prior_weight=0.1,
        seed=3,
        compute_dtype=dtype,
        kernel=kernels.plan_kernel(gm, v, 0.1) if fused else None,
    )


def _reference(planner: SubgoalPlanner, s0: Tensor, z: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
    """The readable objective, under autocast in bf16 as SubgoalPlanner.plan runs it."""
    with (
        torch.inference_mode(),
        torch.autocast("cpu", dtype=torch.bfloat16, enabled=planner.compute_dtype == "bfloat16"),
    ):
        return planner.objective(s0)(z)


def _fused(planner: SubgoalPlanner, s0: Tensor, z: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
    assert planner.kernel is not None
    dtype = torch.bfloat16 if planner.compute_dtype == "bfloat16" else torch.float32
    with torch.inference_mode():
        total, terms, _ = planner.kernel.evaluate(s0, z, dtype)
    return total, terms


def _wrong_values(nets: CQLNets, gm: GoalModel) -> dict[str, Callable[[Tensor, Tensor], Tensor]]:
    """Values a wrong fold would compute: k/N folded as 1/N, g and x swapped, normalisers not mapped."""
    right = goal_value_fn(nets, gm, N)

    def steps_left_off(x: Tensor, g: Tensor) -> Tensor:
        x, g = nets.normalizer(gm.normalizer.denormalize(x)), nets.normalizer(gm.normalizer.denormalize(g))
        return nets.value_n(x, g, torch.full((x.shape[0],), 1.0))

    wrong = {"k = 1": steps_left_off, "x and g swapped": lambda x, g: right(g, x)}
    if not torch.equal(nets.normalizer.std, gm.normalizer.std):
        wrong["normalisers not mapped"] = lambda x, g: nets.value_n(x, g, torch.full((x.shape[0],), float(N)))
    return wrong


@pytest.mark.parametrize("kind", ["cvae", "vae"])
@pytest.mark.parametrize("same_normalizer", [True, False])
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_fused_objective_equals_reference(kind: str, same_normalizer: bool, dtype: str) -> None:
    nets, gm = _models(kind, same_normalizer, hidden_layers=3 if kind == "vae" else 2)
    planner = _planner(nets, gm, dtype)
    assert planner.kernel is not None
    gen = torch.Generator().manual_seed(7)
    s0 = torch.randn(OBS, generator=gen)
    z = torch.randn((POP, H, LATENT), generator=gen)
    ref, ref_terms = _reference(planner, s0, z)
    fast, fast_terms = _fused(planner, s0, z)
    assert fast.shape == (POP,) and fast.dtype == torch.float32
    assert set(fast_terms) == set(ref_terms)
    # bf16: a few bf16 roundings (relative 2^-8) of values of order one, summed over H segments
    # (measured: at most 0.017 where |J| reaches 3.7)
    tol = 1e-4 if dtype == "float32" else 0.008 * (1.0 + float(ref.abs().max()))
    for name in ref_terms:
        assert torch.allclose(fast_terms[name], ref_terms[name], atol=tol, rtol=0), name
    assert torch.allclose(fast, ref, atol=tol, rtol=0)
    # the tolerance is tight enough that a fold with a wrong term would miss it
    for what, value in _wrong_values(nets, gm).items():
        wrong, _ = _reference(_planner(nets, gm, dtype, fused=False, value=value), s0, z)
        assert float((wrong - ref).abs().max()) > 2 * tol, what


def test_fused_plan_picks_the_reference_subgoals() -> None:
    nets, gm = _models("cvae", same_normalizer=False)
    fast, ref = _planner(nets, gm), _planner(nets, gm, fused=False)
    assert fast.kernel is not None and ref.kernel is None
    s0 = torch.randn(OBS, generator=torch.Generator().manual_seed(11))
    for _ in range(2):  # the second plan warm-starts from the first
        pf, pr = fast.plan(s0), ref.plan(s0)
        assert torch.allclose(pf.latents, pr.latents, atol=1e-4)
        assert torch.allclose(pf.subgoals_n, pr.subgoals_n, atol=1e-4)
        assert pf.score == pytest.approx(pr.score, abs=1e-4)
        assert pf.terms.keys() == pr.terms.keys()
        for k in pr.terms:
            assert pf.terms[k] == pytest.approx(pr.terms[k], abs=1e-4)
        s0 = pf.subgoals_n[0]
    # bf16: the plan is scored by the objective it reports (the reference one at its latents)
    low = _planner(nets, gm, "bfloat16")
    plan = low.plan(s0)
    ref_score, _ = _reference(low, s0, plan.latents.unsqueeze(0))
    assert plan.score == pytest.approx(float(ref_score[0]), abs=0.008 * (1.0 + abs(plan.score)))
    assert plan.subgoals_n.shape == (H, OBS) and plan.subgoals_n.dtype == torch.float32


def test_weight_cache_follows_in_place_changes() -> None:
    nets, gm = _models("cvae", same_normalizer=False)
    planner = _planner(nets, gm)
    s0, z = torch.randn(OBS), torch.randn(POP, H, LATENT)
    before, _ = _fused(planner, s0, z)
    changes: list[Callable[[], object]] = [
        lambda: nets.critic.weights[0].add_(0.05),  # a critic's hidden layer (optimiser-like step)
        lambda: _layer(nets.actor.trunk, 0).weight.mul_(1.5),  # the actor's first layer, folded
        lambda: _layer(gm.decoder, 0).bias.add_(0.1),  # the decoder
        lambda: gm.normalizer.mean.add_(0.2),  # a normaliser buffer: the folded map between them
        lambda: nets.load_state_dict(_models("cvae", same_normalizer=False, hidden_layers=2)[0].state_dict()),
    ]
    for change in changes:
        with torch.no_grad():
            change()
        after, _ = _fused(planner, s0, z)
        ref, _ = _reference(planner, s0, z)
        assert torch.allclose(after, ref, atol=1e-4)
        assert not torch.allclose(after, before, atol=1e-3)
        before = after
    # and a whole plan after a change reads the new weights too
    with torch.no_grad():
        nets.critic.b_out.add_(1.0)
    ref_planner = _planner(nets, gm, fused=False)
    assert planner.plan(s0).score == pytest.approx(ref_planner.plan(s0).score, abs=1e-4)


def test_fused_path_only_where_it_computes_the_reference() -> None:
    nets, gm = _models("cvae", same_normalizer=True)
    assert _planner(nets, gm).kernel is not None
    assert _planner(nets, gm, fused=False).kernel is None
    # any other value function: the reference objective
    assert _planner(nets, gm, value=lambda x, g: -(g - x).pow(2).sum(-1)).kernel is None
    # a value over another goal model's space
    _, other = _models("vae", same_normalizer=True)
    assert _planner(nets, gm, value=goal_value_fn(nets, other, N)).kernel is None
    # HiGoC's IQL low level (policy.low_level "iql"): its value V(x, g, N) is another network, which
    # the kernel does not compute; the reference objective plans with it
    pol = PolicySettings(
        steps=1, hidden_dim=32, hidden_layers=2, batch_size=8, actor_lr=1e-3, critic_lr=1e-3, discount=0.9,
        tau=0.005, cql_alpha=1.0, n_action_samples=2, metrics_every=1,
    )  # fmt: skip
    iql = make_iql_nets(OBS, ACT, pol, nets.normalizer, goal_period=N).eval()
    kernels.install(iql)
    iql_value = goal_value_fn(iql, gm, N)
    planner = _planner(nets, gm, value=iql_value)
    assert planner.kernel is None
    s0 = torch.randn(OBS)
    plan = planner.plan(gm.normalizer(s0.unsqueeze(0))[0])
    goals = gm.normalizer.denormalize(plan.subgoals_n[:1])
    with torch.inference_mode():  # the first segment's value is IQL's V(s_0, g_1, N)
        v = iql.v(iql.features(s0.unsqueeze(0), goals, torch.tensor([float(N)])))
    assert plan.subgoals_n.shape == (H, OBS) and torch.allclose(v, torch.tensor([plan.terms["first_segment_value"]]))
    # a decoder replaced on the instance
    gm.decode_n = lambda c, z: c  # type: ignore[method-assign,assignment]
    assert _planner(nets, gm).kernel is None


@pytest.mark.parametrize("kind", ["cvae", "vae"])
def test_fused_objective_at_horizon_one(kind: str) -> None:
    nets, gm = _models(kind, same_normalizer=False)
    value = goal_value_fn(nets, gm, N)
    planner = SubgoalPlanner(
        gm,
        value,
        1,
        16,
        elites=4,
        iterations=2,
        init_std=1.0,
        prior_weight=0.1,
        seed=0,
        compute_dtype="float32",
        kernel=kernels.plan_kernel(gm, value, 0.1),
    )
    s0, z = torch.randn(OBS), torch.randn(16, 1, LATENT)
    ref, _ = _reference(planner, s0, z)
    fast, _ = _fused(planner, s0, z)
    assert torch.allclose(fast, ref, atol=1e-4)


@pytest.mark.parametrize("kind", ["cvae", "vae"])
def test_bf16_plans_run_the_amx_kernels_where_they_run(kind: str) -> None:
    # bf16: the CVAE's decoder steps and the values through higoc/kernels/amx.c where it runs (the tests
    # above check the objective against the reference whichever path runs); fp32 never
    nets, gm = _models(kind, False)
    fused = _planner(nets, gm, "bfloat16").kernel
    assert fused is not None
    here = amx.mlp_available()
    bf16 = fused.weights(torch.bfloat16, POP, H)
    assert (bf16.decoder_amx is not None) == (here and kind == "cvae")
    assert (bf16.values_amx is not None) == here
    fp32 = fused.weights(torch.float32, POP, H)
    assert fp32.decoder_amx is None and fp32.values_amx is None
