"""The speed paths of issue 6 compute what the plain paths compute: the fused inference MLP and
critic (planning, acting, targets), the fused many-action critic with its hand-written
backward (CQL's sampled actions), and the weight cache that must never serve stale weights."""

from __future__ import annotations

import copy

import pytest
import torch

from higoc import kernels
from higoc.algos.nets import MLP, EnsembleCritic, polyak_update
from higoc.algos.nets import mlp as reference_mlp
from higoc.kernels.onednn import FastEnsembleCritic


def mlp(in_dim: int, hidden_dim: int, hidden_layers: int, out_dim: int) -> MLP:
    m = reference_mlp(in_dim, hidden_dim, hidden_layers, out_dim)
    kernels.install(m)  # its fast forward
    return m


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)


def test_inference_mlp_matches_autograd_path() -> None:
    m = mlp(71, 64, 2, 4)
    x = torch.randn(50, 71)
    ref = m(x)  # grad enabled: plain nn.Sequential
    with torch.no_grad():
        assert torch.allclose(m(x), ref, atol=1e-5)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = m(x)
    assert low.dtype == torch.bfloat16
    assert torch.allclose(low.float(), ref, atol=0.05, rtol=0.05)


def _plain_mlp(m: torch.nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.nn.Sequential.forward(m, x)  # layer by layer, no cache


def _plain_critic(c: EnsembleCritic, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    with torch.enable_grad():  # the autograd path: no cache, no fused inference calls
        return c(x, a).detach()


def _fast(module: torch.nn.Module, *args: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return module(*args)


def test_weight_cache_follows_every_kind_of_update() -> None:
    m = mlp(8, 16, 2, 2)
    c = FastEnsembleCritic(8, 2, 16, 2)
    x, a = torch.randn(10, 8), torch.rand(10, 1, 2) * 2 - 1
    before_m, before_c = _fast(m, x), _fast(c, x, a)  # fills the caches
    opt = torch.optim.Adam(list(m.parameters()) + list(c.parameters()), lr=0.1, foreach=True)
    (m(x).sum() + c(x, a).sum()).backward()
    opt.step()  # an optimiser step
    assert not torch.allclose(_fast(m, x), before_m) and not torch.allclose(_fast(c, x, a), before_c)
    assert torch.allclose(_fast(m, x), _plain_mlp(m, x), atol=1e-5)
    assert torch.allclose(_fast(c, x, a), _plain_critic(c, x, a), atol=1e-5)

    target = copy.deepcopy(c)
    _fast(target, x, a)
    polyak_update(target, FastEnsembleCritic(8, 2, 16, 2), 0.5)  # a soft target update
    assert torch.allclose(_fast(target, x, a), _plain_critic(target, x, a), atol=1e-5)

    c.load_state_dict(FastEnsembleCritic(8, 2, 16, 2).state_dict())  # a checkpoint load
    assert torch.allclose(_fast(c, x, a), _plain_critic(c, x, a), atol=1e-5)


@pytest.mark.parametrize("hidden_layers", [1, 2, 3])
def test_hand_written_many_action_critic_matches_autograd(hidden_layers: int) -> None:
    # the hand-written forward and backward (EnsembleManyActions) against autograd's batched
    # path, values and every parameter's gradient, in fp32 and (looser) in bf16
    c = FastEnsembleCritic(71, 2, 64, hidden_layers)
    x, a = torch.randn(32, 71), torch.rand(32, 31, 2) * 2 - 1
    gq = torch.randn(2, 32, 31)

    def run(path: str, bf16: bool) -> tuple[torch.Tensor, list[torch.Tensor]]:
        c.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            q = getattr(c, path)(x, a)
        (q * gq).sum().backward()
        return q.detach(), [p.grad.clone() for p in c.parameters() if p.grad is not None]

    fn = c(x, a).grad_fn  # forward dispatches to the hand-written path (under a view)
    name = type(fn.next_functions[0][0]).__name__ if fn is not None else ""
    assert "EnsembleManyActions" in name or "Fp32ManyActions" in name  # the C kernel in fp32 where it runs
    q_hand, g_hand = run("_forward_many_by_hand", False)
    q_auto, g_auto = run("_forward_many_batched", False)
    assert torch.allclose(q_hand, q_auto, atol=1e-5)
    assert len(g_hand) == len(g_auto) == len(list(c.parameters()))
    for gh, ga in zip(g_hand, g_auto, strict=True):
        assert gh.shape == ga.shape and gh.dtype == torch.float32
        assert torch.allclose(gh, ga, atol=1e-4, rtol=1e-4)
    # bf16: no further from the fp32 gradients than autocast's own bf16 autograd is
    q_ref, g_ref = q_auto, g_auto
    q_hand, g_hand = run("_forward_many_by_hand", True)
    q_auto, g_auto = run("_forward_many_batched", True)

    def rel(g: torch.Tensor, ref: torch.Tensor) -> float:
        return float((g - ref).norm() / ref.norm().clamp_min(1e-6))

    assert rel(q_hand, q_ref) < 0.02
    for gh, ga, gr in zip(g_hand, g_auto, g_ref, strict=True):
        assert rel(gh, gr) < 0.1 and rel(gh, gr) <= 1.5 * rel(ga, gr) + 1e-3, (
            tuple(gh.shape),
            rel(gh, gr),
            rel(ga, gr),
        )


def test_many_action_critic_passes_gradients_to_inputs_that_need_them() -> None:
    # with grad-requiring actions the autograd path runs, and the actions get their gradient
    c = FastEnsembleCritic(8, 2, 16, 2)
    x, a = torch.randn(4, 8), (torch.rand(4, 3, 2) * 2 - 1).requires_grad_(True)
    c(x, a).sum().backward()
    assert a.grad is not None and a.grad.abs().sum() > 0
