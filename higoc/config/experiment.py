"""The experiment config: one cell of a sweep, as the service stores it and the workers run it
(higoc.config's experiment).

A config names the paper's knobs (task, dataset quality, algorithm, look-ahead H, goal period
N, goal noise eta, TDM weight beta, prior weight lambda, goal model) plus a preset that supplies
the budget (training steps, dataset and evaluation episodes, network sizes, CEM knobs). Any of
the preset's values can be overridden per group (``{"policy": {"steps": 2000}}``). After
construction every group is complete, so the stored JSON is the resolved config and a run can
be reproduced even if a preset's defaults change later.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field, ValidationInfo, field_validator, model_validator

from higoc.config import keys, minari_root
from higoc.config.keys import canonical_json, stable_hash
from higoc.config.presets import ANT_SAC_PRESETS, HIERARCHICAL_DEFAULTS, PRESETS, SAC_PRESETS
from higoc.config.schema import (
    ANT_GOAL_TASK,
    BEHAVIOURS,
    MAX_SEED,
    RELEVANT_FIELDS,
    TASKS,
    Algo,
    DataSettings,
    EvalSettings,
    GoalModelKind,
    GoalModelSettings,
    PlannerSettings,
    PolicySettings,
    Preset,
    Quality,
    TaskKind,
    _Frozen,
    check_free_text,
)
from higoc.registry import ALGORITHM_PLANNER_SETTINGS, ALGORITHMS, HIERARCHICAL_FIELDS, Algorithm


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
        _resolve_minari(values)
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
        # the SAC run behind the data: the task's own (behaviour sac) or, on antmaze, the ant's
        run_presets = ANT_SAC_PRESETS if TASKS[task] == "antmaze" else SAC_PRESETS
        wants_run = TASKS[task] == "antmaze" or (isinstance(data, dict) and data.get("behaviour") == "sac")
        if isinstance(data, dict) and wants_run and isinstance(preset, str):
            sac = data.get("sac")
            if isinstance(sac, BaseModel):
                sac = sac.model_dump()
            if sac is None:
                sac = {}
            if not isinstance(sac, dict):
                raise ValueError("data.sac: must be an object of overrides")
            values["data"] = {**data, "sac": {**run_presets.get(preset, {}), **sac}}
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
        if self.data.sac is not None and self.data.behaviour != "sac" and self.task_kind != "antmaze":
            raise ValueError(
                "data.sac: means nothing unless data.behaviour is 'sac' (or the task is an antmaze, whose "
                "data.sac is its goal-reaching ant); leave it unset"
            )
        if self.data.sac is not None and self.data.sac.ant_task != ANT_GOAL_TASK and self.task_kind != "antmaze":
            raise ValueError("data.sac.ant_task: the goal-reaching ant's task, for antmaze data only; leave it unset")
        if self.quality == "medium-replay" and self.data.behaviour != "sac":
            raise ValueError("quality: medium-replay is the SAC replay buffer; it needs data.behaviour 'sac'")
        if self.task_kind == "antmaze" and self.quality != "expert":
            raise ValueError(
                f"quality: antmaze data is D4RL's one kind, the goal-reaching ant's ('expert'), not {self.quality!r}"
            )
        return self

    @model_validator(mode="after")
    def _gcbc_needs_a_goal(self) -> ExperimentConfig:
        if self.algo == "gcbc" and self.task_kind not in ("maze", "antmaze"):
            raise ValueError(
                f"algo: gcbc is commanded by the goal a maze's observation holds; {self.task} "
                f"({self.task_kind}) has none: use a maze or antmaze task"
            )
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

    @model_validator(mode="after")
    def _terminal_value_is_higoc_s(self) -> ExperimentConfig:
        assert self.planner is not None
        if self.planner.terminal_value != 0.0 and "terminal_value" not in self.algorithm.planner_settings:
            raise ValueError(
                f"planner.terminal_value: {self.planner.terminal_value!r} weighs a terminal value in HiGoC's "
                f"planner objective and means nothing for algo {self.algo!r} (algo higoc only); leave it unset"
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

    @property
    def reads_task_critic(self) -> bool:
        """The evaluation reads a flat task critic: HiGoC's planner with a terminal value
        (planner.terminal_value > 0). The one place that says it."""
        assert self.planner is not None
        return "terminal_value" in self.algorithm.planner_settings and self.planner.terminal_value > 0

    def task_critic_config(self) -> ExperimentConfig | None:
        """The run whose policy artifact is this evaluation's task critic V_task (None where it
        reads none): flat CQL (algo cql) on the same task, data, policy settings and seed, so its
        policy key is that of the `cql` run beside this one in a sweep, whose artifact is reused
        (or built once for both). IRIS's CQL task value is the same networks (the same learner
        on the same batches from the same initialisation), but its key also hashes IRIS's goal
        period, and IRIS with policy.iris_value "bcq" has none."""
        if not self.reads_task_critic:
            return None
        assert self.policy is not None
        # HiGoC's own choice of low-level learner is not the flat critic's: cql's default
        policy = {**self.policy.model_dump(), "low_level": "cql"}
        return ExperimentConfig(
            task=self.task,
            quality=self.quality,
            algo="cql",
            label="task critic",
            preset=self.preset,
            seed=self.seed,
            data=self.data,
            policy=policy,
            evaluation=self.evaluation,
        )

    def task_critic_key(self) -> str | None:
        """The policy key of `task_critic_config` (None where the evaluation reads none)."""
        critic = self.task_critic_config()
        return None if critic is None else critic.policy_key()

    def stage_inputs(self) -> dict[str, tuple[str, ...]]:
        """The upstream artifacts each of this config's stages reads, exactly the ones its
        stage key hashes, in build order: the dispatcher's plan (workers/stage_cache.py) and
        `higoc run` follow it. A stage is named by its artifact kind (higoc.artifacts.STAGE_KINDS)
        or, for one another config builds, by what it is to this run (higoc.artifacts.NAMED_INPUTS:
        "task_critic", a policy artifact, where `reads_task_critic`); `stage_artifacts` says
        which artifact each name is."""
        gm: tuple[str, ...] = ("goal_model",) if self.uses_goal_model else ()
        critic: tuple[str, ...] = ("task_critic",) if self.reads_task_critic else ()
        inputs: dict[str, tuple[str, ...]] = {"dataset": ()}
        if gm:
            inputs["goal_model"] = ("dataset",)
        inputs["policy"] = ("dataset", *gm) if self.policy_reads_goal_model else ("dataset",)
        if critic:
            inputs["task_critic"] = ("dataset",)  # the critic's own dataset key is this run's
        inputs["evaluation"] = ("dataset", *gm, "policy", *critic)
        return inputs

    def stage_artifacts(self) -> dict[str, tuple[str, str, ExperimentConfig]]:
        """Every stage of `stage_inputs`, by name, in build order: (its artifact kind, its key,
        the config that builds it). This config's own stages are its `stage_keys`; the task
        critic is the policy artifact of `task_critic_config`."""
        keys = self.stage_keys()
        out: dict[str, tuple[str, str, ExperimentConfig]] = {}
        for name in self.stage_inputs():
            if name == "task_critic":
                critic = self.task_critic_config()
                assert critic is not None and critic.dataset_key() == keys["dataset"]
                out[name] = ("policy", critic.policy_key(), critic)
            else:
                key = keys[name]
                assert key is not None
                out[name] = (name, key, self)
        return out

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
    # (higoc.config.keys computes them; these methods are what every caller uses)

    def behaviour_key(self) -> str | None:
        return keys.behaviour_key(self)

    def behaviour_run(self) -> tuple[str, int] | None:
        """The task and seed of the SAC run behind the data (None where there is none): the
        config's task and data seed (behaviour sac), or on antmaze the ant's task (data.sac.ant_task) and ANT_RUN_SEED."""
        return keys.behaviour_run(self)

    def dataset_key(self) -> str:
        return keys.dataset_key(self)

    def goal_model_key(self) -> str | None:
        return keys.goal_model_key(self)

    def policy_key(self) -> str:
        return keys.policy_key(self)

    def policy_batch_key(self) -> str | None:
        return keys.policy_batch_key(self)

    def evaluation_key(self) -> str:
        return keys.evaluation_key(self)

    def stage_keys(self) -> dict[str, str | None]:
        return keys.stage_keys(self)


def _resolve_minari(values: dict[str, Any]) -> None:
    """data.behaviour "minari" without data.minari_hash: the dataset in the local Minari root
    fills in the hash of its files, its episodes (unless data.episodes says how many of the
    first to read) and the task (from its environment; a task given must be that one). A config
    that carries its hash (a stored one) is not read from disk: it validates anywhere, and the
    dataset stage checks the files against it (higoc.data.minari_io)."""
    data = values.get("data")
    if isinstance(data, BaseModel):
        data = data.model_dump()
    if not isinstance(data, dict) or data.get("behaviour") != "minari":
        return
    if data.get("minari_hash") is not None:
        if data.get("episodes") is None:
            # the preset's number would silently read only the first ones: say how many
            raise minari_root.MinariDatasetError(
                "data.episodes: a config that pins data.minari_hash must say how many of the dataset's "
                "episodes to read (resolving it without the hash fills in all of them)"
            )
        return
    task = values.get("task")
    resolved, found_task = minari_root.resolve_data(data, task if isinstance(task, str) else None)
    values["data"] = resolved
    if task is None:
        values["task"] = found_task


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
    """Drop the hierarchical knobs that mean nothing for ``values['algo']``, and the planner
    knobs only another algorithm reads (higoc.registry.ALGORITHM_PLANNER_SETTINGS: a sweep's base
    planner.terminal_value does not stop its CQL cells)."""
    algo = values.get("algo", "higoc")
    relevant = RELEVANT_FIELDS.get(algo, frozenset(HIERARCHICAL_FIELDS))
    out = {k: v for k, v in values.items() if k in relevant or k not in HIERARCHICAL_FIELDS}
    planner = out.get("planner")
    if algo in ALGORITHMS and isinstance(planner, dict):
        read = ALGORITHMS[algo].planner_settings
        out["planner"] = {k: v for k, v in planner.items() if k in read or k not in ALGORITHM_PLANNER_SETTINGS}
    return out


CONFIG_FIELDS: tuple[str, ...] = tuple(ExperimentConfig.model_fields)
