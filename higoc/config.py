"""The experiment config: one cell of a sweep, as the service stores it and the workers run it.

This module is the contract between the API (which validates and hashes configs) and the
science (which runs them). It imports no torch and no environment package, so the API process
can validate a config without loading either.

A config names the paper's knobs (task, dataset quality, algorithm, look-ahead H, goal period
N, goal noise eta, TDM weight beta, prior weight lambda, goal model) plus a preset that supplies
the budget (training steps, dataset and evaluation episodes, network sizes, CEM knobs). Any of
the preset's values can be overridden per group (``{"policy": {"steps": 2000}}``). After
construction every group is complete, so the stored JSON is the resolved config and a run can
be reproduced even if a preset's defaults change later.
"""

from __future__ import annotations

import hashlib
import json
import re
import types
import typing
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from higoc.registry import ALGORITHM_SETTINGS, ALGORITHMS, HIERARCHICAL_FIELDS, Algorithm

# --------------------------------------------------------------------------------------
# Task registry: names only, so configs validate without highway-env or gymnasium-robotics.
# higoc.envs.tasks maps each name to its environment.

TaskKind = Literal["driving", "maze"]

TASKS: dict[str, TaskKind] = {
    "roundabout": "driving",
    "roundabout-lane": "driving",  # the roundabout with the ego's lane-relative features
    "intersection": "driving",
    "pointmaze-umaze": "maze",
    "pointmaze-medium": "maze",
    "pointmaze-large": "maze",
}

Quality = Literal["expert", "medium", "medium-replay"]
# Where a dataset's behaviour comes from (DataSettings.behaviour). "scripted": the hand-written
# controllers of higoc.envs.behaviour (the earlier studies' data: one action per state, start
# to goal on the mazes). "sac": driving data recorded with SAC policies trained online on the
# task, as the paper did (expert = the converged policy, medium = an early-stopped checkpoint,
# medium-replay = the replay buffer up to it). "diverse" / "play": undirected maze navigation
# as D4RL's antmaze (a goal-reaching controller commanded to random goals, or to a few fixed
# ones, from random starts; never the task's own start-to-goal path on purpose).
Behaviour = Literal["scripted", "sac", "diverse", "play"]
BEHAVIOURS: dict[str, tuple[str, ...]] = {"driving": ("scripted", "sac"), "maze": ("scripted", "diverse", "play")}

# Pictures of a run (higoc.viz: `higoc render`, `higoc plot value-map | subgoals`) lie in
# <artifact root>/media/<evaluation key>/ under these names; the API serves only such files.
MEDIA_DIR = "media"
MEDIA_NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,80}\.(gif|mp4|png|svg|pdf)$"
Algo = Literal["higoc", "cql", "iris", "bc", "iql"]
GoalModelKind = Literal["cvae", "vae"]
Preset = Literal["smoke", "standard", "paper", "cql-published"]

# The algorithms and what each reads: higoc.registry. Algo above lists the same names.
ALGOS: tuple[str, ...] = tuple(ALGORITHMS)
# the algorithms with a goal model (a CVAE/VAE stage) and a sub-goal planner at evaluation
GOAL_MODEL_ALGOS: frozenset[str] = frozenset(a.name for a in ALGORITHMS.values() if a.has_goal_model)

# Which of the top-level knobs mean something for each algorithm. A sweep that puts one of
# the others on a grid axis is refused; a base config that sets one has it dropped for the
# algorithms it means nothing to (so CQL cells hash the same whatever the base says).
RELEVANT_FIELDS: dict[str, frozenset[str]] = {name: a.fields for name, a in ALGORITHMS.items()}

# Defaults of the hierarchical knobs, applied only where the algorithm uses them.
HIERARCHICAL_DEFAULTS: dict[str, Any] = {
    "horizon": 3,
    "goal_period": 4,
    "goal_noise_prob": 0.2,
    "beta": 1.0,
    "prior_weight": 0.1,
    "goal_model": "cvae",
    "future_goal_prob": 0.2,
    "perturb_scale": 1.0,
    "crash_penalty": 0.0,
}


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
# The knobs of IRIS's BCQ task value (PolicySettings.iris_value "bcq", higoc.algos.bcq): read
# by nothing else, so hashed into the policy key only where iris_value is "bcq".
BCQ_SETTINGS: tuple[str, ...] = ("bcq_lr", "bcq_perturbation", "bcq_lambda", "bcq_samples")


# Upper bounds on sizes and budgets: far beyond any study here (the paper trains 500K-1M
# steps), low enough that a typo cannot queue a run that never ends or allocates without limit.
MAX_STEPS = 10_000_000
MAX_WIDTH = 8192  # hidden units, latent dims, batch rows, CEM population
# evaluation episode i of seed s resets with seed s * 1000 + i (higoc.envs.evaluation.episode_seed):
# at most 1000 episodes keep the seeds' episodes apart, and s < 10**6 keeps them below the
# reference episodes' range (higoc.data.datasets.REFERENCE_SEED_OFFSET * 1000)
MAX_EVAL_EPISODES = 1000
MAX_SEED = 999_999

# Free text (a config's label, a sweep's name) holds no control character: C0 (tab, CR, LF, ...),
# DEL, C1 (NEL is a line break to some readers) and the Unicode line and paragraph separators.
# A label is a table column and a CSV cell; a line break in it splits a row for some readers.
FREE_TEXT_PATTERN = r"^[^\x00-\x1f\x7f-\x9f\u2028\u2029]*$"
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def check_free_text(text: str) -> str:
    """``text``, or ValueError when it holds a control character (FREE_TEXT_PATTERN)."""
    found = _CONTROL.search(text)
    if found is not None:
        raise ValueError(
            f"must not contain control characters (tab, line breaks, ...): {found.group()!r} at {found.start()}"
        )
    return text


