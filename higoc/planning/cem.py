"""The cross-entropy method over latent sequences: the optimiser of the planner's objective
(paper eq. 4; "we follow the convention to use the cross-entropy method").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

# objective(z (P, H, zd)) -> (scores (P,), named terms {name: (P,)})
Objective = Callable[[Tensor], tuple[Tensor, dict[str, Tensor]]]


@dataclass(frozen=True)
class CEMResult:
    latents: Tensor  # (H, latent_dim): the best sequence found
    score: float
    terms: dict[str, float]  # the objective's named terms for the best sequence
    mean: Tensor  # (H, latent_dim): the final sampling mean (the next warm start)


def cem_maximize(
    objective: Objective,
    mean: Tensor,
    std: Tensor,
    population: int,
    elites: int,
    iterations: int,
    generator: torch.Generator,
    on_best: Callable[[int], None] | None = None,
) -> CEMResult:
    """Cross-entropy method: sample N(mean, std^2), refit to the elites, keep the best ever seen.

    on_best(i) is called when row i of the batch just scored is the best so far, so that a caller
    whose objective computes more than the score (the fused planner's decoded sub-goals) can keep
    it for that row instead of computing it again."""
    h, zd = mean.shape
    best_score = -float("inf")
    best_z = mean.clone()
    best_terms: dict[str, float] = {}
    for _ in range(iterations):
        eps = torch.randn((population, h, zd), generator=generator)
        z = torch.addcmul(mean, std, eps)  # (P, H, zd): mean + std * eps in one kernel
        scores, terms = objective(z)
        top = torch.topk(scores, elites).indices
        elite = z[top]  # (elites, H, zd)
        mean = elite.mean(0)
        std = elite.std(0, unbiased=False).clamp_min(1e-3)
        i = int(top[0])
        if float(scores[i]) > best_score:
            best_score = float(scores[i])
            best_z = z[i].clone()
            best_terms = {k: float(v[i]) for k, v in terms.items()}
            if on_best is not None:
                on_best(i)
    return CEMResult(latents=best_z, score=best_score, terms=best_terms, mean=mean)
