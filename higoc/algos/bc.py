"""Behaviour cloning: the floor of every table. A flat deterministic policy a = tanh(f(s)) fit
to the dataset's actions, with the same networks and gradient-step budget as the other
learners; on expert data it is the score every method must reach, on medium data offline RL
should beat it. Its goal-conditioned sibling is IRIS's low level (higoc.algos.iris).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from higoc.algos.nets import (
    Checkpoints,
    MetricSink,
    Normalizer,
    autocast,
    check_finite,
    loop_checkpoint,
    mlp,
    module_from_state,
    state_dict_cpu,
    train_loop,
)


@dataclass(frozen=True)
class BCSpec:
    obs_dim: int
    act_dim: int
    hidden_dim: int
    hidden_layers: int


class BCPolicy(nn.Module):
    """a = tanh(f(s)) in normalised observation space: the mean of a fixed-variance Gaussian."""

    def __init__(self, spec: BCSpec, normalizer: Normalizer | None = None) -> None:
        super().__init__()
        self.spec = spec
        self.normalizer = normalizer if normalizer is not None else Normalizer(spec.obs_dim)
        self.net = mlp(spec.obs_dim, spec.hidden_dim, spec.hidden_layers, spec.act_dim)

    def act(self, obs: Tensor) -> Tensor:
        return torch.tanh(self.net(self.normalizer(obs)))  # (B, act_dim)


def bc_loss(policy: BCPolicy, obs: Tensor, actions: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
    """max log N(a | pi(s), sigma^2 I) with sigma fixed, i.e. min E ||pi(s) - a||^2."""
    loss = (policy.act(obs) - actions).pow(2).sum(-1).mean()
    return loss, {"bc/loss": loss.detach()}


def fit_imitation(
    module: nn.Module,
    loss_of: Callable[[np.random.Generator], tuple[Tensor, dict[str, Tensor]]],
    steps: int,
    lr: float,
    seed: int,
    on_metric: MetricSink | None,
    metrics_every: int,
    progress: bool,
    desc: str,
    after_step: Callable[[int], None] | None,
    compute_dtype: str,
    checkpoints: Checkpoints | None = None,
) -> dict[str, float]:
    """``steps`` Adam steps on ``loss_of(rng)`` (rng seeded from ``seed``): the training of BC
    and of IRIS's GCBC, its forward in ``compute_dtype`` (the study's precision, as every other
    learner's), its module, optimiser and generator in the stage's ``checkpoints``. Returns the
    last metrics reported."""
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(module.parameters(), lr=lr)

    def update(step: int) -> dict[str, Tensor]:
        with autocast(compute_dtype):
            loss, metrics = loss_of(rng)
        check_finite(loss, step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return metrics

    module.train()
    last = train_loop(
        steps,
        update,
        metrics_every,
        on_metric,
        progress,
        desc,
        after_step,
        loop_checkpoint(checkpoints, module, opt, rng),
    )
    module.eval()
    return last


def fit_bc(
    policy: BCPolicy,
    sample: Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]],
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    on_metric: MetricSink | None = None,
    progress: bool = False,
    after_step: Callable[[int], None] | None = None,
    *,
    metrics_every: int,
    compute_dtype: str,
    checkpoints: Checkpoints | None = None,
) -> dict[str, float]:
    """bc_loss on batches ``sample(batch_size, rng)`` = (obs, actions)."""

    def loss_of(rng: np.random.Generator) -> tuple[Tensor, dict[str, Tensor]]:
        obs, act = sample(batch_size, rng)
        return bc_loss(policy, torch.as_tensor(obs), torch.as_tensor(act))

    return fit_imitation(
        policy,
        loss_of,
        steps,
        lr,
        seed,
        on_metric,
        metrics_every,
        progress,
        "bc",
        after_step,
        compute_dtype,
        checkpoints,
    )


def bc_checkpoint(policy: BCPolicy) -> dict[str, Any]:
    return {"spec": asdict(policy.spec), "state_dict": state_dict_cpu(policy)}


def bc_from_checkpoint(ckpt: dict[str, Any]) -> BCPolicy:
    return module_from_state(lambda: BCPolicy(BCSpec(**ckpt["spec"])), ckpt["state_dict"])