def _numeric(annotation: Any) -> bool:
    """Whether a field's type is int or float (or one of them | None), not bool."""
    if annotation in (int, float):
        return True
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return any(a in (int, float) for a in typing.get_args(annotation))
    return False


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    @field_validator("*", mode="before")
    @classmethod
    def _bool_is_not_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic's lax mode reads true as 1: {"policy": {"steps": true}} would train one step.
        # Strict mode would also refuse "2000" from the CLI's --set and 1e4; only booleans go.
        if isinstance(value, bool) and info.field_name is not None:
            if _numeric(cls.model_fields[info.field_name].annotation):
                raise PydanticCustomError("bool_not_number", "must be a number, not a boolean (true/false)")
        return value


class SACSettings(_Frozen):
    """The online SAC run behind data.behaviour "sac" (higoc.algos.sac; paper Sec. IV-A), and the
    rules that pick its expert and medium checkpoints. The run's fields are hashed into its own
    key (ExperimentConfig.behaviour_key); the rules (SAC_RULE_FIELDS) only into the dataset's."""

    env_steps: int = Field(ge=1, le=MAX_STEPS, description="env steps of the run (its replay buffer holds them all)")
    warmup_steps: int = Field(
        ge=1, le=MAX_STEPS, description="first env steps with uniform random actions; updates start after them"
    )
    updates_per_step: int = Field(1, ge=1, le=64, description="gradient steps per env step after warm-up (UTD)")
    batch_size: int = Field(
        256, ge=1, le=MAX_WIDTH, description="transitions per gradient step, uniform from the buffer"
    )
    hidden_dim: int = Field(256, ge=1, le=MAX_WIDTH, description="width of the actor's and each critic's hidden layers")
    hidden_layers: int = Field(2, ge=1, le=16, description="hidden layers of the actor and of each critic")
    lr: float = Field(3e-4, gt=0, description="Adam learning rate of actor, critics and temperature")
    discount: float = Field(0.99, gt=0, le=1, description="gamma of the soft TD target")
    tau: float = Field(0.005, gt=0, le=1, description="polyak rate of the target critics")
    initial_temperature: float = Field(
        1.0, gt=0, description="entropy temperature alpha at step 0, tuned towards entropy -act_dim"
    )
    checkpoint_every: int = Field(
        ge=1, le=MAX_STEPS, description="env steps between checkpoints (actor saved, deterministic return measured)"
    )
    checkpoint_episodes: int = Field(
        ge=1, le=MAX_EVAL_EPISODES, description="episodes of each checkpoint's return (seeds apart from every other)"
    )
    expert_window: int = Field(
        3,
        ge=1,
        le=1000,
        description="M (rule): expert = the best-return checkpoint among the run's last M; the curve counts "
        "as flattened when the mean of the last M returns beats that of the M before by < expert_tolerance",
    )
    expert_tolerance: float = Field(
        0.05,
        ge=0,
        le=1,
        description="x (rule): the flattening test's margin, a share of the span between the random return "
        "and the best checkpoint's (recorded as converged in the dataset meta; the expert is chosen either way)",
    )
    medium_band: float = Field(
        0.15,
        ge=0,
        le=0.5,
        description="b (rule): medium = the earliest checkpoint before the expert whose return lies within "
        "b * (expert - random) of halfway between random and expert; none in the band: the closest to halfway",
    )

    @model_validator(mode="after")
    def _fits(self) -> SACSettings:
        if self.warmup_steps >= self.env_steps:
            raise ValueError("data.sac.warmup_steps must be below data.sac.env_steps")
        if self.checkpoint_every > self.env_steps:
            raise ValueError("data.sac.checkpoint_every must not exceed data.sac.env_steps")
        return self


# the fields of SACSettings that choose checkpoints of a finished run (not the run itself)
SAC_RULE_FIELDS: tuple[str, ...] = ("expert_window", "expert_tolerance", "medium_band")

# SAC budgets per preset (data.behaviour "sac" only; missing fields of data.sac come from here).
# smoke: seconds, for CI. standard: what one shared core of the 2-core machine affords in about
# 18 minutes (2x128, 30,000 env steps, ~28 env steps/s with its updates and checkpoints; on
# roundabout its curve had not flattened by then, the best of its last three checkpoints
# returning 76.8 on 50 evaluation episodes against the scripted expert's 92.0). paper: D4RL's
# SAC runs (1M env steps, 2x256).
SAC_PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {
        "env_steps": 600,
        "warmup_steps": 200,
        "hidden_dim": 32,
        "batch_size": 64,
        "checkpoint_every": 200,
        "checkpoint_episodes": 2,
    },
    "standard": {
        "env_steps": 30_000,
        "warmup_steps": 2_000,
        "hidden_dim": 128,
        "checkpoint_every": 1_500,
        "checkpoint_episodes": 10,
    },
    "paper": {"env_steps": 1_000_000, "warmup_steps": 10_000, "checkpoint_every": 20_000, "checkpoint_episodes": 10},
}


class DataSettings(_Frozen):
    """Dataset collection (stage 1)."""

    episodes: int = Field(ge=1, le=99_999, description="episodes the behaviour policy records")
    seed: int = Field(0, ge=0, le=11_999, description="collection seed; shared by every training seed")
    behaviour: Behaviour = Field(
        "scripted",
        description="where the behaviour policy comes from: scripted (higoc.envs.behaviour's controllers), "
        "sac (driving: SAC trained online on the task), diverse | play (mazes: undirected navigation, "
        "D4RL antmaze's kinds); higoc.config.BEHAVIOURS lists each task kind's",
    )
    reference_episodes: int = Field(
        ge=1, le=MAX_EVAL_EPISODES, description="episodes of the random and expert policies for the normalized score"
    )
    sac: SACSettings | None = Field(
        None,
        description="the SAC run and its checkpoint rules (behaviour sac only, then completed from the preset's "
        "SAC_PRESETS entry; None for every other behaviour)",
    )


