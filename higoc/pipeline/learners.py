"""How each algorithm of higoc.registry trains its policy and which agent evaluates it.

``train_<algo>(inputs) -> dict``: the policy checkpoint's entries (its networks, and for the
CQL learners the critic path that computed them). ``<algo>_agent(cfg, policy, goal_model)``:
the agent the evaluation protocol runs, and the one a learning curve evaluates. Every network
built here gets the machine's fast kernels (higoc.kernels.install) before it trains.

``LEARNERS`` (at the end) registers them, one ``Learner`` per algorithm of higoc.registry: the
policy stage calls ``LEARNERS[cfg.algo].train``, the evaluation stage ``LEARNERS[cfg.algo].agent``
(higoc.pipeline.stages). The registry keeps the torch-free facts (what a config reads, what is
hashed); this table is where its names meet code. The stacked learners register in
higoc.pipeline.batched.STACKED_LEARNERS.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from higoc import kernels
from higoc.algos.bc import BCPolicy, BCSpec, bc_checkpoint, fit_bc
from higoc.algos.bcq import BCQNets, BCQTrainer, bcq_checkpoint, make_bcq_nets
from higoc.algos.cql import CQLNets, CQLTrainer, TrainBatch, cql_checkpoint, make_cql_nets
from higoc.algos.gcbc import HindsightGoalSampler, goal_normalizer, position_dims
from higoc.algos.goal_models import GoalModel
from higoc.algos.iql import IQLNets, IQLTrainer, iql_checkpoint, make_iql_nets
from higoc.algos.iris import MAX_GOAL_SEGMENTS, FutureGoalSampler, GCBCPolicy, GCBCSpec, fit_gcbc, gcbc_checkpoint
from higoc.algos.nets import Normalizer
from higoc.artifacts import ArtifactError
from higoc.config import ExperimentConfig, PolicySettings
from higoc.data.sampler import GoalBatch, TransitionBatch, relabelled_reward, scaled_reward
from higoc.envs.evaluation import Agent
from higoc.envs.tasks import task_info
from higoc.kernels import critic_path
from higoc.pipeline.inputs import LoadedPolicy, PolicyInputs
from higoc.planning.agents import (
    BCAgent,
    FlatAgent,
    HierarchicalAgent,
    IrisAgent,
    bcq_task_value,
    cql_task_value,
    goal_value_fn,
)
from higoc.planning.planner import SubgoalPlanner, TerminalValue, flat_task_value


def _scales_reward(s: PolicySettings) -> bool:
    return s.reward_scale != 1.0 or s.reward_shift != 0.0


def _goal_batch(b: GoalBatch, s: PolicySettings, beta: float) -> TrainBatch:
    """r_g = (reward_scale * r_env + reward_shift) + beta * r_TDM: the scaling reaches r_env only."""
    rewards = b.rewards
    if _scales_reward(s):
        rewards = relabelled_reward(scaled_reward(b.env_rewards, s.reward_scale, s.reward_shift), b.tdm_rewards, beta)
    return TrainBatch.from_numpy(
        b.observations, b.actions, b.next_observations, rewards, b.dones, b.goals, b.steps_left
    )


def _flat_batch(b: TransitionBatch, s: PolicySettings) -> TrainBatch:
    rewards = scaled_reward(b.rewards, s.reward_scale, s.reward_shift) if _scales_reward(s) else b.rewards
    return TrainBatch.from_numpy(b.observations, b.actions, b.next_observations, rewards, b.dones)


def _cql_entries(inputs: PolicyInputs, nets: CQLNets) -> dict[str, Any]:
    return {
        "cql": cql_checkpoint(nets),
        "critic_path": critic_path(inputs.settings.compute_dtype, nets.critic, inputs.act_dim),
    }


# -- training --------------------------------------------------------------------------------


def train_higoc(inputs: PolicyInputs) -> dict[str, Any]:
    """Alg. 1 second loop: goal-conditioned CQL (or IQL, policy.low_level "iql") on relabelled
    batches (r_env + beta r_TDM), goals perturbed through the goal model with probability eta
    (paper 4.B.2)."""
    cfg, s, gm = inputs.cfg, inputs.settings, inputs.goal_model
    assert cfg.goal_period is not None and cfg.goal_noise_prob is not None
    perturb = None
    if cfg.goal_noise_prob > 0:
        assert gm is not None and cfg.perturb_scale is not None
        perturb = functools.partial(gm.perturb, scale=cfg.perturb_scale)
    sampler = inputs.goal_sampler(perturb)

    def batch(_step: int) -> TrainBatch:
        return _goal_batch(sampler.sample(s.batch_size, inputs.rng), s, sampler.beta)

    if s.low_level == "iql":
        iql = make_iql_nets(inputs.obs_dim, inputs.act_dim, s, inputs.normalizer, goal_period=cfg.goal_period)
        kernels.install(iql)
        curve = (
            inputs.curve(lambda: higoc_agent(cfg, LoadedPolicy("higoc", iql=iql), gm), [iql])
            if gm is not None
            else None
        )
        IQLTrainer(iql, s).fit(
            batch,
            s.steps,
            inputs.sink,
            inputs.progress,
            desc="goal-conditioned IQL",
            after_step=curve,
            checkpoints=inputs.checkpoints,
        )
        return {"iql": iql_checkpoint(iql)}  # no critic_path: IQL's critics score the data's actions only
    nets = make_cql_nets(
        inputs.obs_dim,
        inputs.act_dim,
        s,
        goal_conditioned=True,
        goal_period=cfg.goal_period,
        normalizer=inputs.normalizer,
    )
    kernels.install(nets)
    hooks = (
        inputs.curve(lambda: higoc_agent(cfg, LoadedPolicy("higoc", cql=nets), gm), [nets]) if gm is not None else None
    )
    CQLTrainer(nets, s, seed=cfg.seed).fit(
        batch,
        s.steps,
        inputs.sink,
        inputs.progress,
        desc="goal-conditioned CQL",
        after_step=hooks,
        checkpoints=inputs.checkpoints,
    )
    return _cql_entries(inputs, nets)


def _flat_cql(inputs: PolicyInputs, desc: str, curve: Callable[[CQLNets], Callable[[int], None] | None]) -> CQLNets:
    s = inputs.settings
    sampler = inputs.transitions()
    nets = make_cql_nets(
        inputs.obs_dim, inputs.act_dim, s, goal_conditioned=False, goal_period=1, normalizer=inputs.normalizer
    )
    kernels.install(nets)
    CQLTrainer(nets, s, seed=inputs.cfg.seed).fit(
        lambda _s: _flat_batch(sampler.sample_transitions(s.batch_size, inputs.rng), s),
        s.steps,
        inputs.sink,
        inputs.progress,
        desc=desc,
        after_step=curve(nets),
        checkpoints=inputs.checkpoints,
    )
    return nets


def train_cql(inputs: PolicyInputs) -> dict[str, Any]:
    """Flat CQL on the env reward (no goals)."""
    cfg = inputs.cfg
    nets = _flat_cql(
        inputs, "CQL", lambda nets: inputs.curve(lambda: cql_agent(cfg, LoadedPolicy("cql", cql=nets), None), [nets])
    )
    return _cql_entries(inputs, nets)


def _bcq_value(inputs: PolicyInputs) -> BCQNets:
    """IRIS's task value by BCQ on r_env (policy.iris_value "bcq"; higoc.algos.bcq)."""
    s = inputs.settings
    sampler = inputs.transitions()
    nets = make_bcq_nets(inputs.obs_dim, inputs.act_dim, s, inputs.normalizer)
    kernels.install(nets)
    BCQTrainer(nets, s, seed=inputs.cfg.seed).fit(
        lambda _s: _flat_batch(sampler.sample_transitions(s.batch_size, inputs.rng), s),
        s.steps,
        inputs.sink,
        inputs.progress,
        desc="IRIS task value (BCQ)",
        checkpoints=inputs.checkpoints,
    )
    return nets


