"""HiGoC's terminal value (planner.terminal_value, ours): the planner objective of paper eq. (4)
plus w * V_task(g_H), V_task a flat CQL critic; the fused planner kernel is not used with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from higoc import kernels
from higoc.algos.cql import CQLNets, make_cql_nets
from higoc.algos.goal_models import GoalModel, make_goal_model
from higoc.algos.nets import Normalizer
from higoc.config import GoalModelSettings, PolicySettings
from higoc.planning.agents import HierarchicalAgent, goal_value_fn
from higoc.planning.planner import SubgoalPlanner, TerminalValue, flat_task_value, plan_objective

OBS, ACT, LATENT, N = 5, 2, 3, 4


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _normalizer(seed: int) -> Normalizer:
    rng = np.random.default_rng(seed)
    return Normalizer(OBS, rng.normal(0.0, 1.0, OBS).astype(np.float32), rng.uniform(0.5, 2.0, OBS).astype(np.float32))


def _policy_settings() -> PolicySettings:
    return PolicySettings(
        steps=1,
        hidden_dim=32,
        hidden_layers=2,
        batch_size=8,
        actor_lr=1e-3,
        critic_lr=1e-3,
        discount=0.9,
        tau=0.005,
        cql_alpha=1.0,
        n_action_samples=2,
        metrics_every=1,
    )


def _models(seed: int = 0) -> tuple[CQLNets, CQLNets, GoalModel]:
    """HiGoC's goal-conditioned nets, a flat task critic and a CVAE, each with its own statistics."""
    torch.manual_seed(seed)
    low = make_cql_nets(OBS, ACT, _policy_settings(), True, N, _normalizer(1)).eval()
    flat = make_cql_nets(OBS, ACT, _policy_settings(), False, 1, _normalizer(3)).eval()
    gms = GoalModelSettings(steps=1, latent_dim=LATENT, hidden_dim=32, batch_size=8, lr=1e-3, kl_weight=0.5)
    gm = make_goal_model(OBS, "cvae", gms, _normalizer(2)).eval()
    with torch.no_grad():  # values of order one, so the terms differ visibly
        flat.critic.w_out.mul_(4.0)
    return low, flat, gm