class GoalModelSettings(_Frozen):
    """CVAE / VAE goal model training (paper 4.A, Alg. 1 first loop)."""

    steps: int = Field(ge=1, le=MAX_STEPS, description="gradient steps C")
    latent_dim: int = Field(ge=1, le=MAX_WIDTH, description="dimension of z")
    hidden_dim: int = Field(ge=1, le=MAX_WIDTH, description="width of encoder and decoder MLPs")
    batch_size: int = Field(ge=1, le=MAX_WIDTH, description="(s_t, s_{t+N}) pairs per gradient step")
    lr: float = Field(gt=0, description="Adam learning rate of encoder and decoder")
    kl_weight: float = Field(ge=0, description="weight of the KL term of the ELBO")


class PolicySettings(_Frozen):
    """Goal-conditioned CQL low level (paper 4.B, Alg. 1 second loop) or a baseline's policy."""

    steps: int = Field(ge=1, le=MAX_STEPS, description="gradient steps M")
    hidden_dim: int = Field(ge=1, le=MAX_WIDTH, description="width of the actor's and each critic's hidden layers")
    hidden_layers: int = Field(ge=1, le=16, description="hidden layers of the actor and of each critic")
    batch_size: int = Field(ge=1, le=MAX_WIDTH, description="transitions per gradient step")
    actor_lr: float = Field(
        gt=0, description="Adam learning rate epsilon_phi of the actor (and of the SAC temperature; BC, GCBC)"
    )
    critic_lr: float = Field(gt=0, description="Adam learning rate epsilon_theta of the twin critics")
    discount: float = Field(gt=0, le=1, description="gamma of the TD target")
    tau: float = Field(gt=0, le=1, description="soft target update rate")
    cql_alpha: float = Field(
        ge=0,
        description="weight of the CQL regulariser; with cql_target_gap set, the factor the learned "
        "multiplier alpha' scales (CORL's cql_alpha beside its alpha_prime)",
    )
    n_action_samples: int = Field(ge=1, le=1024, description="sampled actions per state in CQL's logsumexp")
    metrics_every: int = Field(ge=1, le=MAX_STEPS, description="learning-curve period in gradient steps")
    compute_dtype: Literal["float32", "bfloat16"] = Field(
        "float32",
        description="matmul precision of every learner and of the planner; master weights stay float32. "
        "bfloat16 runs only on a CPU that computes it natively (AMX or AVX512-BF16) and is refused elsewhere",
    )
    backup_entropy: bool = Field(
        False,
        description="include the entropy bonus -alpha log pi(a'|s') in the critic's TD target "
        "(SAC's soft backup); off, Q and the planner's V(x, g) estimate the reward alone",
    )
    eval_every: int = Field(
        0, ge=0, le=MAX_STEPS, description="gradient steps between learning-curve evaluations (curve/...); 0: none"
    )
    eval_episodes: int = Field(
        5,
        ge=1,
        le=MAX_EVAL_EPISODES,
        description="episodes of each learning-curve evaluation (the evaluation protocol, fewer episodes)",
    )
    initial_temperature: float = Field(
        1.0, gt=0, description="SAC entropy temperature alpha at step 0 (tuned towards target_entropy)"
    )
    target_entropy: float | None = Field(
        None,
        ge=-100,
        le=100,
        description="entropy (nats) the SAC temperature tunes the actor towards; None: -act_dim (SAC's)",
    )
    cql_target_gap: float | None = Field(
        None,
        ge=-1000,
        le=1000,
        description="tau of CQL-Lagrange (Kumar et al. 2020, eq. 5 with the dual variable; the CQL authors' "
        "with_lagrange / lagrange_thresh, CORL's cql_lagrange / cql_target_action_gap): the conservative "
        "weight becomes cql_alpha * alpha', alpha' >= 0 learned by dual gradient ascent so that the gap "
        "E[logsumexp Q - Q(s, a_data)] meets tau; None: the fixed weight cql_alpha",
    )
    cql_dual_lr: float | None = Field(
        None,
        gt=0,
        description="Adam learning rate of log alpha' (with cql_target_gap); None: critic_lr, as the CQL "
        "authors' and CORL's alpha_prime optimiser (qf_lr)",
    )
    reward_scale: float = Field(
        1.0,
        gt=0,
        description="r_env -> reward_scale * r_env + reward_shift in the learners' batches, before "
        "beta * r_TDM is added (CORL's reward_scale / reward_bias; the CQL authors' antmaze centring "
        "(r - 0.5) * 4); 1: the env reward",
    )
    reward_shift: float = Field(
        0.0, ge=-1000, le=1000, description="added to r_env after reward_scale (CORL's reward_bias); 0: none"
    )
    # IQL's two knobs (higoc.algos.iql), hashed into iql's policy key and into higoc's with
    # low_level "iql" only (higoc.registry.ALGORITHM_SETTINGS, LOW_LEVEL_SETTINGS). Defaults: the IQL paper's locomotion settings; the presets give the
    # mazes its antmaze settings (IQL_MAZE below).
    iql_expectile: float = Field(
        0.7,
        gt=0,
        lt=1,
        description="IQL (algo iql; higoc with low_level iql): expectile tau of the value regression L_2^tau(Q - V) (IQL eq. 5); 0.5 fits the mean "
        "of Q over the data's actions, towards 1 its maximum. Locomotion 0.7, antmaze 0.9 (Kostrikov et al. 2021)",
    )
    iql_temperature: float = Field(
        3.0,
        ge=0,
        le=1000,
        description="IQL (algo iql; higoc with low_level iql): inverse temperature beta of the advantage-weighted actor, weight exp(beta (Q - V)) "
        "clipped at 100 (IQL eq. 7); 0 is behaviour cloning. Locomotion 3, antmaze 10 (Kostrikov et al. 2021)",
    )
    # HiGoC's low-level learner: higoc's knob (higoc.registry.ALGORITHM_SETTINGS), refused away
    # from "cql" for every other algorithm (ExperimentConfig._low_level_is_higoc_s); "cql" leaves
    # every key as before the field existed (POLICY_FIELDS_KEYED_WHEN_SET); "iql" brings
    # iql_expectile and iql_temperature into higoc's policy key (higoc.registry.LOW_LEVEL_SETTINGS).
    low_level: Literal["cql", "iql"] = Field(
        "cql",
        description="HiGoC only (refused for other algos): the goal-conditioned low-level learner of paper "
        "IV-B on r_env + beta r_TDM. cql: CQL with a SAC-style actor (Alg. 1), the planner's V(s, g) = "
        "min_e Q_e(s, pi(s, g, N), g, N); iql: IQL (Kostrikov et al. 2021) with iql_expectile and "
        "iql_temperature, the planner's V(s, g) = IQL's expectile value V(s, g, N) (higoc.algos.iql)",
    )
    # IRIS's task value (higoc.planning.agents.IrisAgent scores goal candidates with it): iris's
    # knob (higoc.registry.ALGORITHM_SETTINGS), and refused away from "cql" for every other
    # algorithm (ExperimentConfig._iris_value_is_iris_s); "cql" leaves every key as before the field
    # existed (POLICY_FIELDS_KEYED_WHEN_SET). The bcq_* knobs (BCQ_SETTINGS) are read with "bcq"
    # only; their defaults are BCQ's reference code's (github.com/sfujim/BCQ, continuous_BCQ/).
    iris_value: Literal["cql", "bcq"] = Field(
        "cql",
        description="IRIS only (refused for other algos): how its task value V_env(s) is learned. cql: a flat "
        "CQL critic, V = min_e Q_e(s, pi(s)); bcq: BCQ (Fujimoto et al. 2019) as the IRIS paper learns it, "
        "V = max over bcq_samples VAE actions perturbed by at most bcq_perturbation of the soft-clipped twin Q",
    )
    bcq_lr: float = Field(
        1e-3,
        gt=0,
        description="iris_value bcq: Adam learning rate of BCQ's action VAE, perturbation network and twin "
        "critics (BCQ's reference code: 1e-3 for all three)",
    )
    bcq_perturbation: float = Field(
        0.05,
        gt=0,
        le=2,
        description="iris_value bcq: Phi, the bound of the perturbation xi(s, a) in action units (actions lie "
        "in [-1, 1]): |xi| <= Phi before clipping to the action box. BCQ's reference code: 0.05",
    )
    bcq_lambda: float = Field(
        0.75,
        ge=0,
        le=1,
        description="iris_value bcq: lambda of BCQ's soft clipped double Q, lambda min_j Q_j + (1 - lambda) "
        "max_j Q_j over the twin critics (1: clipped double Q). BCQ's reference code: 0.75",
    )
    bcq_samples: int = Field(
        10,
        ge=1,
        le=1024,
        description="iris_value bcq: n, actions sampled from the VAE (then perturbed) per state for the max "
        "in the TD target and in V(s). BCQ's reference code: 10 in the target",
    )


