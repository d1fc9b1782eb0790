"""The config is the one place a default lives (DESIGN.md, issue 25): no public function or class
of the science (higoc.algos, higoc.planning, higoc.data, higoc.envs) gives a default to a
parameter named like a config knob (a field of a settings group, a hierarchical knob), so a
caller that forgets one fails instead of silently running on a second, drifting default."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from collections.abc import Callable, Iterator
from typing import Any

from higoc.config import GROUPS, SACSettings
from higoc.registry import HIERARCHICAL_FIELDS

SCIENCE = ("higoc.algos", "higoc.planning", "higoc.data", "higoc.envs")
KNOBS: frozenset[str] = frozenset(
    {*HIERARCHICAL_FIELDS, *SACSettings.model_fields, *(f for g in GROUPS.values() for f in g.model_fields)}
)

# "module:qualified name(parameter)" -> why that default is not a second config default
ALLOWED: dict[str, str] = {
    "higoc.algos.iql:IQLSpec(goal_period)": "1 means flat (no goal input, one segment step): the flat IQL "
    "learner's shape, not HiGoC's goal period, which the goal-conditioned learner always passes",
    "higoc.algos.iql:make_iql_nets(goal_period)": "None means flat, not goal-conditioned (train_iql); "
    "HiGoC's IQL low level passes cfg.goal_period",
    "higoc.algos.goal_models:GoalModelSpec(hidden_layers)": "not a config knob (GoalModelSettings has no "
    "hidden_layers): every goal model has two, and checkpoints record the value",
    "higoc.data.datasets:DatasetMeta(reference_episodes)": "how dataset headers written before the field "
    "existed load (DatasetMeta(**header), 0: not recorded); collect_dataset always sets it",
}


def _public(module: Any) -> Iterator[tuple[str, Callable[..., Any]]]:
    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isfunction(obj):
            yield name, obj
        elif inspect.isclass(obj):
            yield name, obj
            for attr, member in vars(obj).items():
                if not attr.startswith("_") and inspect.isfunction(member):
                    yield f"{name}.{attr}", member


def science_defaults() -> dict[str, Any]:
    """Every "module:name(parameter)" of the science whose parameter is a config knob with a default."""
    found: dict[str, Any] = {}
    for package_name in SCIENCE:
        package = importlib.import_module(package_name)
        modules = [package_name] + [m.name for m in pkgutil.walk_packages(package.__path__, package_name + ".")]
        for module_name in modules:
            module = importlib.import_module(module_name)
            for qualname, fn in _public(module):
                try:
                    params = inspect.signature(fn).parameters
                except (TypeError, ValueError):  # a builtin or extension without a signature
                    continue
                for p in params.values():
                    if p.name in KNOBS and p.default is not inspect.Parameter.empty:
                        found[f"{module_name}:{qualname}({p.name})"] = p.default
    return found


def test_the_science_gives_no_config_knob_a_default() -> None:
    found = science_defaults()
    second_defaults = {k: v for k, v in found.items() if k not in ALLOWED}
    assert not second_defaults, (
        "a config knob has a default in the science (the config's is the only one; make the argument "
        f"required, or add it to ALLOWED with the reason): {second_defaults}"
    )
    # an allowance for a default that is gone is stale
    assert set(ALLOWED) <= set(found), f"stale allowances: {set(ALLOWED) - set(found)}"


def test_the_scan_sees_the_knobs_and_the_science() -> None:
    # the scan is not vacuous: the knob names it looks for, and the allowed defaults it finds
    assert {"metrics_every", "compute_dtype", "future_goal_prob", "crash_penalty", "behaviour", "seed"} <= KNOBS
    assert set(ALLOWED) <= set(science_defaults())
