"""The algorithms, one entry each: what it reads from a config, whether it has a goal model,
whether its seeds can train stacked (in the spirit of ogbench's ``agents`` dict and d3rlpy's
``register_learnable``). Nothing else branches on an algorithm's name.

Torch-free, like higoc.config (which reads it to resolve and hash configs), so it holds facts
only. The code registers itself against these names: each algorithm's training and agent
functions in higoc.pipeline.learners.LEARNERS, its stacked learner in
higoc.pipeline.batched.STACKED_LEARNERS (tests/test_registry.py checks both tables name exactly
these algorithms).
"""

from __future__ import annotations

from dataclasses import dataclass

# The top-level config knobs of the hierarchical algorithms (higoc.config.ExperimentConfig).
HIERARCHICAL_FIELDS: tuple[str, ...] = (
    "horizon",
    "goal_period",
    "goal_noise_prob",
    "beta",
    "prior_weight",
    "goal_model",
    "future_goal_prob",
    "perturb_scale",
    "crash_penalty",
)

# The higoc.config.PolicySettings knobs that only one algorithm reads. Each belongs to the
# entry that lists it in ``policy_settings``: hashed into that algorithm's policy key and left
# out of every other's, so adding one leaves the keys of the other algorithms as they were.
ALGORITHM_SETTINGS: tuple[str, ...] = ("iql_expectile", "iql_temperature", "iris_value", "low_level")

# The higoc.config.PlannerSettings knobs that only one algorithm reads (listed in its
# ``planner_settings``): refused away from their default elsewhere, and hashed into the
# evaluation key only away from it (so adding one leaves every earlier key as it was).
ALGORITHM_PLANNER_SETTINGS: tuple[str, ...] = ("terminal_value",)

# HiGoC's low-level learners (PolicySettings.low_level; paper IV-B takes any model-free offline RL
# algorithm there), each with the ALGORITHM_SETTINGS it brings into its owner's policy key: the
# "iql" low level reads IQL's knobs as algo iql does, the "cql" one reads none of them.
LOW_LEVEL_SETTINGS: dict[str, tuple[str, ...]] = {"cql": (), "iql": ("iql_expectile", "iql_temperature")}


@dataclass(frozen=True)
class Algorithm:
    """One algorithm of the study.

    ``fields``: the hierarchical knobs (HIERARCHICAL_FIELDS) that mean something for it; the
    others are refused in its configs and left out of its hashes. ``has_goal_model``: it has a
    goal-model stage (a CVAE or VAE on the dataset) and its agent proposes sub-goals with it.
    ``perturbs_goals``: its policy stage reads the goal model to perturb training goals when
    goal_noise_prob > 0 (paper 4.B.2), so the goal model's key and perturb_scale enter its
    policy key then. ``policy_fields``: the knobs its policy stage reads, hashed into the
    policy key (the planner's knobs enter only the evaluation key). ``policy_settings``: the
    algorithm-specific PolicySettings knobs (ALGORITHM_SETTINGS) it reads; where they include
    ``low_level``, the chosen learner's LOW_LEVEL_SETTINGS too (``settings_read``).
    ``planner_settings``: the algorithm-specific PlannerSettings knobs (ALGORITHM_PLANNER_SETTINGS)
    its evaluation reads (HiGoC's terminal value: ``planner.terminal_value``).
    ``trains_stacked``: the members of one study cell (its seeds) can train as one stacked
    program (higoc.pipeline.batched.STACKED_LEARNERS); False where it trains one seed at a time.
    """

    name: str
    summary: str
    fields: frozenset[str]
    has_goal_model: bool
    perturbs_goals: bool
    policy_fields: tuple[str, ...]
    policy_settings: tuple[str, ...] = ()
    trains_stacked: bool = False
    planner_settings: tuple[str, ...] = ()

    def settings_read(self, low_level: str) -> tuple[str, ...]:
        """The ALGORITHM_SETTINGS its policy stage reads with PolicySettings.low_level = low_level:
        its own, plus the low-level learner's where it chooses one (higoc)."""
        if "low_level" not in self.policy_settings:
            return self.policy_settings
        return (*self.policy_settings, *LOW_LEVEL_SETTINGS[low_level])


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm(
            "higoc",
            "HiGoC: CVAE goal model, goal-conditioned CQL (or IQL) on r_env + beta r_TDM, CEM sub-goal planner",
            fields=frozenset(HIERARCHICAL_FIELDS),
            has_goal_model=True,
            perturbs_goals=True,
            policy_fields=("goal_period", "goal_noise_prob", "beta", "future_goal_prob", "crash_penalty"),
            trains_stacked=True,
            policy_settings=("low_level",),  # cql | iql; "iql" also reads LOW_LEVEL_SETTINGS["iql"]
            # w * V_task(g_H) on the last sub-goal, V_task another run's flat CQL critic (ours)
            planner_settings=("terminal_value",),
        ),
        Algorithm(
            "cql",
            "flat CQL on the env reward: no goals, no planner",
            fields=frozenset(),
            has_goal_model=False,
            perturbs_goals=False,
            policy_fields=(),
            trains_stacked=True,
        ),
        Algorithm(
            # goal proposer (goal_model, goal_period) and look-ahead; no TDM reward, no goal
            # noise, no latent prior term in its candidate scoring
            "iris",
            "IRIS: CVAE goal proposer, task value on r_env (flat CQL, or BCQ as the IRIS paper), goal-conditioned BC",
            fields=frozenset({"horizon", "goal_period", "goal_model"}),
            has_goal_model=True,
            perturbs_goals=False,
            policy_fields=("goal_period",),  # its GCBC's goals lie up to MAX_GOAL_SEGMENTS periods ahead
            trains_stacked=True,
            policy_settings=("iris_value",),  # cql | bcq; BCQ's own knobs: higoc.config.BCQ_SETTINGS
        ),
        Algorithm(
            "bc",
            "behaviour cloning of the dataset's actions",
            fields=frozenset(),
            has_goal_model=False,
            perturbs_goals=False,
            policy_fields=(),
            trains_stacked=True,
        ),
        Algorithm(
            "gcbc",
            "goal-conditioned BC: BC on the data with the observation's goal relabelled by a later state of "
            "the same trajectory, commanded at evaluation by the task's goal (mazes)",
            fields=frozenset(),
            has_goal_model=False,
            perturbs_goals=False,
            policy_fields=(),
            trains_stacked=True,
        ),
        Algorithm(
            "iql",
            "flat IQL on the env reward: expectile value, advantage-weighted actor (Kostrikov et al. 2021)",
            fields=frozenset(),
            has_goal_model=False,
            perturbs_goals=False,
            policy_fields=(),
            trains_stacked=True,
            policy_settings=("iql_expectile", "iql_temperature"),
        ),
    )
}