class PlannerSettings(_Frozen):
    """CEM over latent sequences: the sub-goal objective of paper eq. (4) with the latent prior term."""

    population: int = Field(
        ge=2, le=MAX_WIDTH, description="latent sequences z_1..z_H sampled per CEM iteration (IRIS: goal candidates)"
    )
    elites: int = Field(ge=1, description="best sequences the CEM distribution is refitted to (<= population)")
    iterations: int = Field(ge=1, le=1000, description="CEM iterations per plan")
    init_std: float = Field(gt=0, description="std of CEM's sampling distribution at each plan's start (latent units)")

    @model_validator(mode="after")
    def _elites_fit(self) -> PlannerSettings:
        if self.elites > self.population:
            raise ValueError("planner.elites must not exceed planner.population")
        return self


class EvalSettings(_Frozen):
    """Evaluation protocol (paper 5.A.4)."""

    episodes: int = Field(ge=1, le=MAX_EVAL_EPISODES, description="evaluation episodes (paper 5.A.4 protocol)")


GROUPS: dict[str, type[_Frozen]] = {
    "data": DataSettings,
    "goal_model_train": GoalModelSettings,
    "policy": PolicySettings,
    "planner": PlannerSettings,
    "evaluation": EvalSettings,
}

# IQL's antmaze settings (the official code's configs/antmaze_config.py: expectile 0.9,
# temperature 10), the presets' values on every maze; driving keeps the locomotion defaults.
IQL_MAZE: dict[str, float] = {"iql_expectile": 0.9, "iql_temperature": 10.0}

_COMMON_POLICY: dict[str, Any] = {
    "batch_size": 256,
    "actor_lr": 3e-4,
    "critic_lr": 3e-4,
    "discount": 0.99,
    "tau": 0.005,
    "cql_alpha": 1.0,
    "n_action_samples": 10,
}

# Budgets per (preset, task kind). smoke: seconds, for CI. standard: a real study on a 2-core
# machine, minutes per run. paper: the paper's scale (500K gradient steps for driving, 1M for
# mazes, 100 evaluation episodes) with CQL's published settings where the paper is silent.
# cql-published: CQL's published settings and budget (CQL_PUBLISHED_POLICY below).
PRESETS: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}


def _preset(
    episodes: int,
    gm_steps: int,
    pol_steps: int,
    hidden: int,
    layers: int,
    latent: int,
    eval_episodes: int,
    population: int,
    elites: int,
    iterations: int,
    metrics_every: int,
    reference_episodes: int,
    batch_size: int = 256,
    eval_every: int = 0,
    curve_episodes: int = 5,
    compute_dtype: str = "float32",
    policy: dict[str, Any] | None = None,
    iql: dict[str, float] | None = None,
) -> dict[str, dict[str, Any]]:
    return {
        "data": {"episodes": episodes, "seed": 0, "reference_episodes": reference_episodes},
        "goal_model_train": {
            "steps": gm_steps,
            "latent_dim": latent,
            "hidden_dim": hidden,
            "batch_size": batch_size,
            "lr": 1e-3,
            "kl_weight": 0.5,
        },
        "policy": {
            **_COMMON_POLICY,
            "batch_size": batch_size,
            "steps": pol_steps,
            "hidden_dim": hidden,
            "hidden_layers": layers,
            "metrics_every": metrics_every,
            "compute_dtype": compute_dtype,
            "eval_every": eval_every,
            "eval_episodes": curve_episodes,
            **(policy or {}),
            **(iql or {}),
        },
        "planner": {
            "population": population,
            "elites": elites,
            "iterations": iterations,
            "init_std": 1.0,
        },
        "evaluation": {"episodes": eval_episodes},
    }


