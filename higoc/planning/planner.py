"""The HiGoC high level: CEM over latent sub-goal sequences z_1..z_H (paper eq. 4 with the
-lambda log p(z) regulariser of 4.A), decoding sub-goals with the goal model and scoring
them with the low level's goal-conditioned value, plus, where planner.terminal_value > 0, a
terminal value w * V_task(g_H) of the last sub-goal (ours, not the paper's). Fully batched
over the population.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from higoc.algos.cql import CQLNets
from higoc.algos.goal_models import GoalModel
from higoc.algos.iql import IQLNets
from higoc.algos.nets import Normalizer
from higoc.planning.cem import CEMResult, Objective, cem_maximize

# value(x_n (R, obs), g_n (R, obs)) -> (R,): V(x, g) = Q(x, pi(x, g, N), g, N)
ValueFn = Callable[[Tensor, Tensor], Tensor]
# HiGoC's goal-conditioned low level (policy.low_level): CQL's networks or IQL's
LowLevelNets = CQLNets | IQLNets
# task_value(g_n (R, obs)) -> (R,): a task value V_task at sub-goals in the goal model's normalised space
GoalTaskValue = Callable[[Tensor], Tensor]


class PlanKernel(Protocol):
    """A faster search of a planner's own objective: the CEM of cem_maximize with the planner's
    knobs and generator, returning the result and the best sequence's sub-goals (H, obs)."""

    def search(self, planner: SubgoalPlanner, s0_n: Tensor, mean: Tensor, std: Tensor) -> tuple[CEMResult, Tensor]: ...


@dataclass(frozen=True)
class Plan:
    latents: Tensor  # (H, latent_dim)
    subgoals_n: Tensor  # (H, obs_dim) normalised g_1..g_H
    score: float
    terms: dict[str, float]


def decode_chain(goal_model: GoalModel, s0_n: Tensor, z: Tensor) -> Tensor:
    """g_i = D(g_{i-1}, z_i), g_0 = s_0: z (P, H, zd), s0_n (obs,) -> goals (P, H, obs)."""
    p, h, _ = z.shape
    g = s0_n.unsqueeze(0).expand(p, -1)  # (P, obs)
    out = []
    for i in range(h):
        g = goal_model.decode_n(g, z[:, i])
        out.append(g)
    return torch.stack(out, dim=1)  # (P, H, obs)


@dataclass(frozen=True)
class TerminalValue:
    """The terminal term of the planner objective, w * V_task(g_H) (planner.terminal_value = w;
    ours, not the paper's): ``task_value`` is a task value V_task at sub-goals (the flat CQL
    critic on r_env, `flat_task_value`), ``weight`` multiplies it as learned. V_task and the
    segment values V(g_i, g_{i+1}) live on different scales (V_task sums discounted r_env over the
    whole episode, a segment value r_env + beta r_TDM over N steps), and no rescaling is applied:
    a sweep over w is the ablation."""

    task_value: GoalTaskValue
    weight: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and self.weight > 0):
            raise ValueError(
                f"weight: the terminal value's weight must be finite and > 0 (off: no term), got {self.weight}"
            )


def flat_task_value(nets: CQLNets, goal_model: GoalModel) -> GoalTaskValue:
    """V_task(g) = min_e Q_e(g, pi(g)) of flat CQL on r_env (pi's mean action; the value IRIS scores
    its candidates with, higoc.planning.agents.cql_task_value), at goals in the goal model's
    normalised space, mapped into the critic's own normaliser."""
    if nets.spec.goal_conditioned:
        raise ValueError("nets: the task value is a flat critic (spec.goal_conditioned False)")

    def value(g_n: Tensor) -> Tensor:
        return nets.value_n(nets.normalizer(goal_model.normalizer.denormalize(g_n)), None, None)

    return value


