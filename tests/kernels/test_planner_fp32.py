"""The planner's fp32 C kernel (higoc/kernels/planner_fp32.c) computes the reference objective of
SubgoalPlanner (higoc.planning.planner.plan_objective, paper eq. 4) at the standard preset's
network sizes on the driving (roundabout, obs 35, latent 8) and maze (pointmaze, obs 6, latent
4) shapes; a whole plan through it picks the reference's first sub-goal; plan_kernel chooses it
on a CPU with AVX2 and falls back to the torch path where it does not apply.

Tolerance: the kernel sums in another order than MKL, so each segment value differs by a few
fp32 roundings (relative ~1e-7 of the 2x128 pre-activations) and J, a sum of H of them and the
prior, by about 1e-6 at |J| ~ 10 (measured: at most 2e-6). We assert 2e-5 * (1 + max |J|): twenty
times that, and a hundred times smaller than the change of a wrong input (x and g swapped, a
critic member left out), which the test checks it would catch.
"""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from higoc import kernels
from higoc.algos.cql import CQLNets, make_cql_nets
from higoc.algos.goal_models import GoalModel, make_goal_model
from higoc.algos.nets import Normalizer
from higoc.config import PRESETS, GoalModelSettings, PlannerSettings, PolicySettings
from higoc.kernels import native, planner_fp32
from higoc.kernels.fused_planner import FusedObjective
from higoc.planning.agents import goal_value_fn
from higoc.planning.planner import SubgoalPlanner

HAS_AVX2 = {"avx2", "fma"} <= native.cpu_flags()
needs_kernel = pytest.mark.skipif(not HAS_AVX2, reason="the CPU lacks AVX2 and FMA")
ACT, N = 2, 4
SHAPES = {"driving": 35, "maze": 6}  # roundabout and pointmaze observations


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _models(kind: str, goal_model: str = "cvae", hidden: int | None = None) -> tuple[CQLNets, GoalModel]:
    """The standard preset's networks for a task kind, random weights (output layers scaled so
    that values and residual steps are of order one), as the pipeline installs them."""
    torch.manual_seed(0)
    preset = PRESETS[("standard", kind)]
    pol = PolicySettings(**preset["policy"])
    gms = GoalModelSettings(**preset["goal_model_train"])
    if hidden is not None:
        pol = pol.model_copy(update={"hidden_dim": hidden})
        gms = gms.model_copy(update={"hidden_dim": hidden})
    obs = SHAPES[kind]
    gen = torch.Generator().manual_seed(1)
    policy_norm = Normalizer(
        obs, torch.randn(obs, generator=gen).numpy(), (0.5 + torch.rand(obs, generator=gen)).numpy()
    )
    nets = make_cql_nets(obs, ACT, pol, True, N, policy_norm).eval()
    gm = make_goal_model(obs, goal_model, gms, Normalizer(obs)).eval()  # its own statistics: the folded map
    with torch.no_grad():
        nets.critic.w_out.mul_(4.0)
        last = list(gm.decoder.children())[-1]
        assert isinstance(last, torch.nn.Linear)
        last.weight.mul_(3.0)
    kernels.install(nets, gm)
    return nets, gm


def _planner(nets: CQLNets, gm: GoalModel, horizon: int, fused: bool, value: object = None) -> SubgoalPlanner:
    v = goal_value_fn(nets, gm, N) if value is None else value
    p = PlannerSettings(**PRESETS[("standard", "driving")]["planner"])
    return SubgoalPlanner(
        gm,
        v,  # type: ignore[arg-type]
        horizon,
        p.population,
        p.elites,
        p.iterations,
        p.init_std,
        prior_weight=0.1,
        seed=5,
        compute_dtype="float32",
        kernel=kernels.plan_kernel(gm, v, 0.1) if fused else None,
    )


def _objectives(
    planner: SubgoalPlanner, s0: Tensor, z: Tensor
) -> tuple[Tensor, Tensor, dict[str, Tensor], dict[str, Tensor]]:
    kernel = planner.kernel
    assert isinstance(kernel, FusedObjective)
    with torch.inference_mode():
        ref, ref_terms = planner.objective(s0)(z)
        fast, fast_terms, _ = kernel.evaluate(s0, z, torch.float32)
    return ref, fast, ref_terms, fast_terms


def _tol(ref: Tensor) -> float:
    return 2e-5 * (1.0 + float(ref.abs().max()))


@needs_kernel
@pytest.mark.parametrize("kind", ["driving", "maze"])
@pytest.mark.parametrize("horizon", [1, 3, 7])
def test_kernel_objective_equals_reference(kind: str, horizon: int) -> None:
    nets, gm = _models(kind)
    planner = _planner(nets, gm, horizon, fused=True)
    assert isinstance(planner.kernel, FusedObjective)
    assert planner.kernel.weights(torch.float32, planner.population, horizon).values_fp32 is not None
    gen = torch.Generator().manual_seed(horizon)
    s0 = torch.randn(SHAPES[kind], generator=gen)
    z = torch.randn((planner.population, horizon, gm.latent_dim), generator=gen)
    ref, fast, ref_terms, fast_terms = _objectives(planner, s0, z)
    tol = _tol(ref)
    assert fast.shape == ref.shape and set(fast_terms) == set(ref_terms)
    for name in ref_terms:
        assert torch.allclose(fast_terms[name], ref_terms[name], atol=tol, rtol=0), name
    assert torch.allclose(fast, ref, atol=tol, rtol=0)
    # the tolerance would catch a wrong input: x and g swapped, or the min over one critic only
    right = goal_value_fn(nets, gm, N)

    def one_member(x: Tensor, g: Tensor) -> Tensor:
        x, g = nets.normalizer(gm.normalizer.denormalize(x)), nets.normalizer(gm.normalizer.denormalize(g))
        f = nets.features_n(x, g, torch.full((x.shape[0],), float(N)))
        return nets.critic(f, nets.actor.mean_action(f).unsqueeze(1))[0].squeeze(-1)

    for wrong in (lambda x, g: right(g, x), one_member):
        with torch.inference_mode():
            off, _ = _planner(nets, gm, horizon, fused=False, value=wrong).objective(s0)(z)
        assert float((off - ref).abs().max()) > 10 * tol


