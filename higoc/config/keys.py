"""The stage keys: each stage's artifact keyed by the hash of exactly the fields its output
depends on, and the code and task versions hashed with them (higoc.config's keys).

A key is a function of a resolved config (ExperimentConfig's key methods call these). A new
config field at its default leaves every key as it was (POLICY_FIELDS_KEYED_WHEN_SET), so
earlier studies' artifacts stay valid.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Protocol

from higoc.config.schema import (
    ANT_RUN_SEED,
    SAC_RULE_FIELDS,
    TASKS,
    DataSettings,
    EvalSettings,
    GoalModelSettings,
    PlannerSettings,
    PolicySettings,
)
from higoc.registry import ALGORITHM_SETTINGS, Algorithm

# The version of the code that produces each stage's artifact, hashed into its key: bumped with
# every change of a stage's numerics (collection, training, planning, evaluation), so an
# artifact made by older code is never reused for a config that would now give other results.
# "behaviour": the SAC run a sac dataset is recorded from (higoc.algos.sac), its own cached artifact.
STAGE_VERSIONS: dict[str, int] = {"dataset": 2, "goal_model": 2, "policy": 2, "evaluation": 2, "behaviour": 1}
# A task whose episodes changed (its rules, not the code's speed) after artifacts were built
# on it: hashed into its dataset key, so its own artifacts rebuild and every other task's stay.
# intersection 1: after arriving, driving on past the exit road's end no longer counts as
# leaving the road (higoc.envs.driving.DrivingTask.step). Every driving task +1: leaving the road
# is judged by position against every lane, not against highway-env's lane of the ego (the
# closest by position and heading; higoc.envs.driving.off_road). roundabout and roundabout-lane
# 2: the reward pays speed from standstill to the lane's limit (weight 3 against a crash's -1;
# higoc.envs.driving.ROUNDABOUT_REWARD_WEIGHTS), where before every surviving step at up to
# 8 m/s paid the same 0.833 and the return was survival time.
TASK_VERSIONS: dict[str, int] = {"intersection": 2, "roundabout": 2, "roundabout-lane": 2}
# PolicySettings fields added after policies were trained, each with the default that computes
# what the code computed before the field existed: hashed into the policy key only when set.
POLICY_FIELDS_KEYED_WHEN_SET: dict[str, Any] = {
    "target_entropy": None,
    "cql_target_gap": None,
    "cql_dual_lr": None,
    "reward_scale": 1.0,
    "reward_shift": 0.0,
    "iris_value": "cql",
    "low_level": "cql",
}
# PlannerSettings fields added after evaluations were run, each with the default that computes
# what the code computed before the field existed: hashed into the evaluation key only when set.
PLANNER_FIELDS_KEYED_WHEN_SET: dict[str, Any] = {"terminal_value": 0.0}
# The knobs of IRIS's BCQ task value (PolicySettings.iris_value "bcq", higoc.algos.bcq): read
# by nothing else, so hashed into the policy key only where iris_value is "bcq".
BCQ_SETTINGS: tuple[str, ...] = ("bcq_lr", "bcq_perturbation", "bcq_lambda", "bcq_samples")


class Keyed(Protocol):
    """What the keys read of a resolved config (higoc.config.experiment.ExperimentConfig); the
    algorithm's top-level knobs (Algorithm.policy_fields) are read by name."""

    @property
    def task(self) -> str: ...
    @property
    def quality(self) -> str: ...
    @property
    def algo(self) -> str: ...
    @property
    def seed(self) -> int: ...
    @property
    def goal_period(self) -> int | None: ...
    @property
    def goal_model(self) -> str | None: ...
    @property
    def goal_noise_prob(self) -> float | None: ...
    @property
    def perturb_scale(self) -> float | None: ...
    @property
    def horizon(self) -> int | None: ...
    @property
    def prior_weight(self) -> float | None: ...
    @property
    def data(self) -> DataSettings | None: ...
    @property
    def goal_model_train(self) -> GoalModelSettings | None: ...
    @property
    def policy(self) -> PolicySettings | None: ...
    @property
    def planner(self) -> PlannerSettings | None: ...
    @property
    def evaluation(self) -> EvalSettings | None: ...
    @property
    def algorithm(self) -> Algorithm: ...
    @property
    def uses_goal_model(self) -> bool: ...
    @property
    def policy_reads_goal_model(self) -> bool: ...
    def task_critic_key(self) -> str | None: ...


# -- stage keys: each the hash of exactly what that stage's output depends on ---------


