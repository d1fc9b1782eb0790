"""IRIS's low level (Mandlekar et al. 2020): goal-conditioned behaviour cloning pi_bc(a | s, g),
trained on future states of the same trajectory. Its high level (CVAE proposals scored by a
task value: flat CQL's critic, or BCQ's as the IRIS paper learns it, higoc.algos.bcq) is
higoc.planning.agents.IrisAgent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from higoc.algos.bc import fit_imitation
from higoc.algos.nets import Checkpoints, MetricSink, Normalizer, mlp, module_from_state, state_dict_cpu

# Training goals lie 1..MAX_GOAL_SEGMENTS * N steps ahead (capped at the episode's end). At
# evaluation the proposer hands over a goal H segments ahead; with H <= 8 it stays inside the
# training range, and the policy's artifact does not depend on H (H changes evaluation only).
MAX_GOAL_SEGMENTS = 8


@dataclass(frozen=True)
class GCBCSpec:
    obs_dim: int
    act_dim: int
    hidden_dim: int
    hidden_layers: int


class GCBCPolicy(nn.Module):
    """Deterministic goal-conditioned BC: a = tanh(f(s, g - s)) in normalised space."""

    def __init__(self, spec: GCBCSpec, normalizer: Normalizer | None = None) -> None:
        super().__init__()
        self.spec = spec
        self.normalizer = normalizer if normalizer is not None else Normalizer(spec.obs_dim)
        self.net = mlp(2 * spec.obs_dim, spec.hidden_dim, spec.hidden_layers, spec.act_dim)

    def forward_n(self, obs_n: Tensor, goals_n: Tensor) -> Tensor:
        return torch.tanh(self.net(torch.cat([obs_n, goals_n - obs_n], -1)))  # (B, act_dim)

    def act(self, obs: Tensor, goals: Tensor) -> Tensor:
        return self.forward_n(self.normalizer(obs), self.normalizer(goals))


def gcbc_loss(policy: GCBCPolicy, obs: Tensor, goals: Tensor, actions: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
    """Goal-conditioned BC: the MLE of a fixed-variance Gaussian, i.e. E ||pi_bc(s, g) - a||^2."""
    loss = (policy.act(obs, goals) - actions).pow(2).sum(-1).mean()
    return loss, {"gcbc/loss": loss.detach()}


class FutureGoalSampler:
    """(s_t, a_t, s_{t+h}) with h uniform in 1..max_offset, capped at the trajectory's end.

    Reads observations, next_observations, actions and episode_starts of a higoc.data.datasets.Dataset.
    """

    def __init__(
        self,
        observations: np.ndarray,
        next_observations: np.ndarray,
        actions: np.ndarray,
        episode_starts: np.ndarray,
        max_offset: int,
    ) -> None:
        self.obs = np.asarray(observations, dtype=np.float32)
        self.next_obs = np.asarray(next_observations, dtype=np.float32)
        self.actions = np.asarray(actions, dtype=np.float32)
        starts = np.asarray(episode_starts, dtype=np.int64)
        lengths = np.diff(starts)
        # the last index of each step's own episode
        self.episode_end = np.repeat(starts[1:] - 1, lengths)
        self.max_offset = max_offset

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = rng.integers(0, len(self.obs), size=batch_size)
        h = rng.integers(1, self.max_offset + 1, size=batch_size)
        # s_{t+h} is next_observations[t+h-1]; never past the episode's final next state
        j = np.minimum(t + h - 1, self.episode_end[t])
        return self.obs[t], self.actions[t], self.next_obs[j]


def fit_gcbc(
    policy: GCBCPolicy,
    sample: Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray, np.ndarray]],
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
    def loss_of(rng: np.random.Generator) -> tuple[Tensor, dict[str, Tensor]]:
        obs, act, goals = sample(batch_size, rng)
        return gcbc_loss(policy, torch.as_tensor(obs), torch.as_tensor(goals), torch.as_tensor(act))

    return fit_imitation(
        policy,
        loss_of,
        steps,
        lr,
        seed,
        on_metric,
        metrics_every,
        progress,
        "gcbc",
        after_step,
        compute_dtype,
        checkpoints,
    )


def gcbc_checkpoint(policy: GCBCPolicy) -> dict[str, Any]:
    return {"spec": asdict(policy.spec), "state_dict": state_dict_cpu(policy)}


def gcbc_from_checkpoint(ckpt: dict[str, Any]) -> GCBCPolicy:
    return module_from_state(lambda: GCBCPolicy(GCBCSpec(**ckpt["spec"])), ckpt["state_dict"])
