"""Goal models (paper 4.A): the CVAE that proposes the next sub-goal given the current one, and
the VAE ablation that ignores it. Used by the CEM planner, IRIS's proposer and goal perturbation.

Inside the networks goals live in the normalised observation space of the policy (dataset
statistics); the ``*_n`` methods work there, the others take raw observations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from higoc.algos.nets import MetricSink, Normalizer, check_finite, mlp, module_from_state, state_dict_cpu, train_loop
from higoc.config import GoalModelSettings

PairSampler = Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class GoalModelSpec:
    obs_dim: int
    latent_dim: int
    hidden_dim: int
    conditional: bool  # True: CVAE E(z|g_i, g_{i+1}), D(g_{i+1}|g_i, z); False: VAE ablation
    hidden_layers: int = (
        2  # not a config knob (GoalModelSettings has none): the pipeline builds two; checkpoints record it
    )


class GoalModel(nn.Module):
    """CVAE (conditional=True) or VAE (conditional=False) over sub-goals, prior N(0, I).

    The CVAE decoder predicts the next goal as a residual on the current one in normalised
    space (g_{i+1} = g_i + f(g_i, z)): a segment moves the state a little, so this is the easy
    thing to learn. The VAE has no g_i and decodes the goal outright.
    """

    def __init__(self, spec: GoalModelSpec, normalizer: Normalizer | None = None) -> None:
        super().__init__()
        self.spec = spec
        d, zd, h, nl = spec.obs_dim, spec.latent_dim, spec.hidden_dim, spec.hidden_layers
        c = d if spec.conditional else 0
        self.normalizer = normalizer if normalizer is not None else Normalizer(d)
        self.encoder = mlp(c + d, h, nl, 2 * zd)
        self.decoder = mlp(c + zd, h, nl, d)

    @property
    def latent_dim(self) -> int:
        return self.spec.latent_dim

    # -- normalised space -------------------------------------------------------------------

    def encode_n(self, goals_n: Tensor, contexts_n: Tensor) -> tuple[Tensor, Tensor]:
        """E(z | c, g): mean and log-variance, each (B, latent_dim)."""
        x = torch.cat([contexts_n, goals_n], -1) if self.spec.conditional else goals_n
        mu, logvar = self.encoder(x).chunk(2, dim=-1)
        return mu, logvar.clamp(-10.0, 5.0)

    def decode_n(self, contexts_n: Tensor, z: Tensor) -> Tensor:
        """D(g | c, z) (the mean), (B, obs_dim); the VAE ignores c."""
        if self.spec.conditional:
            return contexts_n + self.decoder(torch.cat([contexts_n, z], -1))
        return self.decoder(z)

    # -- raw observation space ------------------------------------------------------------

    def encode(self, goals: Tensor, contexts: Tensor) -> tuple[Tensor, Tensor]:
        return self.encode_n(self.normalizer(goals), self.normalizer(contexts))

    def decode(self, contexts: Tensor, z: Tensor) -> Tensor:
        return self.normalizer.denormalize(self.decode_n(self.normalizer(contexts), z))

    def sample(self, contexts: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Next goals for each context, z ~ N(0, I): (B, obs_dim)."""
        z = torch.randn((contexts.shape[0], self.latent_dim), generator=generator)
        return self.decode(contexts, z)

    @staticmethod
    def log_prior(z: Tensor) -> Tensor:
        """log N(z; 0, I) summed over the latent dim: (..., latent_dim) -> (...)."""
        return -0.5 * (z.pow(2).sum(-1) + z.shape[-1] * math.log(2 * math.pi))

    @torch.inference_mode()
    def perturb(self, goals: np.ndarray, contexts: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
        """Paper 4.B.2 / Alg. 1: g' = D(E(g | c) + eps, c), eps ~ N(0, sigma_p^2 I), sigma_p =
        ``scale``, the config's perturb_scale (its default and why: higoc.config.presets).

        The GoalSampler's perturbation hook (with ``scale`` bound): numpy in (B, obs_dim), numpy out.
        """
        sigma = float(scale)
        g = torch.as_tensor(goals, dtype=torch.float32)
        c = torch.as_tensor(contexts, dtype=torch.float32)
        mu, _ = self.encode(g, c)
        eps = torch.as_tensor(rng.standard_normal(mu.shape), dtype=torch.float32) * sigma
        return self.decode(c, mu + eps).numpy().astype(np.float32)


def goal_model_loss(
    model: GoalModel, contexts_n: Tensor, goals_n: Tensor, kl_weight: float, generator: torch.Generator | None
) -> tuple[Tensor, dict[str, Tensor]]:
    """Negative ELBO of the CVAE (paper 4.A; Alg. 1 first loop, "the CVAE objective").

    L = E_q[ ||g_{i+1} - D(g_i, z)||^2 ] + kl_weight * KL(E(z | g_i, g_{i+1}) || N(0, I)),
    a unit-variance Gaussian decoder in normalised space (squared error summed over dims).
    """
    mu, logvar = model.encode_n(goals_n, contexts_n)
    eps = torch.randn(mu.shape, generator=generator)
    z = mu + (0.5 * logvar).exp() * eps
    recon = (model.decode_n(contexts_n, z) - goals_n).pow(2).sum(-1).mean()
    kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1).mean()
    loss = recon + kl_weight * kl
    return loss, {"goal_model/loss": loss.detach(), "goal_model/recon": recon.detach(), "goal_model/kl": kl.detach()}


def make_goal_model(obs_dim: int, kind: str, settings: GoalModelSettings, normalizer: Normalizer) -> GoalModel:
    if kind not in ("cvae", "vae"):
        raise ValueError(f"goal_model: must be 'cvae' or 'vae', got {kind!r}")
    spec = GoalModelSpec(
        obs_dim=obs_dim, latent_dim=settings.latent_dim, hidden_dim=settings.hidden_dim, conditional=(kind == "cvae")
    )
    return GoalModel(spec, normalizer)


def fit_goal_model(
    model: GoalModel,
    sample_pairs: PairSampler,
    settings: GoalModelSettings,
    seed: int,
    on_metric: MetricSink | None = None,
    progress: bool = False,
    *,
    metrics_every: int,
) -> dict[str, float]:
    """Alg. 1, first loop: C gradient steps on (s_t, s_{t+N}) pairs; returns the last metrics."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr)

    def update(step: int) -> dict[str, Tensor]:
        ctx, goals = sample_pairs(settings.batch_size, rng)
        c_n = model.normalizer(torch.as_tensor(ctx, dtype=torch.float32))
        g_n = model.normalizer(torch.as_tensor(goals, dtype=torch.float32))
        loss, metrics = goal_model_loss(model, c_n, g_n, settings.kl_weight, gen)
        check_finite(loss, step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return metrics

    model.train()
    last = train_loop(settings.steps, update, metrics_every, on_metric, progress, "goal model")
    model.eval()
    return last


def goal_model_checkpoint(model: GoalModel) -> dict[str, Any]:
    return {"kind": "goal_model", "format": 1, "spec": asdict(model.spec), "state_dict": state_dict_cpu(model)}


def goal_model_from_checkpoint(ckpt: dict[str, Any]) -> GoalModel:
    # checkpoints written before the perturbation scale was the config's alone carry the spec's
    # perturb_std (always 1.0, and read by no caller that passed perturb_scale): dropped on load
    spec = {k: v for k, v in ckpt["spec"].items() if k != "perturb_std"}
    return module_from_state(lambda: GoalModel(GoalModelSpec(**spec)), ckpt["state_dict"])