def behaviour_run(cfg: Keyed) -> tuple[str, int] | None:
    """The task and seed of the SAC run behind a config's data (None where there is none): a
    sac dataset's run is on the config's task with the data seed; an antmaze dataset's is the
    goal-reaching ant's, on its task (data.sac.ant_task) with ANT_RUN_SEED, whatever the maze and data seed."""
    assert cfg.data is not None
    if cfg.data.sac is None:
        return None
    if TASKS[cfg.task] == "antmaze":
        return cfg.data.sac.ant_task, ANT_RUN_SEED
    return cfg.task, cfg.data.seed


def behaviour_key(cfg: Keyed) -> str | None:
    """The key of the SAC run a dataset is recorded from (None for behaviours without one):
    the run's task (`behaviour_run`) and its version, the run's settings (data.sac without
    SAC_RULE_FIELDS; with ``stop_when_flat``, the run's own and the flattening test's
    expert_window and expert_tolerance) and its seed. The expert, medium and medium-replay datasets of one task
    share it; so do every antmaze dataset of one ant (its task is data.sac.ant_task)."""
    run_of = behaviour_run(cfg)
    if run_of is None:
        return None
    assert cfg.data is not None and cfg.data.sac is not None
    task, seed = run_of
    run = cfg.data.sac.model_dump(mode="json")
    if not run["crash_penalty"]:
        # the task's reward alone, as every run before the field: its key stays
        del run["crash_penalty"]
    del run["ant_task"]  # the run's task, hashed as its task below
    if run["stop_when_flat"]:
        # the flattening test then ends the run: its two fields decide what it computes
        del run["medium_band"]
    else:
        # a run to its budget, as every run before the field: its key stays
        del run["stop_when_flat"]
        for name in SAC_RULE_FIELDS:
            del run[name]
    fields: dict[str, Any] = {
        "stage": "behaviour",
        "version": STAGE_VERSIONS["behaviour"],
        "task": task,
        "sac": run,
        "seed": seed,
    }
    if task in TASK_VERSIONS:
        fields["task_version"] = TASK_VERSIONS[task]
    return stable_hash(fields)


def dataset_key(cfg: Keyed) -> str:
    assert cfg.data is not None
    data = cfg.data.model_dump(mode="json")
    if data["behaviour"] == "scripted":
        # the controllers every earlier dataset was recorded with: their keys stay valid
        del data["behaviour"]
    sac = data.pop("sac")
    fields: dict[str, Any] = {
        "stage": "dataset",
        "version": STAGE_VERSIONS["dataset"],
        "task": cfg.task,
        "quality": cfg.quality,
        "data": data,
    }
    if sac is not None:
        # the run by its key, and the rules that pick its checkpoints
        fields["behaviour_run"] = behaviour_key(cfg)
        fields["rules"] = {name: sac[name] for name in SAC_RULE_FIELDS}
    if cfg.task in TASK_VERSIONS:
        fields["task_version"] = TASK_VERSIONS[cfg.task]
    return stable_hash(fields)


def goal_model_key(cfg: Keyed) -> str | None:
    """None for algorithms without a goal model (cql, bc, iql)."""
    if not cfg.uses_goal_model:
        return None
    assert cfg.goal_model_train is not None
    return stable_hash(
        {
            "stage": "goal_model",
            "version": STAGE_VERSIONS["goal_model"],
            "dataset": dataset_key(cfg),
            "goal_period": cfg.goal_period,
            "goal_model": cfg.goal_model,
            "train": cfg.goal_model_train.model_dump(mode="json"),
            "seed": cfg.seed,
        }
    )


