"""The algorithm registry is the one place that says what an algorithm reads and does."""

from __future__ import annotations

import inspect
import typing

import pytest
from pydantic import ValidationError

from higoc import config
from higoc.config import ExperimentConfig
from higoc.registry import ALGORITHMS, HIERARCHICAL_FIELDS


def task_for(algo: str) -> str:
    """A task the algorithm runs on: gcbc needs a goal in the observation (a maze)."""
    return "pointmaze-umaze" if algo == "gcbc" else "roundabout"


def test_every_entry_has_its_learner_and_no_learner_lacks_an_entry() -> None:
    """The learners register against the registry's names: the stages' table holds exactly its
    algorithms, the stacked table exactly those whose entry says trains_stacked."""
    from higoc.pipeline.batched import STACKED_LEARNERS
    from higoc.pipeline.learners import LEARNERS

    assert set(LEARNERS) == set(ALGORITHMS)
    assert set(STACKED_LEARNERS) == {name for name, a in ALGORITHMS.items() if a.trains_stacked}
    for name, algo in ALGORITHMS.items():
        learner = LEARNERS[name]
        assert list(inspect.signature(learner.train).parameters) == ["inputs"], name
        assert list(inspect.signature(learner.agent).parameters) == ["cfg", "policy", "goal_model"], name
        assert learner.train.__name__ == f"train_{name}" and learner.agent.__name__ == f"{name}_agent", name
        if algo.trains_stacked:
            assert STACKED_LEARNERS[name].__name__ == f"train_{name}_stacked", name
        assert algo.fields <= set(HIERARCHICAL_FIELDS)
        assert not algo.perturbs_goals or algo.has_goal_model


def test_the_config_schema_follows_the_registry() -> None:
    assert set(typing.get_args(config.Algo)) == set(ALGORITHMS) == set(config.ALGOS)
    assert config.GOAL_MODEL_ALGOS == {"higoc", "iris"}
    assert config.RELEVANT_FIELDS == {name: a.fields for name, a in ALGORITHMS.items()}


def test_stage_inputs_are_the_dependencies_the_stage_keys_hash() -> None:
    def inputs(**kw: object) -> dict[str, tuple[str, ...]]:
        return ExperimentConfig.model_validate({"task": "roundabout", "preset": "smoke", **kw}).stage_inputs()

    assert inputs(algo="higoc")["policy"] == ("dataset", "goal_model")  # eta > 0: goals perturbed
    assert inputs(algo="higoc", goal_noise_prob=0.0)["policy"] == ("dataset",)
    assert inputs(algo="iris")["policy"] == ("dataset",)
    assert inputs(algo="iris", policy={"eval_every": 10})["policy"] == ("dataset", "goal_model")  # its curve plans
    for algo in ("cql", "bc", "iql"):
        assert inputs(algo=algo) == {"dataset": (), "policy": ("dataset",), "evaluation": ("dataset", "policy")}
    assert inputs(algo="higoc")["evaluation"] == ("dataset", "goal_model", "policy")


def test_an_algorithm_s_policy_key_hashes_exactly_its_policy_fields() -> None:
    """Each knob an entry lists moves its policy key; a knob it does not list never does."""
    for algo in ALGORITHMS.values():
        assert set(algo.policy_fields) <= algo.fields
        if not algo.fields:
            continue
        base = ExperimentConfig(task=task_for(algo.name), preset="smoke", algo=algo.name)
        for name, value in [("goal_period", 7), ("beta", 0.5), ("future_goal_prob", 0.5), ("crash_penalty", 1.0)]:
            if name not in algo.fields:
                continue
            other = base.model_copy(update={name: value})
            moved = other.policy_key() != base.policy_key()
            assert moved == (name in algo.policy_fields), (algo.name, name)


def test_an_algorithm_specific_policy_setting_moves_only_its_owner_s_policy_key() -> None:
    """Each ALGORITHM_SETTINGS knob belongs to the entries that list it in policy_settings."""
    from higoc.registry import ALGORITHM_SETTINGS

    owned = {name for a in ALGORITHMS.values() for name in a.policy_settings}
    assert owned == set(ALGORITHM_SETTINGS) and owned <= set(config.PolicySettings.model_fields)
    for algo in ALGORITHMS.values():
        base = ExperimentConfig(task=task_for(algo.name), preset="smoke", algo=algo.name)
        assert base.policy is not None
        for name in ALGORITHM_SETTINGS:
            value = getattr(base.policy, name)
            if isinstance(value, str):  # a choice (iris_value): its owner's other one, refused elsewhere
                choices = typing.get_args(config.PolicySettings.model_fields[name].annotation)
                changed: object = next(c for c in choices if c != value)
                if name not in algo.policy_settings:
                    with pytest.raises(ValidationError, match=f"policy.{name}"):
                        ExperimentConfig(
                            task=task_for(algo.name), preset="smoke", algo=algo.name, policy={name: changed}
                        )
                    continue
            else:
                changed = value / 2
            other = ExperimentConfig(task=task_for(algo.name), preset="smoke", algo=algo.name, policy={name: changed})
            moved = other.policy_key() != base.policy_key()
            assert moved == (name in algo.policy_settings), (algo.name, name)
