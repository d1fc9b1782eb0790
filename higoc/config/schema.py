"""What a config may say: the task names and their kinds, the Literal choices, the limits on
sizes and budgets, and the frozen settings groups a resolved config holds (higoc.config's schema).

Every group's field carries its rule in its description; a field with a default here is a
default of every preset (the presets, higoc.config.presets, fill the others). Imports nothing
of higoc but higoc.registry, and no torch.
"""

from __future__ import annotations

import math
import re
import types
import typing
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError

from higoc.registry import ALGORITHMS

# --------------------------------------------------------------------------------------
# Task registry: names only, so configs validate without highway-env or gymnasium-robotics.
# higoc.envs.tasks maps each name to its environment.

TaskKind = Literal["driving", "maze", "antmaze"]

TASKS: dict[str, TaskKind] = {
    "roundabout": "driving",
    "roundabout-lane": "driving",  # the roundabout with the ego's lane-relative features
    "intersection": "driving",
    "pointmaze-umaze": "maze",
    "pointmaze-medium": "maze",
    "pointmaze-large": "maze",
    # the ant on D4RL's antmaze maps (gymnasium-robotics AntMaze v5), D4RL's start, goal and
    # sparse reward: higoc.envs.antmaze
    "antmaze-umaze": "antmaze",
    "antmaze-medium": "antmaze",
    "antmaze-large": "antmaze",
}
# The task the antmaze data's goal-reaching ant is trained on by SAC (higoc.envs.ant: the ant on
# an open plane commanded to goals a few metres away). No config names it as its task: an
# antmaze config's data.sac is that run (ExperimentConfig.behaviour_key), trained with seed
# ANT_RUN_SEED whatever the data seed, so every antmaze dataset of one ant shares the ant.
ANT_GOAL_TASK = "ant-goal"
# the same ant commanded on from goal to goal for 1,000 steps, as the data's follower commands it
ANT_GOAL_CHAIN_TASK = "ant-goal-chain"
ANT_RUN_SEED = 0

Quality = Literal["expert", "medium", "medium-replay"]
# Where a dataset's behaviour comes from (DataSettings.behaviour). "scripted": the hand-written
# controllers of higoc.envs.behaviour (the earlier studies' data: one action per state, start
# to goal on the mazes). "sac": driving data recorded with SAC policies trained online on the
# task, as the paper did (expert = the converged policy, medium = an early-stopped checkpoint,
# medium-replay = the replay buffer up to it). "diverse" / "play": undirected maze navigation
# as D4RL's antmaze (a goal-reaching controller commanded to random goals, or to a few fixed
# ones, from random starts; never the task's own start-to-goal path on purpose). "directed"
# (antmaze): the controller commanded from the task's start to its goal, as D4RL's
# antmaze-umaze. On antmaze the controller is the goal-reaching ant of data.sac, commanded by
# the maze's BFS waypoints (higoc.envs.antmaze_data); there is no scripted ant. "minari": a
# Minari dataset on this machine (data.minari_dataset; D4RL's antmaze files, or one higoc
# exported), read by higoc.data.minari_io, its task from its environment (higoc.config.minari_root).
Behaviour = Literal["scripted", "sac", "diverse", "play", "directed", "minari"]
BEHAVIOURS: dict[str, tuple[str, ...]] = {
    "driving": ("scripted", "sac", "minari"),
    "maze": ("scripted", "diverse", "play", "minari"),
    "antmaze": ("diverse", "play", "directed", "minari"),
}
# the data fields of behaviour "minari" only, left out of a config's JSON (and so of every hash
# and key) where unset: the configs and keys of every other behaviour stay as they were
MINARI_FIELDS: tuple[str, ...] = ("minari_dataset", "minari_hash")
# a Minari dataset id, (namespace/)name-v<version>: Minari's DATASET_ID_RE (a namespace of two
# characters or more), ASCII, with the version its parser needs, no empty path segment. No "."
# anywhere, so an id never leads out of the Minari root
MINARI_DATASET_ID_PATTERN = (
    r"^(?:(?:[-_A-Za-z0-9]{2,}(?:/[-_A-Za-z0-9]+)*|[-_A-Za-z0-9](?:/[-_A-Za-z0-9]+)+)/)?[-_A-Za-z0-9]+-v[0-9]+$"
)