for _kind in ("driving", "maze"):
    PRESETS[("smoke", _kind)] = _preset(
        episodes=4,
        gm_steps=30,
        pol_steps=30,
        hidden=32,
        layers=2,
        latent=4,
        eval_episodes=2,
        population=32,
        elites=4,
        iterations=2,
        metrics_every=10,
        reference_episodes=3,
        batch_size=64,
        iql=IQL_MAZE if _kind == "maze" else None,
    )
# standard: a real study on a 2-core machine. 2x128 networks in fp32 for every method (one
# precision per study: BENCHMARKS.md's learning check found bf16 widens flat CQL's spread over
# seeds about threefold, 55.6 ± 2.1 in fp32 against 55.8 ± 6.5 in bf16, and bf16 is native only
# on CPUs with AMX or AVX512-BF16: elsewhere it is 3.5x (AVX-512F) to 50x (AVX2) slower than
# fp32, or refused; higoc.kernels.check_precision), 10,000 gradient steps (docs/results.md, "Budgets": the
# curves of every learner flatten by then on roundabout medium data; at 3,000 steps the flat
# critic's Q was a third of its way up), learning curves every 2,000 steps on 10 episodes,
# and 100 evaluation episodes (one episode's normalized score has a std of about 50 on medium
# roundabout data, so a 3-seed cell's standard error over its 300 episodes is about 3).
PRESETS[("standard", "driving")] = _preset(
    episodes=100,
    gm_steps=2000,
    pol_steps=10_000,
    hidden=128,
    layers=2,
    latent=8,
    eval_episodes=100,
    population=256,
    elites=25,
    iterations=5,
    metrics_every=500,
    reference_episodes=50,
    eval_every=2000,
    curve_episodes=10,
)
PRESETS[("standard", "maze")] = _preset(
    episodes=100,
    gm_steps=2000,
    pol_steps=10_000,
    hidden=128,
    layers=2,
    latent=4,
    eval_episodes=100,
    population=256,
    elites=25,
    iterations=5,
    metrics_every=500,
    reference_episodes=50,
    eval_every=2000,
    curve_episodes=10,
    iql=IQL_MAZE,
)
# CQL's published settings, for the policy of every CQL-family learner (CQL, HiGoC's low level,
# IRIS's task value; the temperature's lr and BC/GCBC follow actor_lr). Sources: the CQL authors'
# code (github.com/aviralkumar2907/CQL, d4rl/examples/cql_antmaze_new.py and cql_mujoco_new.py,
# d4rl/rlkit/torch/sac/cql.py, README.md) and CORL (github.com/tinkoff-ai/CORL,
# algorithms/offline/cql.py, configs/offline/cql/{antmaze,hopper,halfcheetah}/*.yaml).
_CQL_PUBLISHED_COMMON: dict[str, Any] = {
    "hidden_dim": 256,  # authors: layer_size 256, hidden_sizes [M, M, M]; CORL locomotion 3 layers
    "hidden_layers": 3,  # (CORL's antmaze configs use 5 for the critic; the authors' 3 here)
    "actor_lr": 1e-4,  # authors: policy_lr 1e-4 (scripts and README); CORL antmaze 1e-4 (locomotion 3e-5)
    "critic_lr": 3e-4,  # authors: qf_lr 3e-4; CORL: qf_lr 3e-4
    "batch_size": 256,  # authors and CORL
    "discount": 0.99,  # authors and CORL
    "tau": 0.005,  # authors: soft_target_tau 5e-3; CORL: soft_target_update_rate 5e-3
    "n_action_samples": 10,  # authors: num_random 10; CORL: cql_n_actions 10
    "backup_entropy": False,  # authors: deterministic_backup True (their eq. 3); CORL: backup_entropy False
}
CQL_PUBLISHED_POLICY: dict[str, dict[str, Any]] = {
    # antmaze: the Lagrange form with tau 5 (authors' cql_antmaze_new.py: with_lagrange, lagrange_thresh
    # 5.0, min_q_weight 1.0, under which their alpha' * (w * gap - tau) is this code's alpha' * w *
    # (gap - tau); their README's command adds min_q_weight 5; CORL: cql_alpha 5, tau 0.8). Reward:
    # the authors centre antmaze's 0/1 success reward as (r - 0.5) * 4; our mazes pay r - 1 (-1 a
    # step, 0 at the goal), so 4 * r_ours + 2 is the same function of success (CORL: 10 r - 5).
    "maze": {
        **_CQL_PUBLISHED_COMMON,
        "cql_alpha": 1.0,
        "cql_target_gap": 5.0,
        "reward_scale": 4.0,
        "reward_shift": 2.0,
    },
    # gym-mujoco (locomotion-style, dense reward: the driving tasks): a fixed weight (authors' README:
    # lagrange_thresh -1, min_q_weight 5.0 or 10.0; CORL hopper/halfcheetah: cql_alpha 10, no Lagrange);
    # 10, the value both name. No reward scaling (authors: reward_scale 1; CORL: 1, bias 0).
    "driving": {**_CQL_PUBLISHED_COMMON, "cql_alpha": 10.0},
}