def train_iris(inputs: PolicyInputs) -> dict[str, Any]:
    """IRIS: the task value on r_env (flat CQL, or BCQ with policy.iris_value "bcq"), then
    goal-conditioned BC towards future states (its learning curve follows the low level, trained
    after the task value)."""
    cfg, s, gm, ds = inputs.cfg, inputs.settings, inputs.goal_model, inputs.dataset
    assert cfg.goal_period is not None
    value: dict[str, Any]  # the task value's networks, as LoadedPolicy names them
    if s.iris_value == "bcq":
        value = {"bcq": _bcq_value(inputs)}
        entries: dict[str, Any] = {"bcq": bcq_checkpoint(value["bcq"])}
    else:
        value = {"cql": _flat_cql(inputs, "IRIS task value (CQL)", lambda _nets: None)}
        entries = _cql_entries(inputs, value["cql"])
    future = FutureGoalSampler(
        ds.observations,
        ds.next_observations,
        ds.actions,
        ds.episode_starts,
        max_offset=MAX_GOAL_SEGMENTS * cfg.goal_period,
    )
    gcbc = GCBCPolicy(GCBCSpec(inputs.obs_dim, inputs.act_dim, s.hidden_dim, s.hidden_layers), inputs.normalizer)
    kernels.install(gcbc)
    hooks = (
        inputs.curve(lambda: iris_agent(cfg, LoadedPolicy("iris", gcbc=gcbc, **value), gm), [gcbc])
        if gm is not None
        else None
    )
    fit_gcbc(
        gcbc,
        future.sample,
        s.steps,
        s.batch_size,
        s.actor_lr,
        seed=cfg.seed,
        on_metric=inputs.sink,
        metrics_every=s.metrics_every,
        progress=inputs.progress,
        after_step=hooks,
        compute_dtype=s.compute_dtype,
        checkpoints=inputs.checkpoints,
    )
    return {**entries, "gcbc": gcbc_checkpoint(gcbc)}


