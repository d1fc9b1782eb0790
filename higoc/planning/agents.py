"""Agents that the evaluation protocol runs (higoc.envs.evaluation.Agent: reset(obs), act(obs)):
the HiGoC hierarchical agent (Alg. 2; a CQL or an IQL low level), flat CQL and IQL, IRIS (with a CQL or a BCQ task value) and
behaviour cloning. Deterministic at evaluation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from higoc.algos.bc import BCPolicy
from higoc.algos.bcq import BCQNets
from higoc.algos.cql import CQLNets
from higoc.algos.goal_models import GoalModel
from higoc.algos.iris import GCBCPolicy
from higoc.planning.planner import GoalValue, LowLevelNets, Plan, SubgoalPlanner, decode_chain


def _obs_tensor(obs: np.ndarray) -> Tensor:
    return torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)  # (1, obs_dim)


class MeanActor(Protocol):
    """A flat learner's networks that give the actor's deterministic action (CQLNets, IQLNets)."""

    def act_mean(self, obs: Tensor) -> Tensor: ...


class FlatAgent:
    """Flat CQL or IQL: a = tanh(mean of pi(a | s))."""

    def __init__(self, nets: MeanActor) -> None:
        self.nets = nets

    def reset(self, obs: np.ndarray) -> None:
        pass

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.nets.act_mean(_obs_tensor(obs))[0].numpy().astype(np.float32)


class BCAgent:
    """Behaviour cloning: a = tanh(f(s))."""

    def __init__(self, policy: BCPolicy) -> None:
        self.policy = policy

    def reset(self, obs: np.ndarray) -> None:
        pass

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.policy.act(_obs_tensor(obs))[0].numpy().astype(np.float32)


class HierarchicalAgent:
    """Alg. 2: every N steps solve eq. (4) by CEM for g_1, then act on (s, g_1, k), k = N..1, with
    the low level's mean action (CQL's or IQL's goal-conditioned actor)."""

    def __init__(self, nets: LowLevelNets, goal_model: GoalModel, planner: SubgoalPlanner, goal_period: int) -> None:
        self.nets = nets
        self.goal_model = goal_model
        self.planner = planner
        self.goal_period = goal_period
        self._t = 0
        self._goal_n: Tensor | None = None
        self.last_plan: Plan | None = None
        self.plans = 0  # over the agent's life, for the planner/ metrics
        self.plan_seconds = 0.0
        self.plan_score_sum = 0.0
        self.terminal_value_sum = 0.0  # V_task(g_H) of the chosen plans, unweighted (planner.terminal_value > 0)

    def reset(self, obs: np.ndarray) -> None:
        self._t = 0
        self._goal_n = None
        self.planner.reset()

    def planner_metrics(self) -> dict[str, float]:
        """planner/plans, mean_plan_ms, mean_best_value (J of the chosen plans), and with a
        terminal value planner/terminal_value: the mean V_task(g_H) of the chosen plans, as the
        task critic learned it (not times w), beside the segment values it is weighed against."""
        if self.plans == 0:
            return {}
        metrics = {
            "planner/plans": float(self.plans),
            "planner/mean_plan_ms": 1000.0 * self.plan_seconds / self.plans,
            "planner/mean_best_value": self.plan_score_sum / self.plans,
        }
        if self.planner.terminal is not None:
            metrics["planner/terminal_value"] = self.terminal_value_sum / self.plans
        return metrics

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        o = _obs_tensor(obs)
        s_n = self.nets.normalizer(o)  # (1, obs_dim)
        j = self._t % self.goal_period
        if j == 0 or self._goal_n is None:
            t0 = time.perf_counter()
            self.last_plan = self.planner.plan(self.goal_model.normalizer(o)[0])
            self.plan_seconds += time.perf_counter() - t0
            self.plan_score_sum += self.last_plan.score
            if self.planner.terminal is not None:
                self.terminal_value_sum += self.last_plan.terms["terminal_value"] / self.planner.terminal.weight
            g1 = self.goal_model.normalizer.denormalize(self.last_plan.subgoals_n[:1])  # (1, obs_dim) raw g_1
            self._goal_n = self.nets.normalizer(g1)
            self.plans += 1
        k = torch.tensor([float(self.goal_period - j)])  # steps left in the segment
        x = self.nets.features_n(s_n, self._goal_n, k)
        self._t += 1
        return self.nets.actor.mean_action(x)[0].numpy().astype(np.float32)


