"""The fp32 kernel of CQL's many-action critic (higoc/kernels/critic_fp32.c) computes what the
reference critic computes through autograd: its values and every parameter's gradient, alone and
for seeds trained together, at the standard sizes too; a short CQL training run ends where the
reference's does; install() chooses it on a CPU with AVX2 and the checkpoint names it.

Tolerance: fp32 with sums in another order only, so values and gradients agree to rtol 1e-4
(with an atol of 1e-5 of the largest magnitude, for entries that cancel to near zero). One
exception is relu's kink: a pre-activation within rounding (~3e-7) of zero can be positive in
one order of sums and not in the other, which switches that unit's gradient on or off. The
strict comparison therefore draws inputs with no pre-activation that close to zero; at the
standard sizes (millions of units, where a few always are) the gradients must agree to 1e-3
in relative norm, the values still to rtol 1e-4."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from torch import Tensor

from higoc import kernels
from higoc.algos.cql import CQLTrainer, TrainBatch, make_cql_nets
from higoc.algos.nets import EnsembleCritic, Normalizer
from higoc.algos.stacked import StackedCritic
from higoc.config import PRESETS, PolicySettings
from higoc.kernels import critic_fp32, native
from higoc.kernels.critic_fp32 import Fp32ManyActions
from higoc.kernels.onednn import FastEnsembleCritic, FastStackedCritic

HAS_AVX2 = {"avx2", "fma"} <= native.cpu_flags()
needs_kernel = pytest.mark.skipif(not HAS_AVX2, reason="the CPU lacks AVX2 and FMA")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _close(got: Tensor, ref: Tensor, what: str) -> None:
    assert got.shape == ref.shape and got.dtype == torch.float32, what
    scale = float(ref.abs().max())
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5 * scale + 1e-12, msg=lambda m: f"{what}: {m}")


def _min_preactivation(c: EnsembleCritic, x: Tensor, a: Tensor) -> float:
    """The smallest |pre-activation| over every hidden unit and row of the reference critic."""
    e = c.ensemble
    b, n, _ = a.shape
    with torch.no_grad():
        hs = torch.baddbmm(c.b0, x.unsqueeze(0).expand(e, *x.shape), c.w_state)  # (E, B, h)
        z = hs.unsqueeze(2) + torch.bmm(a.reshape(1, b * n, -1).expand(e, -1, -1), c.w_action).view(e, b, n, -1)
        z = z.view(e, b * n, -1)  # (E, B*n, h)
        least = float(z.abs().min())
        for w, bias in zip(c.weights, c.biases, strict=True):
            z = torch.baddbmm(bias, torch.relu(z), w)
            least = min(least, float(z.abs().min()))
    return least


def _path(q: Tensor) -> str:
    """The autograd node that computed q, under the views over it."""
    fn = q.grad_fn
    while fn is not None and type(fn).__name__.startswith(("View", "Unsafe")):
        fn = fn.next_functions[0][0]
    return type(fn).__name__


def _kernel(c: EnsembleCritic | StackedCritic, x: Tensor, a: Tensor, ensemble: int) -> Tensor:
    """q (G*E, B*n) of the kernel on states x (G, B, ds) and actions a (G, B, n, da)."""
    hidden = [t for pair in zip(c.weights, c.biases, strict=True) for t in pair]
    params = [c.w_state, c.w_action, c.b0, c.w_out, c.b_out, *hidden]
    g, b, n, da = a.shape
    return Fp32ManyActions.apply(x, a.reshape(g, b * n, da), ensemble, *params)


def _grads(q: Tensor, gq: Tensor, module: torch.nn.Module) -> list[Tensor]:
    return list(torch.autograd.grad((q * gq.reshape(q.shape)).sum(), list(module.parameters())))


@needs_kernel
@pytest.mark.parametrize(
    "hidden_layers,hidden_dim,state_dim,act_dim,batch,n",
    [
        (1, 64, 8, 2, 7, 31),
        (2, 128, 35, 2, 9, 31),  # roundabout's flat input at the standard width
        (2, 128, 71, 2, 12, 31),  # HiGoC's goal-conditioned input
        (3, 256, 71, 2, 5, 31),
        (3, 256, 35, 2, 4, 31),
        (2, 48, 13, 5, 3, 4),  # a width of three panels, wider actions, few actions a state
    ],
)
def test_kernel_matches_the_reference_critic(
    hidden_layers: int, hidden_dim: int, state_dim: int, act_dim: int, batch: int, n: int
) -> None:
    # rows (batch x n) that are not a multiple of the row block or of the register tile's 6
    # rows, so every tail is exercised; inputs away from relu's kink (module docstring)
    for _ in range(50):
        c = EnsembleCritic(state_dim, act_dim, hidden_dim, hidden_layers)
        x, a = torch.randn(batch, state_dim), torch.rand(batch, n, act_dim) * 2 - 1
        if _min_preactivation(c, x, a) > 3e-6:
            break
    else:
        pytest.fail("no draw without a pre-activation near zero")
    gq = torch.randn(2, batch, n)
    ref = c._forward_many_batched(x, a)  # (E, B, n): the readable path through autograd
    ref_grads = _grads(ref, gq, c)
    q = _kernel(c, x.unsqueeze(0), a.unsqueeze(0), 2).view(2, batch, n)
    grads = _grads(q, gq, c)
    _close(q.detach(), ref.detach(), "q")
    for (name, _), g, r in zip(c.named_parameters(), grads, ref_grads, strict=True):
        _close(g, r, name)


@needs_kernel
@pytest.mark.parametrize("hidden_layers,hidden_dim,state_dim", [(2, 128, 35), (2, 128, 71), (3, 256, 71)])
def test_kernel_matches_the_reference_at_the_standard_sizes(
    hidden_layers: int, hidden_dim: int, state_dim: int
) -> None:
    # batch 256 x 31 actions (CQL at n = 10): gradients in relative norm (relu's kink, above)
    c = EnsembleCritic(state_dim, 2, hidden_dim, hidden_layers)
    x, a = torch.randn(256, state_dim), torch.rand(256, 31, 2) * 2 - 1
    gq = torch.randn(2, 256, 31)
    ref = c._forward_many_batched(x, a)
    ref_grads = _grads(ref, gq, c)
    q = _kernel(c, x.unsqueeze(0), a.unsqueeze(0), 2).view(2, 256, 31)
    _close(q.detach(), ref.detach(), "q")
    for (name, _), g, r in zip(c.named_parameters(), _grads(q, gq, c), ref_grads, strict=True):
        assert g.shape == r.shape
        assert float((g - r).norm() / r.norm()) < 1e-3, name


@needs_kernel
@pytest.mark.parametrize("hidden_layers,hidden_dim", [(2, 32), (3, 64)])
def test_kernel_matches_the_stacked_reference(hidden_layers: int, hidden_dim: int) -> None:
    # seeds trained together: 3 members' twin critics, each member on its own states and actions
    for _ in range(50):
        members = [EnsembleCritic(35, 2, hidden_dim, hidden_layers) for _ in range(3)]
        x, a = torch.randn(3, 5, 35), torch.rand(3, 5, 31, 2) * 2 - 1
        if min(_min_preactivation(m, x[i], a[i]) for i, m in enumerate(members)) > 3e-6:
            break
    stacked = StackedCritic(members)
    gq = torch.randn(3, 2, 5, 31)
    ref = stacked(x, a)  # (M, E, B, n)
    ref_grads = _grads(ref, gq, stacked)
    fast = copy.deepcopy(stacked)
    kernels.install(fast)
    assert type(fast) is FastStackedCritic
    q = fast(x, a)
    assert "Fp32ManyActions" in _path(q)
    _close(q.detach(), ref.detach(), "q")
    for (name, _), g, r in zip(stacked.named_parameters(), _grads(q, gq, fast), ref_grads, strict=True):
        _close(g, r, name)


@needs_kernel
@pytest.mark.parametrize("slip", ["a hidden weight transposed", "rows paired with the wrong states"])
def test_the_comparison_catches_a_slip(slip: str) -> None:
    # the tolerance above is tight enough to see a wrong kernel: the same comparison fails on
    # a critic that differs from the reference by one such slip
    c = EnsembleCritic(35, 2, 64, 2)
    x, a = torch.randn(6, 35), torch.rand(6, 31, 2) * 2 - 1
    wrong = copy.deepcopy(c)
    with torch.no_grad():
        if slip == "a hidden weight transposed":
            wrong.weights[0].copy_(wrong.weights[0].transpose(1, 2).clone())
            xs = x
        else:
            xs = x.roll(1, 0)
    q = _kernel(wrong, xs.unsqueeze(0), a.unsqueeze(0), 2).view(2, 6, 31)
    with pytest.raises(AssertionError):
        _close(q.detach(), c._forward_many_batched(x, a).detach(), "q")


@needs_kernel
def test_a_diverged_critic_stays_not_finite() -> None:
    # relu keeps NaN as torch.relu does, so the trainer's finiteness check still sees it
    c = EnsembleCritic(8, 2, 32, 2)
    with torch.no_grad():
        c.weights[0][1, 3, 5] = float("nan")
    q = _kernel(c, torch.randn(1, 4, 8), torch.rand(1, 4, 31, 2), 2)
    assert torch.isfinite(q[0]).all() and not torch.isfinite(q[1]).any()


@needs_kernel
def test_kernel_is_deterministic_and_thread_count_free() -> None:
    c = EnsembleCritic(35, 2, 128, 2)
    x, a = torch.randn(1, 20, 35), torch.rand(1, 20, 31, 2) * 2 - 1
    gq = torch.randn(2, 20 * 31)
    runs = []
    for threads in (1, 2, 1):
        torch.set_num_threads(threads)
        q = _kernel(c, x, a, 2)
        runs.append((q.detach(), _grads(q, gq, c)))
    torch.set_num_threads(1)
    for q, grads in runs[1:]:
        assert torch.equal(q, runs[0][0])
        assert all(torch.equal(g, g0) for g, g0 in zip(grads, runs[0][1], strict=True))


def _batch(b: int, obs_dim: int, gen: torch.Generator) -> TrainBatch:
    return TrainBatch(
        observations=torch.randn((b, obs_dim), generator=gen),
        actions=torch.rand((b, 2), generator=gen) * 2 - 1,
        next_observations=torch.randn((b, obs_dim), generator=gen),
        rewards=torch.randn((b,), generator=gen),
        dones=(torch.rand((b,), generator=gen) < 0.25).float(),
        goals=None,
        steps_left=None,
    )


@needs_kernel
def test_a_short_cql_run_with_the_kernel_ends_where_the_reference_does() -> None:
    # 10 CQL updates (critic, actor, temperature, polyak) from the same weights and seed: the
    # kernel's critic (installed) against the reference network (not installed)
    preset = {**PRESETS[("smoke", "driving")]["policy"], "hidden_dim": 64, "hidden_layers": 2, "batch_size": 32}
    settings = PolicySettings(**preset)
    torch.manual_seed(1)
    ref_nets = make_cql_nets(9, 2, settings, False, 4, Normalizer(9))
    fast_nets = copy.deepcopy(ref_nets)
    initial = copy.deepcopy(ref_nets.critic)
    kernels.install(fast_nets)
    assert type(fast_nets.critic) is FastEnsembleCritic
    gen = torch.Generator().manual_seed(2)
    batches = [_batch(32, 9, gen) for _ in range(10)]
    trained = []
    for nets in (ref_nets, fast_nets):
        trainer = CQLTrainer(nets, settings, seed=3)
        metrics = [trainer.update(b, i + 1) for i, b in enumerate(batches)]
        trained.append((nets, metrics[-1]))
    (ref, ref_m), (fast, fast_m) = trained
    assert float(fast_m["critic/loss"]) == pytest.approx(float(ref_m["critic/loss"]), rel=1e-4)
    moved = 0.0
    for (name, p_ref), p_fast, p0 in zip(
        ref.critic.named_parameters(), fast.critic.parameters(), initial.parameters(), strict=True
    ):
        _close(p_fast.detach(), p_ref.detach(), name)
        moved += float((p0 - p_ref).detach().abs().max())
    assert moved > 0  # the run trained the critic
    for (name, p_ref), p_fast in zip(ref.actor.named_parameters(), fast.actor.parameters(), strict=True):
        _close(p_fast.detach(), p_ref.detach(), f"actor {name}")


@needs_kernel
def test_install_chooses_the_kernel_here_and_the_checkpoint_names_it() -> None:
    c = EnsembleCritic(35, 2, 128, 2)
    kernels.install(c)
    x, a = torch.randn(5, 35), torch.rand(5, 31, 2) * 2 - 1
    assert "Fp32ManyActions" in _path(c(x, a))
    isa = "avx512f" if "avx512f" in native.cpu_flags() else "avx2"
    assert critic_fp32.variant() == isa
    assert kernels.critic_path("float32", c, 2) == f"float32, higoc/kernels/critic_fp32.c, {isa}"
    assert kernels.stacked_critic_path(128) == f"float32, stacked, higoc/kernels/critic_fp32.c, {isa}"
    assert kernels.critic_path("float32", EnsembleCritic(35, 2, 128, 2), 2) == "float32, pytorch"  # not installed
    # a width the kernel does not take, and the kernel switched off (benchmarks' A/B)
    assert kernels.critic_path("float32", FastEnsembleCritic(35, 2, 100, 2), 2) == "float32, pytorch, layer 1 split"
    before = critic_fp32.use_kernel(False)
    try:
        assert "EnsembleManyActionsSplit" in _path(c(x, a))
        assert kernels.critic_path("float32", c, 2) == "float32, pytorch, layer 1 split"
    finally:
        critic_fp32.use_kernel(before)


@pytest.mark.parametrize("name", sorted(native.VARIANTS))
def test_every_build_compiles_without_warnings(name: str, tmp_path: Path) -> None:
    # the AVX-512F build cannot run on an AVX2-only CPU, but it must compile from the same source
    cc = native.shutil.which("gcc") or native.shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    variant = native.VARIANTS[name]
    proc = native.subprocess.run(
        [cc, *variant.flags, "-Werror", "-o", str(tmp_path / "k.so"), str(native.HERE / f"{variant.source}.c")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