# paper: the HiGoC paper where it says something (its "Experiment Settings": 500K gradient steps
# on driving, 1M on antmaze, 100 evaluation episodes), CQL's published settings above where it is
# silent (networks, learning rates, batch, discount, target update, conservative weight, reward
# scaling: its low level is "trained through Conservative Q-Learning (CQL)", no value given).
# Dataset, goal model and planner sizes are ours (the paper gives none).
PRESETS[("paper", "driving")] = _preset(
    episodes=1000,
    gm_steps=50_000,
    pol_steps=500_000,
    hidden=256,
    layers=3,
    latent=16,
    eval_episodes=100,
    population=512,
    elites=50,
    iterations=5,
    metrics_every=5000,
    reference_episodes=100,
    eval_every=50_000,
    curve_episodes=10,
    policy=CQL_PUBLISHED_POLICY["driving"],
)
PRESETS[("paper", "maze")] = _preset(
    episodes=1000,
    gm_steps=50_000,
    pol_steps=1_000_000,
    hidden=256,
    layers=3,
    latent=8,
    eval_episodes=100,
    population=512,
    elites=50,
    iterations=5,
    metrics_every=5000,
    reference_episodes=100,
    eval_every=50_000,
    curve_episodes=10,
    policy=CQL_PUBLISHED_POLICY["maze"],
    iql=IQL_MAZE,
)
# cql-published: CQL's published settings above at CQL's budget, 1M gradient steps on every task
# (CORL: max_timesteps 1e6; the authors' scripts: 3,000 epochs of 1,000 steps), with the paper
# preset's data, goal model, planner and evaluation, so HiGoC and IRIS run beside it unchanged.
for _kind in ("driving", "maze"):
    _paper = PRESETS[("paper", _kind)]
    PRESETS[("cql-published", _kind)] = {
        **_paper,
        "policy": {**_paper["policy"], "steps": 1_000_000},
    }