def _task_value_by_hand(flat: CQLNets, gm: GoalModel, s0_n: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """V_task at the last decoded sub-goal g_H, raw observation in between: (P,)."""
    g = s0_n.unsqueeze(0).expand(z.shape[0], -1)
    for i in range(z.shape[1]):
        g = gm.decode_n(g, z[:, i])
    raw = gm.normalizer.denormalize(g)  # (P, obs) the last sub-goal g_H
    x = flat.normalizer(raw)
    a = flat.actor.mean_action(x).unsqueeze(1)  # (P, 1, act)
    return flat.critic(x, a).min(0).values.squeeze(-1)


@pytest.mark.parametrize("weight", [0.3, 2.0])
@pytest.mark.parametrize("horizon", [1, 3])
def test_the_objective_is_the_papers_plus_w_times_the_task_value_of_the_last_subgoal(
    weight: float, horizon: int
) -> None:
    low, flat, gm = _models()
    value = goal_value_fn(low, gm, N)
    terminal = TerminalValue(flat_task_value(flat, gm), weight)
    gen = torch.Generator().manual_seed(7)
    with torch.inference_mode():
        for _ in range(3):
            s0_n = torch.randn(OBS, generator=gen)
            z = torch.randn(16, horizon, LATENT, generator=gen)
            reference, ref_terms = plan_objective(gm, value, s0_n, z, 0.1)
            total, terms = plan_objective(gm, value, s0_n, z, 0.1, terminal)
            v_task = _task_value_by_hand(flat, gm, s0_n, z)
            assert float(v_task.abs().max()) > 0.1  # the term is not vanishingly small
            torch.testing.assert_close(total, reference + weight * v_task, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(terms["terminal_value"], weight * v_task, rtol=1e-5, atol=1e-5)
            assert set(terms) == {*ref_terms, "terminal_value"}
            for name in ref_terms:
                torch.testing.assert_close(terms[name], ref_terms[name])
            torch.testing.assert_close(total, sum(terms.values()), rtol=1e-5, atol=1e-5)


def test_the_terminal_value_steers_the_plan_towards_what_the_task_values() -> None:
    # goals decode as s + z; segment values are indifferent; V_task pays for being near x = 2
    gms = GoalModelSettings(steps=1, latent_dim=1, hidden_dim=8, batch_size=8, lr=1e-3, kl_weight=0.5)
    gm = make_goal_model(1, "cvae", gms, Normalizer(1))
    gm.decode_n = lambda c, z: c + z  # type: ignore[method-assign]

    def flat_segments(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return torch.zeros(x.shape[0])

    def task(g: torch.Tensor) -> torch.Tensor:
        return -(g[:, 0] - 2.0).pow(2)

    def last_goal(terminal: TerminalValue | None) -> float:
        planner = SubgoalPlanner(gm, flat_segments, 2, 128, 12, 5, 1.0, 0.01, 0, "float32", terminal=terminal)
        return float(planner.plan(torch.zeros(1)).subgoals_n[-1, 0])

    assert abs(last_goal(TerminalValue(task, 5.0)) - 2.0) < 0.2
    assert abs(last_goal(None)) < 0.5  # the prior alone keeps it near the start


def test_the_agent_reports_the_mean_task_value_of_its_chosen_last_subgoals() -> None:
    low, flat, gm = _models()
    value = goal_value_fn(low, gm, N)
    terminal = TerminalValue(flat_task_value(flat, gm), 3.0)
    planner = SubgoalPlanner(gm, value, 2, 32, 4, 2, 1.0, 0.1, 0, "float32", terminal=terminal)
    agent = HierarchicalAgent(low, gm, planner, N)
    obs = np.zeros(OBS, dtype=np.float32)
    agent.reset(obs)
    chosen = []
    for _ in range(2 * N):  # two plans
        agent.act(obs)
        if agent._t % N == 1:
            assert agent.last_plan is not None
            with torch.inference_mode():
                g_h = agent.last_plan.subgoals_n[-1:]  # (1, obs) normalised g_H of the chosen plan
                chosen.append(float(flat_task_value(flat, gm)(g_h)[0]))
    metrics = agent.planner_metrics()
    assert metrics["planner/plans"] == 2.0
    assert metrics["planner/terminal_value"] == pytest.approx(sum(chosen) / 2, rel=1e-4, abs=1e-5)
    # without the term, no such metric
    plain = HierarchicalAgent(low, gm, SubgoalPlanner(gm, value, 2, 32, 4, 2, 1.0, 0.1, 0, "float32"), N)
    plain.reset(obs)
    plain.act(obs)
    assert "planner/terminal_value" not in plain.planner_metrics()


def test_the_fused_kernel_is_not_used_with_the_terminal_term() -> None:
    low, flat, gm = _models()
    gm.normalizer = low.normalizer  # what the fused kernel needs to stand in for the reference
    value = goal_value_fn(low, gm, N)
    assert kernels.plan_kernel(gm, value, 0.1) is not None  # these models are the kernel's case
    terminal = TerminalValue(flat_task_value(flat, gm), 1.0)
    assert kernels.plan_kernel(gm, value, 0.1, terminal) is None
    with pytest.raises(ValueError, match="kernel"):
        SubgoalPlanner(
            gm, value, 2, 8, 2, 1, 1.0, 0.1, 0, "float32", kernel=kernels.plan_kernel(gm, value, 0.1), terminal=terminal
        )


@pytest.mark.parametrize("weight", [0.0, -1.0, float("nan"), float("inf")])
def test_a_terminal_value_has_a_finite_positive_weight(weight: float) -> None:
    with pytest.raises(ValueError, match="weight"):
        TerminalValue(lambda g: g[:, 0], weight)


def test_the_task_value_is_a_flat_critic() -> None:
    low, _, gm = _models()
    with pytest.raises(ValueError, match="flat critic"):
        flat_task_value(low, gm)
