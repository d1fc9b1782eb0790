"""The CEM planner of paper eq. (4) on hand-built values and decoders (no environments)."""

from __future__ import annotations

import pytest
import torch

from higoc.algos.goal_models import make_goal_model
from higoc.algos.nets import Normalizer
from higoc.config import GoalModelSettings
from higoc.planning.cem import cem_maximize
from higoc.planning.planner import SubgoalPlanner

torch.set_num_threads(1)


def _gm_settings(**kw: object) -> GoalModelSettings:
    base = dict(steps=400, latent_dim=2, hidden_dim=64, batch_size=128, lr=1e-3, kl_weight=0.5)
    base.update(kw)
    return GoalModelSettings(**base)  # type: ignore[arg-type]


def test_cem_finds_the_maximum_of_a_known_function() -> None:
    target = torch.tensor([[1.5, -0.5], [0.3, 2.0], [-1.0, 0.7]])  # (H=3, zd=2)

    def objective(z: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        d = -(z - target).pow(2).sum((1, 2))
        return d, {"neg_sq_dist": d}

    res = cem_maximize(
        objective,
        torch.zeros(3, 2),
        torch.full((3, 2), 1.0),
        population=256,
        elites=25,
        iterations=12,
        generator=torch.Generator().manual_seed(0),
    )
    assert torch.allclose(res.latents, target, atol=0.1), res.latents
    assert res.score > -0.02
    assert res.terms["neg_sq_dist"] == pytest.approx(res.score)


def test_planner_prefers_high_value_goals() -> None:
    # goals decode as s + z (a hand-built "decoder"); the value rewards reaching x = +3 quickly
    torch.manual_seed(0)
    gm = make_goal_model(1, "cvae", _gm_settings(latent_dim=1, hidden_dim=8), Normalizer(1))
    with torch.no_grad():
        for p in gm.decoder.parameters():
            p.zero_()
        gm.decoder[-1].weight.zero_()
    gm.decode_n = lambda c, z: c + z  # type: ignore[method-assign]

    def value(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return -(g - 3.0).abs().squeeze(-1) - 0.5 * (g - x).pow(2).squeeze(-1)

    planner = SubgoalPlanner(
        gm,
        value,
        horizon=3,
        population=256,
        elites=20,
        iterations=6,
        init_std=1.0,
        prior_weight=0.01,
        seed=0,
        compute_dtype="float32",
    )
    plan = planner.plan(torch.zeros(1))
    assert plan.subgoals_n.shape == (3, 1)
    # brute force over a grid of (g_1, g_2, g_3): CEM must come within a small margin of the best
    grid = torch.arange(0.0, 3.51, 0.05)
    g = torch.cartesian_prod(grid, grid, grid)  # (R, 3)
    z = torch.diff(torch.cat([torch.zeros(len(g), 1), g], 1), dim=1)  # (R, 3)
    prev = torch.cat([torch.zeros(len(g), 1), g[:, :-1]], 1)
    seg = value(prev.reshape(-1, 1), g.reshape(-1, 1)).view(-1, 3).sum(1)
    best = float((seg + 0.01 * gm.log_prior(z.unsqueeze(-1)).sum(1)).max())
    assert plan.score >= best - 0.05
    assert plan.score <= best + 0.05  # the grid is fine enough that CEM cannot beat it by much
    assert float(plan.subgoals_n[0]) < float(plan.subgoals_n[1]) < float(plan.subgoals_n[2]) <= 3.2
    assert set(plan.terms) == {"first_segment_value", "later_segment_values", "latent_prior"}
    assert plan.score == pytest.approx(sum(plan.terms.values()), abs=1e-4)