def _train_bc_network(
    inputs: PolicyInputs,
    sample: Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]],
    normalizer: Normalizer,
    agent: AgentFn,
) -> dict[str, Any]:
    """BC's network fitted on ``sample(batch_size, rng)`` = (obs, actions), its curve by ``agent``."""
    cfg, s = inputs.cfg, inputs.settings
    bc = BCPolicy(BCSpec(inputs.obs_dim, inputs.act_dim, s.hidden_dim, s.hidden_layers), normalizer)
    kernels.install(bc)
    fit_bc(
        bc,
        sample,
        s.steps,
        s.batch_size,
        s.actor_lr,
        seed=cfg.seed,
        on_metric=inputs.sink,
        metrics_every=s.metrics_every,
        progress=inputs.progress,
        after_step=inputs.curve(lambda: agent(cfg, LoadedPolicy("bc", bc=bc), None), [bc]),
        compute_dtype=s.compute_dtype,
        checkpoints=inputs.checkpoints,
    )
    return {"bc": bc_checkpoint(bc)}


def transition_data(
    inputs: PolicyInputs,
) -> tuple[Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]], Normalizer]:
    """BC's batches and normaliser: (obs, actions) of the dataset's plain transitions."""
    sampler = inputs.transitions()

    def flat_pairs(n: int, r: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        b = sampler.sample_transitions(n, r)
        return b.observations, b.actions

    return flat_pairs, inputs.normalizer


def train_bc(inputs: PolicyInputs) -> dict[str, Any]:
    """Behaviour cloning of the dataset's actions."""
    sample, normalizer = transition_data(inputs)
    return _train_bc_network(inputs, sample, normalizer, bc_agent)


def hindsight_data(
    inputs: PolicyInputs,
) -> tuple[Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]], Normalizer]:
    """GCBC's batches and normaliser (higoc.algos.gcbc): the dataset's steps with the
    observation's goal dimensions (the task's goal in undirected data) relabelled by the
    position of a later state of the same trajectory, and the goal dimensions normalised with
    the position's statistics."""
    info = task_info(inputs.cfg.task)
    position = position_dims(info.distance_weights)
    d = inputs.dataset
    sampler = HindsightGoalSampler(
        d.observations, d.next_observations, d.actions, d.episode_starts, info.goal_dims, position
    )
    return sampler.sample, goal_normalizer(inputs.normalizer, info.goal_dims, position)


def train_gcbc(inputs: PolicyInputs) -> dict[str, Any]:
    """Goal-conditioned BC (higoc.algos.gcbc): BC's network and loss on hindsight-relabelled
    goals; at evaluation it acts on the env's observation, the task's goal in it (BC's agent)."""
    sample, normalizer = hindsight_data(inputs)
    return _train_bc_network(inputs, sample, normalizer, gcbc_agent)


def train_iql(inputs: PolicyInputs) -> dict[str, Any]:
    """Flat IQL on the env reward (higoc.algos.iql), expectile and temperature from policy settings."""
    cfg, s = inputs.cfg, inputs.settings
    sampler = inputs.transitions()
    nets = make_iql_nets(inputs.obs_dim, inputs.act_dim, s, inputs.normalizer)
    kernels.install(nets)
    IQLTrainer(nets, s).fit(
        lambda _s: _flat_batch(sampler.sample_transitions(s.batch_size, inputs.rng), s),
        s.steps,
        inputs.sink,
        inputs.progress,
        desc="IQL",
        after_step=inputs.curve(lambda: iql_agent(cfg, LoadedPolicy("iql", iql=nets), None), [nets]),
        checkpoints=inputs.checkpoints,
    )
    # no critic_path: IQL's critics score the data's actions only, never CQL's sampled ones
    return {"iql": iql_checkpoint(nets)}


# -- evaluation agents -----------------------------------------------------------------------


def _needs(value: Any, what: str) -> Any:
    if value is None:
        raise ArtifactError(f"no {what}")
    return value