@needs_kernel
def test_kernel_runs_the_vae_and_deeper_nets() -> None:
    nets, gm = _models("maze", goal_model="vae")
    planner = _planner(nets, gm, 3, fused=True)
    assert isinstance(planner.kernel, FusedObjective)
    assert planner.kernel.weights(torch.float32, planner.population, 3).values_fp32 is not None
    s0, z = torch.randn(SHAPES["maze"]), torch.randn((planner.population, 3, gm.latent_dim))
    ref, fast, _, _ = _objectives(planner, s0, z)
    assert torch.allclose(fast, ref, atol=_tol(ref), rtol=0)


@needs_kernel
@pytest.mark.parametrize("kind", ["driving", "maze"])
def test_kernel_plan_picks_the_reference_first_subgoal(kind: str) -> None:
    """Same seed, same CEM: the scores differ only by rounding, so the elites, the refits and the
    best sequence are the same unless two candidates' scores fall within ~1e-6 of each other at
    an elite boundary or at the top (then the plans part ways and this test fails; with 256
    continuous candidates, 5 iterations and these seeds they do not)."""
    nets, gm = _models(kind)
    fast, ref = _planner(nets, gm, 7, fused=True), _planner(nets, gm, 7, fused=False)
    s0 = torch.randn(SHAPES[kind], generator=torch.Generator().manual_seed(3))
    for _ in range(2):  # the second plan warm-starts from the first
        pf, pr = fast.plan(s0), ref.plan(s0)
        assert torch.allclose(pf.subgoals_n[0], pr.subgoals_n[0], atol=1e-4)
        assert torch.allclose(pf.latents, pr.latents, atol=1e-4)
        assert pf.score == pytest.approx(pr.score, abs=_tol(torch.tensor([pr.score])))
        s0 = pf.subgoals_n[0]


@needs_kernel
def test_plan_kernel_chooses_it_here_and_falls_back_where_it_does_not_apply() -> None:
    nets, gm = _models("driving")
    fused = kernels.plan_kernel(gm, goal_value_fn(nets, gm, N), 0.1)
    assert isinstance(fused, FusedObjective)
    assert fused.weights(torch.float32, 256, 7).values_fp32 is not None
    assert planner_fp32.variant() in ("avx2", "avx512f")
    # a width the panel does not divide: the torch path, still the reference objective
    nets, gm = _models("maze", hidden=20)
    planner = _planner(nets, gm, 3, fused=True)
    assert isinstance(planner.kernel, FusedObjective)
    assert planner.kernel.weights(torch.float32, planner.population, 3).values_fp32 is None
    s0, z = torch.randn(SHAPES["maze"]), torch.randn((planner.population, 3, gm.latent_dim))
    ref, fast, _, _ = _objectives(planner, s0, z)
    assert torch.allclose(fast, ref, atol=1e-4, rtol=0)
    # an objective term the fused search does not compute (a terminal value): the reference path
    assert kernels.plan_kernel(gm, goal_value_fn(nets, gm, N), 0.1, terminal=lambda g: g.sum(-1)) is None
    assert kernels.plan_kernel(gm, goal_value_fn(nets, gm, N), 0.1, terminal=None) is not None
    # turned off: the torch path
    before = planner_fp32.use_kernel(False)
    try:
        nets, gm = _models("maze")
        off = kernels.plan_kernel(gm, goal_value_fn(nets, gm, N), 0.1)
        assert isinstance(off, FusedObjective) and off.weights(torch.float32, 256, 3).values_fp32 is None
    finally:
        planner_fp32.use_kernel(before)


@needs_kernel
@pytest.mark.parametrize("kind", ["driving", "maze"])
@pytest.mark.parametrize("bias_shift", [-0.25, 0.5])
def test_kernel_objective_with_sparse_and_dense_activations(kind: str, bias_shift: float) -> None:
    """Hidden biases lowered by 0.25: about a third or less of the relu outputs nonzero (trained
    nets tend to be sparser than at initialisation), where the kernel multiplies each row's
    nonzeros; raised by 0.5: two thirds and more nonzero, where it takes the dense tile
    (the switch is at 0.6). The objective is the reference's either way."""
    nets, gm = _models(kind)
    with torch.no_grad():
        for mlp in (gm.decoder, nets.actor.trunk):
            for layer in list(mlp.children())[:-1]:
                if isinstance(layer, torch.nn.Linear):
                    layer.bias.add_(bias_shift)
        nets.critic.b0.add_(bias_shift)
        for b in nets.critic.biases:
            b.add_(bias_shift)
    planner = _planner(nets, gm, 7, fused=True)
    gen = torch.Generator().manual_seed(9)
    s0 = torch.randn(SHAPES[kind], generator=gen)
    z = torch.randn((planner.population, 7, gm.latent_dim), generator=gen)
    ref, fast, _, _ = _objectives(planner, s0, z)
    assert torch.allclose(fast, ref, atol=_tol(ref), rtol=0)