# IRIS's task value V_env at raw observations (P, obs_dim) -> (P,), drawing what it samples
# from the generator it is handed (the agent's): cql_task_value or bcq_task_value
TaskValue = Callable[[Tensor, torch.Generator], Tensor]


def cql_task_value(nets: CQLNets) -> TaskValue:
    """V_env(s) = min_e Q_e(s, pi(s)) of flat CQL, pi's mean action (policy.iris_value "cql");
    draws nothing."""

    def value(obs: Tensor, generator: torch.Generator) -> Tensor:
        return nets.value_n(nets.normalizer(obs), None, None)

    return value


def bcq_task_value(nets: BCQNets, samples: int, soft_clip: float) -> TaskValue:
    """V_env(s) = max over ``samples`` perturbed VAE actions of BCQ's soft-clipped twin Q
    (higoc.algos.bcq.BCQNets.value; policy.iris_value "bcq")."""

    def value(obs: Tensor, generator: torch.Generator) -> Tensor:
        return nets.value(obs, samples, soft_clip, generator)

    return value


class IrisAgent:
    """IRIS: every N steps decode `population` chains of H goals from the current state with the
    goal model (z ~ N(0, I)), score each chain's final goal with the task value V_env(g) (the
    value AT the candidate: flat CQL's Q_env(g, pi_env(g)) or BCQ's, a TaskValue), and hand the
    best one to the goal-conditioned BC policy until the next replan.
    """

    def __init__(
        self,
        goal_model: GoalModel,
        task_value: TaskValue,
        low_level: GCBCPolicy,
        horizon: int,
        goal_period: int,
        population: int,
        seed: int,
    ) -> None:
        self.goal_model = goal_model
        self.task_value = task_value
        self.low_level = low_level
        self.horizon = horizon
        self.goal_period = goal_period
        self.population = population
        self.generator = torch.Generator().manual_seed(seed)
        self._t = 0
        self._goal: Tensor | None = None  # raw observation space, (1, obs_dim)

    def reset(self, obs: np.ndarray) -> None:
        self._t = 0
        self._goal = None

    @torch.inference_mode()
    def propose(self, obs: Tensor) -> Tensor:
        """obs (1, obs_dim) raw -> the best candidate goal (1, obs_dim) raw."""
        gm = self.goal_model
        s_n = gm.normalizer(obs)[0]
        z = torch.randn((self.population, self.horizon, gm.latent_dim), generator=self.generator)
        chains_n = decode_chain(gm, s_n, z)  # (P, H, obs)
        candidates = gm.normalizer.denormalize(chains_n[:, -1])  # (P, obs) raw
        v = self.task_value(candidates, self.generator)  # (P,)
        return candidates[int(torch.argmax(v))].unsqueeze(0)

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        o = _obs_tensor(obs)
        if self._t % self.goal_period == 0 or self._goal is None:
            self._goal = self.propose(o)
        self._t += 1
        return self.low_level.act(o, self._goal)[0].numpy().astype(np.float32)


def goal_value_fn(nets: LowLevelNets, goal_model: GoalModel, goal_period: int) -> GoalValue:
    """V(x, g) at k = N for the planner (CQL: Q(x, pi(x, g, N), g, N); IQL: V(x, g, N)), in the goal
    model's normalised space (a GoalValue, whose nets a planner kernel can read)."""
    return GoalValue(nets, goal_model, goal_period)