def higoc_agent(cfg: ExperimentConfig, policy: LoadedPolicy, goal_model: GoalModel | None) -> Agent:
    """Alg. 2: the CEM sub-goal planner over the goal model, the goal-conditioned CQL (or IQL,
    policy.low_level "iql") actor below, its value V(s, g) at k = N the planner's; with
    planner.terminal_value = w > 0, w * V_task(g_H) too, V_task the flat CQL critic of
    ``policy.task_critic`` (another run's artifact), and the reference objective (no kernel)."""
    assert cfg.planner is not None and cfg.goal_period is not None and cfg.horizon is not None
    assert cfg.policy is not None and cfg.prior_weight is not None
    iql = cfg.policy.low_level == "iql"
    nets: CQLNets | IQLNets = _needs(policy.iql, "iql networks") if iql else _needs(policy.cql, "cql networks")
    gm: GoalModel = _needs(goal_model, "goal model")
    p = cfg.planner
    value = goal_value_fn(nets, gm, cfg.goal_period)
    prior_weight = cfg.prior_weight
    terminal = None
    if cfg.reads_task_critic:
        critic: CQLNets = _needs(policy.task_critic, "task critic (planner.terminal_value > 0)")
        terminal = TerminalValue(flat_task_value(critic, gm), p.terminal_value)
    planner = SubgoalPlanner(
        gm,
        value,
        cfg.horizon,
        p.population,
        p.elites,
        p.iterations,
        p.init_std,
        prior_weight,
        seed=cfg.seed,
        compute_dtype=cfg.policy.compute_dtype,
        kernel=kernels.plan_kernel(gm, value, prior_weight, terminal),
        terminal=terminal,
    )
    return HierarchicalAgent(nets, gm, planner, cfg.goal_period)


def cql_agent(cfg: ExperimentConfig, policy: LoadedPolicy, goal_model: GoalModel | None) -> Agent:
    return FlatAgent(_needs(policy.cql, "cql networks"))


def iris_agent(cfg: ExperimentConfig, policy: LoadedPolicy, goal_model: GoalModel | None) -> Agent:
    """IRIS: goal candidates from the goal model scored by the task value (CQL's or BCQ's, as
    policy.iris_value says), GCBC towards the best."""
    assert cfg.planner is not None and cfg.goal_period is not None and cfg.horizon is not None
    assert cfg.policy is not None
    s = cfg.policy
    if s.iris_value == "bcq":
        value = bcq_task_value(_needs(policy.bcq, "bcq networks"), s.bcq_samples, s.bcq_lambda)
    else:
        value = cql_task_value(_needs(policy.cql, "cql networks"))
    gcbc: GCBCPolicy = _needs(policy.gcbc, "gcbc network")
    gm: GoalModel = _needs(goal_model, "goal model")
    return IrisAgent(gm, value, gcbc, cfg.horizon, cfg.goal_period, cfg.planner.population, seed=cfg.seed)


def bc_agent(cfg: ExperimentConfig, policy: LoadedPolicy, goal_model: GoalModel | None) -> Agent:
    return BCAgent(_needs(policy.bc, "bc network"))


def gcbc_agent(cfg: ExperimentConfig, policy: LoadedPolicy, goal_model: GoalModel | None) -> Agent:
    """BC's agent on GCBC's network: the env's observation holds the task's goal, its command."""
    return bc_agent(cfg, policy, goal_model)


def iql_agent(cfg: ExperimentConfig, policy: LoadedPolicy, goal_model: GoalModel | None) -> Agent:
    """The actor's mean action tanh(mu(s)), as the authors evaluate (sample_actions at temperature 0)."""
    return FlatAgent(_needs(policy.iql, "iql networks"))


# -- the table the stages read ---------------------------------------------------------------

TrainFn = Callable[[PolicyInputs], dict[str, Any]]
AgentFn = Callable[[ExperimentConfig, LoadedPolicy, GoalModel | None], Agent]


@dataclass(frozen=True)
class Learner:
    """One algorithm's code: ``train(inputs) -> dict`` (the policy checkpoint's entries) and
    ``agent(cfg, policy, goal_model) -> Agent`` (the evaluation protocol's agent)."""

    train: TrainFn
    agent: AgentFn


LEARNERS: dict[str, Learner] = {
    "higoc": Learner(train_higoc, higoc_agent),
    "cql": Learner(train_cql, cql_agent),
    "iris": Learner(train_iris, iris_agent),
    "bc": Learner(train_bc, bc_agent),
    "gcbc": Learner(train_gcbc, gcbc_agent),
    "iql": Learner(train_iql, iql_agent),
}