class ExperimentConfig(_Frozen):
    """One experiment: what to train, on which data, and how to evaluate it.

    Knobs that mean nothing for ``algo`` (see ``RELEVANT_FIELDS``) are ``None`` after
    construction; setting one explicitly to a value is an error. Groups not given, or given in
    part, are completed from ``preset`` for the task's kind.
    """

    task: str = Field(description="task name, one of higoc.config.TASKS")
    quality: Quality = Field(
        "expert",
        description="dataset quality: expert or medium behaviour; medium-replay (data.behaviour sac only): "
        "the SAC replay buffer up to the medium checkpoint",
    )
    algo: Algo = Field("higoc", description="higoc | cql | iris | bc | iql (higoc.registry)")
    label: str = Field(
        "",
        max_length=200,
        description="free text without control characters (tab, line breaks); a table column. Default: algo",
    )
    horizon: int | None = Field(None, ge=1, le=100, description="look-ahead H in segments (higoc, iris)")
    goal_period: int | None = Field(None, ge=1, le=10_000, description="N: low-level steps per sub-goal")
    goal_noise_prob: float | None = Field(
        None, ge=0, le=1, description="eta: probability a training goal is perturbed (higoc)"
    )
    beta: float | None = Field(None, ge=0, description="TDM reward weight beta (higoc)")
    prior_weight: float | None = Field(
        None, ge=0, description="lambda: weight of log p(z) in the planner objective (higoc)"
    )
    goal_model: GoalModelKind | None = Field(None, description="cvae | vae (higoc, iris)")
    future_goal_prob: float | None = Field(
        None,
        ge=0,
        le=1,
        description="relabelling mixture (higoc): probability that a training goal is a uniformly "
        "later state of the trajectory instead of exactly s_{t+k} (1 = the paper's 'random future state')",
    )
    perturb_scale: float | None = Field(
        None, ge=0, description="sigma_p (higoc): std of the latent noise eps of a perturbed goal D(E(g) + eps, c)"
    )
    crash_penalty: float | None = Field(
        None,
        ge=0,
        description="extra TDM charge (higoc) on a transition that ends its episode in a crash: "
        "r_TDM = -(d(s', g) + crash_penalty); 0 charges the distance alone",
    )
    preset: Preset = Field(
        "standard", description="budget and defaults: smoke | standard | paper | cql-published (higoc.config.PRESETS)"
    )
    seed: int = Field(0, ge=0, le=MAX_SEED, description="training and evaluation seed")

    data: DataSettings | None = Field(None, description="dataset collection; missing fields from the preset")
    goal_model_train: GoalModelSettings | None = Field(
        None, description="goal model training; missing fields from the preset"
    )
    policy: PolicySettings | None = Field(None, description="policy training; missing fields from the preset")
    planner: PlannerSettings | None = Field(
        None, description="CEM planner (higoc) or goal proposer (iris); missing fields from the preset"
    )
    evaluation: EvalSettings | None = Field(None, description="evaluation protocol; missing fields from the preset")

    @model_validator(mode="before")
    @classmethod
    def _resolve(cls, values: Any) -> Any:
        if not isinstance(values, dict):
            return values
        values = dict(values)
        task = values.get("task")
        algo = values.get("algo", "higoc")
        if not isinstance(task, str) or not isinstance(algo, str):
            return values  # the field validators report the wrong type, naming the field
        if task not in TASKS or algo not in RELEVANT_FIELDS:
            return values  # the field validators report it, naming the field
        for name in RELEVANT_FIELDS[algo]:
            if values.get(name) is None:
                values[name] = HIERARCHICAL_DEFAULTS[name]
        if not values.get("label"):
            values["label"] = algo
        preset = values.get("preset", "standard")
        defaults = PRESETS.get((preset, TASKS[task])) if isinstance(preset, str) else None
        if defaults is None:
            return values  # the Literal check reports the preset
        for group, group_defaults in defaults.items():
            given = values.get(group)
            if isinstance(given, BaseModel):
                given = given.model_dump()
            if given is None:
                given = {}
            if not isinstance(given, dict):
                raise ValueError(f"{group}: must be an object of overrides")
            values[group] = {**group_defaults, **given}
        data = values.get("data")
        if isinstance(data, dict) and data.get("behaviour") == "sac" and isinstance(preset, str):
            sac = data.get("sac")
            if isinstance(sac, BaseModel):
                sac = sac.model_dump()
            if sac is None:
                sac = {}
            if not isinstance(sac, dict):
                raise ValueError("data.sac: must be an object of overrides")
            values["data"] = {**data, "sac": {**SAC_PRESETS.get(preset, {}), **sac}}
        return values

    @field_validator("label")
    @classmethod
    def _label_is_plain_text(cls, label: str) -> str:
        return check_free_text(label)

    @field_validator("task")
    @classmethod
    def _known_task(cls, task: str) -> str:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(sorted(TASKS))}")
        return task

    @model_validator(mode="after")
    def _behaviour_fits_task(self) -> ExperimentConfig:
        assert self.data is not None
        allowed = BEHAVIOURS[self.task_kind]
        if self.data.behaviour not in allowed:
            raise ValueError(
                f"data.behaviour: {self.data.behaviour!r} is not a behaviour of {self.task_kind} tasks "
                f"({self.task}); use one of {', '.join(allowed)}"
            )
        if self.data.sac is not None and self.data.behaviour != "sac":
            raise ValueError("data.sac: means nothing unless data.behaviour is 'sac'; leave it unset")
        if self.quality == "medium-replay" and self.data.behaviour != "sac":
            raise ValueError("quality: medium-replay is the SAC replay buffer; it needs data.behaviour 'sac'")
        return self

    @model_validator(mode="after")
    def _iris_value_is_iris_s(self) -> ExperimentConfig:
        assert self.policy is not None
        if self.policy.iris_value != "cql" and "iris_value" not in self.algorithm.policy_settings:
            raise ValueError(
                f"policy.iris_value: {self.policy.iris_value!r} chooses IRIS's task value and means nothing "
                f"for algo {self.algo!r} (algo iris only); leave it unset"
            )
        return self

    @model_validator(mode="after")
    def _low_level_is_higoc_s(self) -> ExperimentConfig:
        assert self.policy is not None
        if self.policy.low_level != "cql" and "low_level" not in self.algorithm.policy_settings:
            raise ValueError(
                f"policy.low_level: {self.policy.low_level!r} chooses HiGoC's low-level learner and means "
                f"nothing for algo {self.algo!r} (algo higoc only); leave it unset"
            )
        return self

    @field_validator(*HIERARCHICAL_FIELDS)
    @classmethod
    def _relevant_to_algo(cls, value: Any, info: ValidationInfo) -> Any:
        algo = info.data.get("algo")
        if value is not None and algo in RELEVANT_FIELDS and info.field_name not in RELEVANT_FIELDS[algo]:
            raise ValueError(f"means nothing for algo {algo!r}; leave it unset")
        return value

    # -- canonical forms ------------------------------------------------------------------

    @property
    def task_kind(self) -> TaskKind:
        return TASKS[self.task]

    @property
    def algorithm(self) -> Algorithm:
        """The registry entry of ``algo`` (higoc.registry)."""
        return ALGORITHMS[self.algo]

    @property
    def uses_goal_model(self) -> bool:
        """A goal-model stage, and a sub-goal planner at evaluation (higoc, iris)."""
        return self.algorithm.has_goal_model

    @property
    def policy_reads_goal_model(self) -> bool:
        """The policy stage loads the goal model: to perturb training goals (higoc, eta > 0)
        or to evaluate its learning curve with the planner (0 < policy.eval_every <= policy.steps;
        a curve point past the last step is never reached). The one place that says it."""
        assert self.policy is not None
        if not self.algorithm.has_goal_model:
            return False
        curve = 0 < self.policy.eval_every <= self.policy.steps
        return (self.algorithm.perturbs_goals and (self.goal_noise_prob or 0) > 0) or curve

    def stage_inputs(self) -> dict[str, tuple[str, ...]]:
        """The upstream artifacts each of this config's stages reads, exactly the ones its
        stage key hashes: the dispatcher's plan (workers/stage_cache.py) and `higoc run` follow it."""
        gm: tuple[str, ...] = ("goal_model",) if self.uses_goal_model else ()
        inputs: dict[str, tuple[str, ...]] = {"dataset": ()}
        if gm:
            inputs["goal_model"] = ("dataset",)
        inputs["policy"] = ("dataset", *gm) if self.policy_reads_goal_model else ("dataset",)
        inputs["evaluation"] = ("dataset", *gm, "policy")
        return inputs

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def canonical_json(self) -> str:
        """Sorted keys, no whitespace: equal configs give equal strings."""
        return canonical_json(self.to_dict())

    def config_hash(self) -> str:
        """Hash of the whole resolved config (label and preset included)."""
        return stable_hash(self.to_dict())

    def group_key(self) -> str:
        """Hash of the config without its seed: runs that differ only by seed share it."""
        d = self.to_dict()
        d.pop("seed")
        return stable_hash(d)

    # -- stage keys: each the hash of exactly what that stage's output depends on ---------

    def behaviour_key(self) -> str | None:
        """The key of the SAC run a sac dataset is recorded from (None for other behaviours):
        task and its version, the run's settings (data.sac without SAC_RULE_FIELDS) and the data
        seed. The expert, medium and medium-replay datasets of one task share it."""
        assert self.data is not None
        if self.data.sac is None:
            return None
        run = self.data.sac.model_dump(mode="json")
        for name in SAC_RULE_FIELDS:
            del run[name]
        fields: dict[str, Any] = {
            "stage": "behaviour",
            "version": STAGE_VERSIONS["behaviour"],
            "task": self.task,
            "sac": run,
            "seed": self.data.seed,
        }
        if self.task in TASK_VERSIONS:
            fields["task_version"] = TASK_VERSIONS[self.task]
        return stable_hash(fields)

    def dataset_key(self) -> str:
        assert self.data is not None
        data = self.data.model_dump(mode="json")
        if data["behaviour"] == "scripted":
            # the controllers every earlier dataset was recorded with: their keys stay valid
            del data["behaviour"]
        sac = data.pop("sac")
        fields: dict[str, Any] = {
            "stage": "dataset",
            "version": STAGE_VERSIONS["dataset"],
            "task": self.task,
            "quality": self.quality,
            "data": data,
        }
        if sac is not None:
            # the run by its key, and the rules that pick its checkpoints
            fields["behaviour_run"] = self.behaviour_key()
            fields["rules"] = {name: sac[name] for name in SAC_RULE_FIELDS}
        if self.task in TASK_VERSIONS:
            fields["task_version"] = TASK_VERSIONS[self.task]
        return stable_hash(fields)

    def goal_model_key(self) -> str | None:
        """None for algorithms without a goal model (cql, bc, iql)."""
        if not self.uses_goal_model:
            return None
        assert self.goal_model_train is not None
        return stable_hash(
            {
                "stage": "goal_model",
                "version": STAGE_VERSIONS["goal_model"],
                "dataset": self.dataset_key(),
                "goal_period": self.goal_period,
                "goal_model": self.goal_model,
                "train": self.goal_model_train.model_dump(mode="json"),
                "seed": self.seed,
            }
        )

    def policy_key(self) -> str:
        assert self.policy is not None
        fields: dict[str, Any] = {
            "stage": "policy",
            "version": STAGE_VERSIONS["policy"],
            "algo": self.algo,
            "dataset": self.dataset_key(),
            "policy": self.policy.model_dump(mode="json"),
            "seed": self.seed,
        }
        if self.policy.compute_dtype == "bfloat16":
            # every learner's forward in bf16 since BC and IRIS's GCBC follow compute_dtype too
            # (before, they trained in fp32 whatever it said): none of the older bf16 artifacts
            fields["bf16_learners"] = "all"
        for name, default in POLICY_FIELDS_KEYED_WHEN_SET.items():
            # at its default a field leaves the numerics as before it existed: those keys stay valid
            if fields["policy"][name] == default:
                del fields["policy"][name]
        if self.policy.cql_target_gap is None:
            fields["policy"].pop("cql_dual_lr", None)  # no dual variable: its learning rate is unused
        if self.policy.iris_value != "bcq":
            for name in BCQ_SETTINGS:
                del fields["policy"][name]  # no BCQ task value: its knobs are unused
        read = self.algorithm.settings_read(self.policy.low_level)
        for name in ALGORITHM_SETTINGS:
            # another algorithm's (or low-level learner's) knob (higoc.registry): not this policy's
            if name not in read:
                fields["policy"].pop(name, None)  # (iris_value, low_level are gone already: keyed when set)
        if self.policy_reads_goal_model:
            # the learning curve is evaluated through the goal model's planner
            fields["curve_goal_model"] = self.goal_model_key()
        fields.update({name: getattr(self, name) for name in self.algorithm.policy_fields})
        if self.algorithm.perturbs_goals:
            # the goal model perturbs training goals (eta > 0); with eta = 0 it is unused
            noisy = (self.goal_noise_prob or 0) > 0
            fields.update(
                goal_model=self.goal_model_key() if noisy else None,
                perturb_scale=self.perturb_scale if noisy else None,
            )
            if noisy:
                # policies trained since loading the goal model leaves torch's generator alone
                # (higoc.algos.nets.module_from_state) start from other weights: not the old artifacts
                fields["init"] = "goal-model-load-forks-rng"
        return stable_hash(fields)

    def policy_batch_key(self) -> str | None:
        """Policies with one batch key train as one stacked program (higoc.pipeline.batched):
        the same algorithm, dataset, policy settings and goal period (every tensor shape and
        every shared hyper-parameter), whatever their seeds and per-member knobs (beta, goal
        noise, goal model, the curve's planner), which each member keeps. None where the policy
        trains alone: an algorithm without a stacked learner (higoc.registry), IRIS with its BCQ
        task value (the stacked IRIS learns a CQL one), HiGoC with its IQL low level (the stacked
        HiGoC learns goal-conditioned CQL), or bf16 (its single learner's AMX critic kernel is
        faster than a stack without it)."""
        assert self.policy is not None
        if not self.algorithm.trains_stacked or self.policy.compute_dtype != "float32":
            return None
        if self.policy.iris_value != "cql" or self.policy.low_level != "cql":
            return None
        return stable_hash(
            {
                "batch": "policy",
                "version": STAGE_VERSIONS["policy"],
                "algo": self.algo,
                "dataset": self.dataset_key(),
                "policy": self.policy.model_dump(mode="json"),
                "goal_period": self.goal_period if self.algorithm.has_goal_model else None,
            }
        )

    def evaluation_key(self) -> str:
        assert self.planner is not None and self.evaluation is not None
        return stable_hash(
            {
                "stage": "evaluation",
                "version": STAGE_VERSIONS["evaluation"],
                "policy": self.policy_key(),
                "goal_model": self.goal_model_key(),
                "horizon": self.horizon,
                "prior_weight": self.prior_weight,
                "planner": self.planner.model_dump(mode="json") if self.uses_goal_model else None,
                "evaluation": self.evaluation.model_dump(mode="json"),
                "seed": self.seed,
            }
        )

    def stage_keys(self) -> dict[str, str | None]:
        return {
            "dataset": self.dataset_key(),
            "goal_model": self.goal_model_key(),
            "policy": self.policy_key(),
            "evaluation": self.evaluation_key(),
        }


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def stable_hash(value: Any) -> str:
    """sha256 of the canonical JSON, hex, first 32 characters."""
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()[:32]


def set_dotted(target: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``target["policy"]["steps"]`` from ``"policy.steps"``; used by grid axes and --set."""
    parts = dotted.split(".")
    node = target
    for part in parts[:-1]:
        child = node.get(part)
        if child is None:
            child = {}
        elif isinstance(child, BaseModel):
            child = child.model_dump()
        elif not isinstance(child, dict):
            raise ValueError(f"{dotted}: {part!r} is not a group of settings")
        else:
            child = dict(child)
        node[part] = child
        node = child
    node[parts[-1]] = value


def strip_irrelevant(values: dict[str, Any]) -> dict[str, Any]:
    """Drop the hierarchical knobs that mean nothing for ``values['algo']``."""
    algo = values.get("algo", "higoc")
    relevant = RELEVANT_FIELDS.get(algo, frozenset(HIERARCHICAL_FIELDS))
    return {k: v for k, v in values.items() if k in relevant or k not in HIERARCHICAL_FIELDS}


CONFIG_FIELDS: tuple[str, ...] = tuple(ExperimentConfig.model_fields)
