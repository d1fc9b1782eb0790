"""Sweep expansion: a request {name, base, grid} becomes resolved, validated, de-duplicated
experiment configs (higoc.config.ExperimentConfig), or a RequestInvalid naming the field.

Pure (no database): the API stores what this returns.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from higoc.config import (
    CONFIG_FIELDS,
    HIERARCHICAL_FIELDS,
    RELEVANT_FIELDS,
    ExperimentConfig,
    set_dotted,
    strip_irrelevant,
)
from service.errors import RequestInvalid

# JSON numbers beyond this lose precision in JavaScript and overflow BIGINT columns.
MAX_ABS_INT = 2**53
_GROUPS = ("data", "goal_model_train", "policy", "planner", "evaluation")


@dataclass(frozen=True)
class Cell:
    config: ExperimentConfig
    grid_entry: int
    axes: dict[str, Any]


def _err(loc: Sequence[str | int], msg: str, type_: str = "value_error", **ctx: Any) -> dict[str, Any]:
    return {"loc": list(loc), "msg": msg, "type": type_, **ctx}


def check_json_values(value: Any, loc: list[str | int]) -> None:
    """Refuse what the database or a JSON response cannot hold: NUL in strings, non-finite
    floats, integers past 2**53."""
    if isinstance(value, str):
        if "\x00" in value:
            raise RequestInvalid([_err(loc, "must not contain NUL characters")])
    elif isinstance(value, bool):
        return
    elif isinstance(value, int):
        if abs(value) > MAX_ABS_INT:
            raise RequestInvalid([_err(loc, "integer out of range (|x| <= 2**53)")])
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise RequestInvalid([_err(loc, "must be a finite number")])
    elif isinstance(value, Mapping):
        for k, v in value.items():
            check_json_values(k, loc)
            check_json_values(v, [*loc, str(k)])
    elif isinstance(value, list):
        for i, v in enumerate(value):
            check_json_values(v, [*loc, i])


def grid_entries(grid: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> list[dict[str, list[Any]]]:
    """Normalise the grid to a list of {axis: [values]} (a scalar is a one-value axis)."""
    entries = [grid] if isinstance(grid, Mapping) else list(grid)
    out: list[dict[str, list[Any]]] = []
    for i, entry in enumerate(entries):
        loc: list[str | int] = ["body", "grid", i] if not isinstance(grid, Mapping) else ["body", "grid"]
        if not isinstance(entry, Mapping):
            raise RequestInvalid([_err(loc, "a grid entry must be an object {axis: value or [values]}")])
        axes: dict[str, list[Any]] = {}
        for axis, values in entry.items():
            if not isinstance(axis, str) or not axis or any(not p for p in axis.split(".")):
                raise RequestInvalid(
                    [_err([*loc, str(axis)], "axis must be a config field name, dotted for a group (policy.steps)")]
                )
            vals = list(values) if isinstance(values, list) else [values]
            if not vals:
                raise RequestInvalid([_err([*loc, axis], "an axis needs at least one value")])
            axes[axis] = vals
        out.append(axes)
    return out


def count_cells(entries: list[dict[str, list[Any]]]) -> int:
    return sum(math.prod(len(v) for v in axes.values()) for axes in entries)


def expand(base: Mapping[str, Any], grid: Mapping[str, Any] | Sequence[Mapping[str, Any]], max_runs: int) -> list[Cell]:
    """All cells of the grid's union, in grid order, identical configs merged (first kept)."""
    check_json_values(dict(base), ["body", "base"])
    check_json_values(grid if isinstance(grid, Mapping) else list(grid), ["body", "grid"])
    entries = grid_entries(grid)
    n = count_cells(entries)
    if n > max_runs:
        raise RequestInvalid(
            [
                _err(
                    ["body", "grid"],
                    f"the grid would make {n} runs; at most {max_runs} are allowed (HIGOC_MAX_RUNS)",
                    "too_many_runs",
                    cells=n,
                    max_runs=max_runs,
                )
            ]
        )
    union_loc = not isinstance(grid, Mapping)
    seen: set[str] = set()
    cells: list[Cell] = []
    for i, axes in enumerate(entries):
        entry_loc: list[str | int] = ["body", "grid", i] if union_loc else ["body", "grid"]
        names = list(axes)
        for combo in itertools.product(*(axes[a] for a in names)):
            values: dict[str, Any] = copy.deepcopy(dict(base))
            for axis, value in zip(names, combo, strict=True):
                try:
                    set_dotted(values, axis, copy.deepcopy(value))
                except ValueError as exc:
                    raise RequestInvalid([_err([*entry_loc, axis], str(exc))]) from None
            cell_axes = dict(zip(names, combo, strict=True))
            _check_scalars(values, names, entry_loc)
            algo = values.get("algo", "higoc")
            if algo in RELEVANT_FIELDS:
                for axis in names:
                    top = axis.split(".")[0]
                    if top in HIERARCHICAL_FIELDS and top not in RELEVANT_FIELDS[algo]:
                        raise RequestInvalid(
                            [
                                _err(
                                    [*entry_loc, axis],
                                    f"axis {top!r} means nothing for algo {algo!r}; put it only in grid "
                                    f"entries of {', '.join(a for a in sorted(RELEVANT_FIELDS) if top in RELEVANT_FIELDS[a])}",
                                    "irrelevant_axis",
                                    grid_entry=i,
                                    algo=algo,
                                )
                            ]
                        )
                # a base knob that means nothing for this cell's algo is dropped, so a base
                # goal_period does not stop a CQL grid entry
                values = strip_irrelevant(values)
            try:
                cfg = ExperimentConfig.model_validate(values)
            except (TypeError, ValueError) as exc:
                if not isinstance(exc, ValidationError):  # a check that crashed on odd input
                    raise RequestInvalid(
                        [_err(["body", "base"], f"invalid config: {exc}", grid_entry=i, cell=_jsonable(cell_axes))]
                    ) from None
                raise RequestInvalid(
                    [
                        _err(
                            [
                                *(entry_loc if _from_grid(e["loc"], names) else ["body", "base"]),
                                *[str(p) for p in e["loc"]],
                            ],
                            e["msg"],
                            e["type"],
                            grid_entry=i,
                            cell=_jsonable(cell_axes),
                        )
                        for e in exc.errors(include_url=False)
                    ]
                ) from None
            h = cfg.config_hash()
            if h in seen:
                continue
            seen.add(h)
            cells.append(Cell(cfg, i, cell_axes))
    return cells


def _check_scalars(values: Mapping[str, Any], axes: list[str], entry_loc: list[str | int]) -> None:
    """Top-level knobs are single values. higoc.config looks task/algo/preset up in dicts
    before its field checks run, so an object or array there must be refused here first."""
    for name, value in values.items():
        if name not in CONFIG_FIELDS or name in _GROUPS or not isinstance(value, dict | list):
            continue
        loc = [*entry_loc, name] if name in axes else ["body", "base", name]
        raise RequestInvalid([_err(loc, "must be a single value, not an object or array", "scalar_type")])


def _from_grid(loc: tuple[Any, ...], axes: list[str]) -> bool:
    """Whether a pydantic error location points at a value the grid (not the base) set."""
    dotted = ".".join(str(p) for p in loc)
    return any(dotted == a or dotted.startswith(a + ".") or a.startswith(dotted + ".") for a in axes)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)
