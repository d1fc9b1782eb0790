"""The experiment config: the contract between the API (which validates and hashes configs) and
the science (which runs them). It imports no torch and no environment package, so the API process
can validate a config without loading either; pydantic and higoc.registry are all it reads.

One job per module, each importing only those below it (the import contracts in pyproject.toml):

- ``experiment``: ExperimentConfig (one cell of a sweep), its resolution from a preset, its
  validators; set_dotted, strip_irrelevant, CONFIG_FIELDS.
- ``keys``: the stage keys (dataset, behaviour, goal model, policy, policy batch, evaluation)
  as functions of a resolved config, the versions hashed into them (STAGE_VERSIONS,
  TASK_VERSIONS), canonical_json and stable_hash.
- ``presets``: PRESETS per (preset, task kind), SAC_PRESETS, CQL's published settings,
  IQL_MAZE and the defaults of the hierarchical knobs (HIERARCHICAL_DEFAULTS): the only place a
  default of the science lives, besides the fields' own defaults in ``schema``.
- ``minari_root``: a Minari dataset on this machine (data.behaviour "minari"): the local root,
  its metadata, the hash of its files and the task of its environment, standard library only.
- ``schema``: the task names and kinds (TASKS, TaskKind), the Literal choices, the limits, the
  free-text rule and the settings groups (SACSettings, DataSettings, GoalModelSettings,
  PolicySettings, PlannerSettings, EvalSettings; GROUPS).

Import the names from here (``from higoc.config import ExperimentConfig``); the modules are the
layout, this package is the interface.
"""

from higoc.config.experiment import CONFIG_FIELDS, ExperimentConfig, set_dotted, strip_irrelevant
from higoc.config.keys import (
    BCQ_SETTINGS,
    POLICY_FIELDS_KEYED_WHEN_SET,
    STAGE_VERSIONS,
    TASK_VERSIONS,
    canonical_json,
    stable_hash,
)
from higoc.config.presets import (
    ANT_SAC_PRESETS,
    CQL_PUBLISHED_POLICY,
    HIERARCHICAL_DEFAULTS,
    IQL_MAZE,
    PRESETS,
    SAC_PRESETS,
)
from higoc.config.schema import (
    ALGOS,
    ANT_GOAL_CHAIN_TASK,
    ANT_GOAL_TASK,
    ANT_RUN_SEED,
    BEHAVIOURS,
    FREE_TEXT_PATTERN,
    GOAL_MODEL_ALGOS,
    GROUPS,
    MAX_EVAL_EPISODES,
    MAX_SEED,
    MAX_STEPS,
    MAX_WIDTH,
    MEDIA_DIR,
    MEDIA_NAME_PATTERN,
    MINARI_FIELDS,
    RELEVANT_FIELDS,
    SAC_RULE_FIELDS,
    TASKS,
    Algo,
    Behaviour,
    DataSettings,
    EvalSettings,
    GoalModelKind,
    GoalModelSettings,
    PlannerSettings,
    PolicySettings,
    Preset,
    Quality,
    SACSettings,
    TaskKind,
    check_free_text,
)
from higoc.registry import HIERARCHICAL_FIELDS

__all__ = [
    # experiment
    "CONFIG_FIELDS",
    "ExperimentConfig",
    "set_dotted",
    "strip_irrelevant",
    # keys
    "BCQ_SETTINGS",
    "POLICY_FIELDS_KEYED_WHEN_SET",
    "STAGE_VERSIONS",
    "TASK_VERSIONS",
    "canonical_json",
    "stable_hash",
    # presets
    "ANT_SAC_PRESETS",
    "CQL_PUBLISHED_POLICY",
    "HIERARCHICAL_DEFAULTS",
    "IQL_MAZE",
    "PRESETS",
    "SAC_PRESETS",
    # schema
    "ALGOS",
    "ANT_GOAL_CHAIN_TASK",
    "ANT_GOAL_TASK",
    "ANT_RUN_SEED",
    "BEHAVIOURS",
    "FREE_TEXT_PATTERN",
    "GOAL_MODEL_ALGOS",
    "GROUPS",
    "MAX_EVAL_EPISODES",
    "MAX_SEED",
    "MAX_STEPS",
    "MAX_WIDTH",
    "MEDIA_DIR",
    "MEDIA_NAME_PATTERN",
    "MINARI_FIELDS",
    "RELEVANT_FIELDS",
    "SAC_RULE_FIELDS",
    "TASKS",
    "Algo",
    "Behaviour",
    "DataSettings",
    "EvalSettings",
    "GoalModelKind",
    "GoalModelSettings",
    "PlannerSettings",
    "PolicySettings",
    "Preset",
    "Quality",
    "SACSettings",
    "TaskKind",
    "check_free_text",
    # higoc.registry's, read through the config by the service
    "HIERARCHICAL_FIELDS",
]