def plan_objective(
    goal_model: GoalModel,
    value: ValueFn,
    s0_n: Tensor,
    z: Tensor,
    prior_weight: float,
    terminal: TerminalValue | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The planner's objective, paper eq. (4) over latents with the regulariser of 4.A:

    J(z) = V(s_0, g_1) + sum_{i=1}^{H-1} V(g_i, g_{i+1}) + lambda * sum_{i=1}^{H} log N(z_i; 0, I)
           [+ w * V_task(g_H)],
    g_i = D(g_{i-1}, z_i), g_0 = s_0,

    a sum of named terms. The bracketed terminal term (``terminal``, planner.terminal_value = w)
    is ours, not the paper's: eq. (4) has no value past the last sub-goal, so a task's reward
    further than H x N steps away never enters it (docs/results.md, Table III); V_task is the
    flat task critic on r_env. None (w = 0) is the paper's objective, without the term.
    z (P, H, zd), s0_n (obs,) normalised -> (J (P,), terms {name: (P,)}).
    """
    p, h, _ = z.shape
    goals = decode_chain(goal_model, s0_n, z)  # (P, H, obs)
    starts = torch.cat([s0_n.expand(p, 1, -1), goals[:, :-1]], dim=1)  # (P, H, obs): g_0..g_{H-1}
    # every segment value in one call: rows (P*H, obs)
    v = value(starts.reshape(p * h, -1), goals.reshape(p * h, -1)).float().view(p, h)  # (P, H)
    terms = {
        "first_segment_value": v[:, 0],
        "later_segment_values": v[:, 1:].sum(1),
        "latent_prior": prior_weight * GoalModel.log_prior(z).sum(1),
    }
    if terminal is not None:
        terms["terminal_value"] = terminal.weight * terminal.task_value(goals[:, -1]).float()  # (P,) at g_H
    total = terms["first_segment_value"] + terms["later_segment_values"] + terms["latent_prior"]
    if terminal is not None:
        total = total + terms["terminal_value"]
    return total, terms


def same_normalizer(a: Normalizer, b: Normalizer) -> bool:
    """Whether two normalisers hold the same statistics (the goal model's and the policy's)."""
    return torch.equal(a.mean, b.mean) and torch.equal(a.std, b.std)


class GoalValue:
    """V(x, g) = Q(x, pi(x, g, N), g, N), the segment value of paper eq. (3) (the expected
    sum over N steps of r_env + beta r_TDM, learned by the goal-conditioned critic) for the
    planner, in the goal model's normalised space (a ValueFn). The nets' ``value_n`` at k = N:
    CQL's min_e Q_e(x, pi(x, g, N), g, N), or IQL's expectile value V(x, g, N) with the IQL low
    level (higoc.algos.iql.IQLNets.value_n says why).

    The goal model and the policy are trained on the same dataset and share its statistics, but
    each keeps its own copy; map between them in case they differ. A class, not a closure, so
    that a planner kernel (higoc.kernels.fused_planner) can read the nets it evaluates.
    """

    def __init__(self, nets: LowLevelNets, goal_model: GoalModel, goal_period: int) -> None:
        if not nets.spec.goal_conditioned:
            raise ValueError("nets: the planner's value needs goal-conditioned nets (spec.goal_conditioned)")
        self.nets = nets
        self.goal_model = goal_model
        self.goal_period = goal_period

    def __call__(self, x_n: Tensor, g_n: Tensor) -> Tensor:
        nets, gm = self.nets, self.goal_model
        if not same_normalizer(nets.normalizer, gm.normalizer):
            x_n = nets.normalizer(gm.normalizer.denormalize(x_n))
            g_n = nets.normalizer(gm.normalizer.denormalize(g_n))
        k = torch.full((x_n.shape[0],), float(self.goal_period))
        return nets.value_n(x_n, g_n, k)


class SubgoalPlanner:
    """CEM planner of paper eq. (4): maximise over z_1..z_H

    J(z) = V(s_0, g_1) + sum_{i=1}^{H-1} V(g_i, g_{i+1}) + lambda * sum_{i=1}^{H} log N(z_i; 0, I),

    with g_i = D(g_{i-1}, z_i), g_0 = s_0. The prior term uses N(0, I), not CEM's sampling
    distribution. Each plan warm-starts from the previous one shifted by one segment. With a
    ``terminal`` value (planner.terminal_value > 0; ours) J gains w * V_task(g_H) (`plan_objective`);
    None is the paper's J.

    ``objective`` is the readable form of J, and what the planner searches unless it is given a
    ``kernel``: a faster search of the same J (higoc.kernels.plan_kernel chooses one where the
    pipeline builds the planner, and none where J has the terminal term).
    """

    def __init__(
        self,
        goal_model: GoalModel,
        value: ValueFn,
        horizon: int,
        population: int,
        elites: int,
        iterations: int,
        init_std: float,
        prior_weight: float,
        seed: int,
        compute_dtype: str,
        kernel: PlanKernel | None = None,
        terminal: TerminalValue | None = None,
    ) -> None:
        if compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype: must be float32 or bfloat16, got {compute_dtype!r}")
        self.compute_dtype = compute_dtype
        self.goal_model = goal_model
        self.value = value
        self.horizon = horizon
        self.population = population
        self.elites = elites
        self.iterations = iterations
        self.init_std = init_std
        self.prior_weight = prior_weight
        self.generator = torch.Generator().manual_seed(seed)
        self._warm: Tensor | None = None
        if kernel is not None and terminal is not None:
            raise ValueError("kernel: a planner kernel computes eq. (4) without the terminal term; pass none")
        self.kernel = kernel
        self.terminal = terminal

    def reset(self) -> None:
        self._warm = None

    def objective(self, s0_n: Tensor) -> Objective:
        """J of paper eq. (4) over z (P, H, zd) from s_0 (`plan_objective`), the reference form."""

        def score(z: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
            return plan_objective(self.goal_model, self.value, s0_n, z, self.prior_weight, self.terminal)

        return score

    @torch.inference_mode()
    def plan(self, s0_n: Tensor) -> Plan:
        zd = self.goal_model.latent_dim
        mean = torch.zeros(self.horizon, zd)
        if self._warm is not None:
            # shift by one segment: the old z_2..z_H become z_1..z_{H-1}, a fresh prior mean last
            mean[:-1] = self._warm[1:]
        std = torch.full((self.horizon, zd), self.init_std)
        if self.kernel is not None:
            res, goals = self.kernel.search(self, s0_n, mean, std)
            self._warm = res.latents
            return Plan(latents=res.latents, subgoals_n=goals, score=res.score, terms=res.terms)
        # bf16 matmuls (fp32 weights, autocast) are several times faster on AMX CPUs
        ctx = (
            torch.autocast("cpu", dtype=torch.bfloat16)
            if self.compute_dtype == "bfloat16"
            else contextlib.nullcontext()
        )
        with ctx:
            res = cem_maximize(
                self.objective(s0_n), mean, std, self.population, self.elites, self.iterations, self.generator
            )
            goals = decode_chain(self.goal_model, s0_n, res.latents.unsqueeze(0))[0].float()  # (H, obs)
        self._warm = res.latents
        return Plan(latents=res.latents, subgoals_n=goals, score=res.score, terms=res.terms)