def policy_key(cfg: Keyed) -> str:
    assert cfg.policy is not None
    fields: dict[str, Any] = {
        "stage": "policy",
        "version": STAGE_VERSIONS["policy"],
        "algo": cfg.algo,
        "dataset": dataset_key(cfg),
        "policy": cfg.policy.model_dump(mode="json"),
        "seed": cfg.seed,
    }
    if cfg.policy.compute_dtype == "bfloat16":
        # every learner's forward in bf16 since BC and IRIS's GCBC follow compute_dtype too
        # (before, they trained in fp32 whatever it said): none of the older bf16 artifacts
        fields["bf16_learners"] = "all"
    for name, default in POLICY_FIELDS_KEYED_WHEN_SET.items():
        # at its default a field leaves the numerics as before it existed: those keys stay valid
        if fields["policy"][name] == default:
            del fields["policy"][name]
    if cfg.policy.cql_target_gap is None:
        fields["policy"].pop("cql_dual_lr", None)  # no dual variable: its learning rate is unused
    if cfg.policy.iris_value != "bcq":
        for name in BCQ_SETTINGS:
            del fields["policy"][name]  # no BCQ task value: its knobs are unused
    read = cfg.algorithm.settings_read(cfg.policy.low_level)
    for name in ALGORITHM_SETTINGS:
        # another algorithm's (or low-level learner's) knob (higoc.registry): not this policy's
        if name not in read:
            fields["policy"].pop(name, None)  # (iris_value, low_level are gone already: keyed when set)
    if cfg.policy_reads_goal_model:
        # the learning curve is evaluated through the goal model's planner
        fields["curve_goal_model"] = goal_model_key(cfg)
    fields.update({name: getattr(cfg, name) for name in cfg.algorithm.policy_fields})
    if cfg.algorithm.perturbs_goals:
        # the goal model perturbs training goals (eta > 0); with eta = 0 it is unused
        noisy = (cfg.goal_noise_prob or 0) > 0
        fields.update(
            goal_model=goal_model_key(cfg) if noisy else None,
            perturb_scale=cfg.perturb_scale if noisy else None,
        )
        if noisy:
            # policies trained since loading the goal model leaves torch's generator alone
            # (higoc.algos.nets.module_from_state) start from other weights: not the old artifacts
            fields["init"] = "goal-model-load-forks-rng"
    return stable_hash(fields)


def policy_batch_key(cfg: Keyed) -> str | None:
    """Policies with one batch key train as one stacked program (higoc.pipeline.batched):
    the same algorithm, dataset, policy settings and goal period (every tensor shape and
    every shared hyper-parameter), whatever their seeds and per-member knobs (beta, goal
    noise, goal model, the curve's planner), which each member keeps. None where the policy
    trains alone: an algorithm without a stacked learner (higoc.registry), IRIS with its BCQ
    task value (the stacked IRIS learns a CQL one), HiGoC with its IQL low level (the stacked
    HiGoC learns goal-conditioned CQL), or bf16 (its single learner's AMX critic kernel is
    faster than a stack without it)."""
    assert cfg.policy is not None
    if not cfg.algorithm.trains_stacked or cfg.policy.compute_dtype != "float32":
        return None
    if cfg.policy.iris_value != "cql" or cfg.policy.low_level != "cql":
        return None
    return stable_hash(
        {
            "batch": "policy",
            "version": STAGE_VERSIONS["policy"],
            "algo": cfg.algo,
            "dataset": dataset_key(cfg),
            "policy": cfg.policy.model_dump(mode="json"),
            "goal_period": cfg.goal_period if cfg.algorithm.has_goal_model else None,
        }
    )


def evaluation_key(cfg: Keyed) -> str:
    """The policy and goal model it evaluates, the planner's knobs (higoc, iris), the protocol and
    seed; with a terminal value (planner.terminal_value > 0, higoc) its weight, in the planner's
    knobs, and the key of the task critic's policy artifact it reads (`task_critic_key`)."""
    assert cfg.planner is not None and cfg.evaluation is not None
    planner: dict[str, Any] | None = None
    if cfg.uses_goal_model:
        planner = cfg.planner.model_dump(mode="json")
        for name, default in PLANNER_FIELDS_KEYED_WHEN_SET.items():
            # at its default a field leaves the plans as before it existed: those keys stay valid
            if planner[name] == default:
                del planner[name]
    fields: dict[str, Any] = {
        "stage": "evaluation",
        "version": STAGE_VERSIONS["evaluation"],
        "policy": policy_key(cfg),
        "goal_model": goal_model_key(cfg),
        "horizon": cfg.horizon,
        "prior_weight": cfg.prior_weight,
        "planner": planner,
        "evaluation": cfg.evaluation.model_dump(mode="json"),
        "seed": cfg.seed,
    }
    task_critic = cfg.task_critic_key()
    if task_critic is not None:
        fields["task_critic"] = task_critic
    return stable_hash(fields)


def stage_keys(cfg: Keyed) -> dict[str, str | None]:
    return {
        "dataset": dataset_key(cfg),
        "goal_model": goal_model_key(cfg),
        "policy": policy_key(cfg),
        "evaluation": evaluation_key(cfg),
    }


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def stable_hash(value: Any) -> str:
    """sha256 of the canonical JSON, hex, first 32 characters."""
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()[:32]