# Pictures of a run (higoc.viz: `higoc render`, `higoc plot value-map | subgoals`) lie in
# <artifact root>/media/<evaluation key>/ under these names; the API serves only such files.
# The pattern is matched against the whole name (re.fullmatch: a `$` would take a final newline).
MEDIA_DIR = "media"
MEDIA_NAME_PATTERN = r"[a-z0-9][a-z0-9._-]{0,80}\.(gif|mp4|png|svg|pdf)"
Algo = Literal["higoc", "cql", "iris", "bc", "gcbc", "iql"]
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
    ant_task: Literal["ant-goal", "ant-goal-chain"] = Field(
        "ant-goal",
        description="the goal-reaching ant's task (antmaze data only, higoc.envs.ant): 'ant-goal', an episode "
        "per goal; 'ant-goal-chain', 1,000-step episodes in which each arrival commands the next goal, as the "
        "data's waypoint follower does (not in the run's key when 'ant-goal')",
    )
    crash_penalty: float = Field(
        0.0,
        ge=0,
        le=1e6,
        description="subtracted from the reward of a step that ends its episode in a crash (a collision; the "
        "ant's flip) in SAC's TD target only: the buffer, the curve and every dataset keep the task's reward; "
        "0: none (and then not in the run's key)",
    )
    stop_when_flat: bool = Field(
        False,
        description="end the run at the first checkpoint where the expert rule finds its curve flattened "
        "(expert_window, expert_tolerance; then part of the run's key), env_steps then only a cap",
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


class DataSettings(_Frozen):
    """Dataset collection (stage 1)."""

    episodes: int = Field(ge=1, le=99_999, description="episodes the behaviour policy records")
    seed: int = Field(0, ge=0, le=11_999, description="collection seed; shared by every training seed")
    behaviour: Behaviour = Field(
        "scripted",
        description="where the behaviour policy comes from: scripted (higoc.envs.behaviour's controllers), "
        "sac (driving: SAC trained online on the task), diverse | play (mazes and antmaze: undirected "
        "navigation, D4RL antmaze's kinds), directed (antmaze: start to goal, D4RL's antmaze-umaze); "
        "higoc.config.BEHAVIOURS lists each task kind's",
    )
    reference_episodes: int = Field(
        ge=1, le=MAX_EVAL_EPISODES, description="episodes of the random and expert policies for the normalized score"
    )
    sac: SACSettings | None = Field(
        None,
        description="the SAC run and its checkpoint rules: the task's own policy with behaviour sac (completed "
        "from the preset's SAC_PRESETS entry), the goal-reaching ant the waypoints command on antmaze tasks "
        "(from ANT_SAC_PRESETS; trained on higoc.config.ANT_GOAL_TASK); None for every other behaviour",
    )
    minari_dataset: str | None = Field(
        None,
        max_length=200,
        pattern=MINARI_DATASET_ID_PATTERN,
        description="behaviour minari only: the Minari dataset id ((namespace/)name-v<version>, e.g. "
        "D4RL/antmaze/umaze-v1) in the local Minari root ($MINARI_DATASETS_PATH or ~/.minari/datasets); "
        "never downloaded at run time (`minari download ID` on a machine with internet)",
    )
    minari_hash: str | None = Field(
        None,
        pattern=r"^[0-9a-f]{32}$",
        description="behaviour minari only: sha256 (32 hex digits) of the dataset's files, filled in from the "
        "local root when the config is resolved (give it to pin the files: nothing is read until the dataset "
        "stage, which refuses files whose hash differs); in the dataset key, so changed files rebuild",
    )

    @model_validator(mode="after")
    def _minari_fields_fit(self) -> DataSettings:
        if self.behaviour == "minari":
            if self.minari_dataset is None:
                raise ValueError("data.minari_dataset: behaviour 'minari' needs the Minari dataset id")
            if self.minari_hash is None:
                raise ValueError("data.minari_hash: unset (it is filled in when the config is resolved)")
        else:
            for name in MINARI_FIELDS:
                if getattr(self, name) is not None:
                    raise ValueError(f"data.{name}: means nothing unless data.behaviour is 'minari'; leave it unset")
        return self

    @model_serializer(mode="wrap")
    def _without_unset_minari(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)
        for name in MINARI_FIELDS:
            if out.get(name, 0) is None:
                del out[name]
        return out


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
    # HiGoC's knob (higoc.registry.Algorithm.planner_settings), refused away from 0 for every
    # other algorithm; at 0 it is left out of the evaluation key (higoc.config.keys)
    terminal_value: float = Field(
        0.0,
        description="w (higoc only; ours, not the paper's): weight of a terminal term w * V_task(g_H) added to "
        "eq. (4)'s objective, V_task the flat CQL critic on r_env of the same data, policy settings and seed, "
        "as learned (its own scale, not the segment values'); finite, >= 0; 0 = off, the paper's objective",
    )

    @field_validator("terminal_value")
    @classmethod
    def _terminal_value_is_a_weight(cls, value: float) -> float:
        if not math.isfinite(value) or value < 0:
            raise ValueError(
                f"planner.terminal_value: must be a finite number >= 0 (the weight w of w * V_task(g_H); "
                f"0 = off), got {value!r}"
            )
        return value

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
