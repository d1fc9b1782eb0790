"""The speed paths of issue 6 compute what the plain paths compute: the fused inference MLP and
critic (planning, acting, targets), the fused many-action critic with its hand-written
backward (CQL's sampled actions), and the weight cache that must never serve stale weights."""

from __future__ import annotations

import copy

import pytest
import torch

from higoc import nets
from higoc.nets import EnsembleCritic, mlp, polyak_update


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
    c = EnsembleCritic(8, 2, 16, 2)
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
    polyak_update(target, EnsembleCritic(8, 2, 16, 2), 0.5)  # a soft target update
    assert torch.allclose(_fast(target, x, a), _plain_critic(target, x, a), atol=1e-5)

    c.load_state_dict(EnsembleCritic(8, 2, 16, 2).state_dict())  # a checkpoint load
    assert torch.allclose(_fast(c, x, a), _plain_critic(c, x, a), atol=1e-5)


def test_fused_many_action_critic_matches_split_path(monkeypatch: pytest.MonkeyPatch) -> None:
    # the fused path runs on one thread (the autouse fixture sets it), the split one without fusion
    c = EnsembleCritic(71, 2, 64, 3)
    x, a = torch.randn(32, 71), torch.rand(32, 31, 2) * 2 - 1
    gq = torch.randn(2, 32, 31)

    def run() -> tuple[torch.Tensor, list[torch.Tensor]]:
        c.zero_grad()
        q = c(x, a)
        (q * gq).sum().backward()
        return q.detach(), [p.grad.clone() for p in c.parameters() if p.grad is not None]

    q_fused, g_fused = run()
    monkeypatch.setattr(nets, "_FUSED_LINEAR", False)
    q_split, g_split = run()
    assert torch.allclose(q_fused, q_split, atol=1e-5)
    assert len(g_fused) == len(g_split) == len(list(c.parameters()))
    for gf, gs in zip(g_fused, g_split, strict=True):
        assert torch.allclose(gf, gs, atol=1e-4, rtol=1e-4)
