"""What a learner works from and what it hands back, shared by the stages and the learners.

``PolicyInputs``: the dataset, its normalizer, the batches' generator, the metric sink and the
goal model a policy stage gives an algorithm's ``train`` (higoc.pipeline.learners). ``LoadedPolicy``:
the networks a policy artifact holds, which an algorithm's agent function evaluates.
``LearningCurve``: the evaluation protocol run every policy.eval_every steps while a policy trains.
Below higoc.pipeline.stages and higoc.pipeline.learners, so neither imports the other for these.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from higoc.algos.bc import BCPolicy
from higoc.algos.bcq import BCQNets
from higoc.algos.cql import CQLNets
from higoc.algos.goal_models import GoalModel
from higoc.algos.iql import IQLNets
from higoc.algos.iris import GCBCPolicy
from higoc.algos.nets import Checkpoints, MetricSink, Normalizer
from higoc.config import ExperimentConfig, PolicySettings

if TYPE_CHECKING:
    from higoc.data.datasets import Dataset
    from higoc.data.sampler import GoalSampler, TransitionSampler
    from higoc.envs.evaluation import Agent

PerturbFn = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]


def transition_sampler(cfg: ExperimentConfig, dataset: Dataset) -> TransitionSampler:
    """Plain transitions (the flat learners', IRIS's task value's) and (s_t, s_{t+N}) goal pairs
    (the goal model's; N where the algorithm has one): no relabelling knob is read."""
    from higoc.data.sampler import TransitionSampler

    return TransitionSampler(dataset, cfg.goal_period)


def goal_sampler(cfg: ExperimentConfig, dataset: Dataset, perturb: PerturbFn | None) -> GoalSampler:
    """HiGoC's relabelled batches (paper 4.B, Alg. 1), every knob from the config; goals perturbed
    through ``perturb`` with probability goal_noise_prob (no hook, as with eta = 0: none is)."""
    from higoc.data.sampler import GoalSampler
    from higoc.envs.tasks import task_info

    assert cfg.goal_period is not None and cfg.beta is not None and cfg.goal_noise_prob is not None
    assert cfg.future_goal_prob is not None and cfg.crash_penalty is not None, f"algo {cfg.algo!r} relabels no goals"
    return GoalSampler(
        dataset,
        task_info(cfg.task).distance_weights,
        goal_period=cfg.goal_period,
        beta=cfg.beta,
        goal_noise_prob=cfg.goal_noise_prob if perturb is not None else 0.0,
        future_goal_prob=cfg.future_goal_prob,
        crash_penalty=cfg.crash_penalty,
        perturb=perturb,
    )


class LearningCurve:
    """The learning curve of a policy stage (policy.eval_every > 0): every eval_every gradient
    steps, the evaluation protocol on policy.eval_episodes episodes with the agent as it is
    now, reported as curve/normalized_score, curve/collision_rate, curve/success_rate and
    curve/mean_return at that step. Evaluation seeds are the run's (the same episodes at every
    point); torch's generator is forked around it, so training draws what it would without."""

    def __init__(
        self,
        cfg: ExperimentConfig,
        dataset: Dataset,
        sink: MetricSink,
        agent: Callable[[], Agent],
        modules: list[torch.nn.Module],
    ) -> None:
        assert cfg.policy is not None
        self.cfg = cfg
        self.every = cfg.policy.eval_every
        self.episodes = cfg.policy.eval_episodes
        self.random_return = dataset.meta.random_return
        self.expert_return = dataset.meta.expert_return
        self.sink = sink
        self.agent = agent
        self.modules = modules

    def __call__(self, step: int) -> None:
        if self.every <= 0 or step % self.every != 0:
            return
        from higoc.envs.evaluation import evaluate

        for m in self.modules:
            m.eval()
        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.cfg.seed)
                res = evaluate(
                    self.agent(), self.cfg.task, self.episodes, self.cfg.seed, self.random_return, self.expert_return
                )
        finally:
            for m in self.modules:
                m.train()
        for name, value in res.metrics().items():
            self.sink("curve/" + name.split("/", 1)[1], step, float(value))


@dataclass(frozen=True)
class LoadedPolicy:
    """A policy artifact's networks: ``cql`` for higoc, cql and iris (its task value), ``gcbc``
    for iris, ``bc`` for bc, ``iql`` for iql and for higoc with policy.low_level "iql" (in place
    of ``cql``), ``bcq`` for iris with policy.iris_value "bcq"
    (its task value in place of ``cql``). ``task_critic``: not the artifact's own but another
    run's flat CQL networks, the terminal value V_task of HiGoC's planner where
    planner.terminal_value > 0 (higoc.pipeline.stages.load_agent adds it)."""

    algo: str
    cql: CQLNets | None = None
    gcbc: GCBCPolicy | None = None
    bc: BCPolicy | None = None
    iql: IQLNets | None = None
    bcq: BCQNets | None = None
    task_critic: CQLNets | None = None


@dataclass(frozen=True)
class PolicyInputs:
    """What an algorithm's ``train`` (higoc.pipeline.learners.LEARNERS, and the stacked learners of
    higoc.pipeline.batched) works from."""

    cfg: ExperimentConfig
    dataset: Dataset
    normalizer: Normalizer  # the dataset's statistics, shared by every network of the policy
    rng: np.random.Generator  # the batches' draws, seeded by cfg.seed
    sink: MetricSink
    progress: bool
    goal_model: GoalModel | None  # where cfg.policy_reads_goal_model
    checkpoints: Checkpoints | None = None  # the stage's resumable state (higoc.pipeline.resume)

    @property
    def settings(self) -> PolicySettings:
        assert self.cfg.policy is not None
        return self.cfg.policy

    @property
    def obs_dim(self) -> int:
        return int(self.dataset.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.dataset.actions.shape[1])

    def transitions(self) -> TransitionSampler:
        """The dataset's plain transitions (`transition_sampler`)."""
        return transition_sampler(self.cfg, self.dataset)

    def goal_sampler(self, perturb: PerturbFn | None) -> GoalSampler:
        """The dataset relabelled with goals (`goal_sampler`), perturbed through ``perturb``."""
        return goal_sampler(self.cfg, self.dataset, perturb)

    def curve(self, agent: Callable[[], Agent], modules: list[torch.nn.Module]) -> LearningCurve:
        """The learning curve of ``agent()`` (policy.eval_every > 0), ``modules`` in eval mode
        while it runs."""
        return LearningCurve(self.cfg, self.dataset, self.sink, agent, modules)
