"""Sweep-level views the dashboard, the CLI and the API share: learning curves grouped by any
config field (mean and a band over seeds at each gradient step), the paired comparison of two
values of a field, and the interquartile mean per value with rliable's stratified bootstrap.

Pure: takes the rows `service.records` reads (one mapping per run) and returns plain dicts
in the API's shapes. The statistics themselves live in `service.compare`.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

from service.compare import MIN_SEEDS_TO_CALL, paired_seed_difference, stratified_bootstrap_iqm
from service.fields import NONE_TEXT, TABLE_FIELDS, Key, order_values, ordered_keys
from service.tables import csv_text

NONE_LABEL = NONE_TEXT  # how a missing value (e.g. the horizon of CQL) is written in a query and on the page


def value_label(value: Any) -> str:
    """A config value as text: the form ``a``/``b`` of a comparison are matched against."""
    return NONE_LABEL if value is None else str(value)


def group_label(fields: Sequence[str], key: Key) -> str:
    if len(fields) == 1:
        return value_label(key[0])
    return ", ".join(f"{f}={value_label(v)}" for f, v in zip(fields, key, strict=True))


def curve_groups(
    runs: Sequence[Mapping[str, Any]],
    points: Mapping[int, Sequence[tuple[int, float]]],
    group_by: Sequence[str],
) -> list[dict[str, Any]]:
    """One entry per value of ``group_by`` among runs with points: at each logged step, the
    mean over the runs (seeds) that logged it, the sample std (ddof=1; None with one run)
    and n; ``seeds`` counts the group's distinct seeds (a legend's n: a group spanning
    qualities has more runs than seeds). The band drawn is mean ± std."""
    members: dict[Key, list[int]] = {}
    seed_of = {int(run["id"]): run.get("seed") for run in runs}
    for run in runs:
        if int(run["id"]) in points:
            members.setdefault(tuple(run.get(f) for f in group_by), []).append(int(run["id"]))
    out = []
    for key in ordered_keys(members):
        at: dict[int, list[float]] = {}
        for rid in members[key]:
            last: dict[int, float] = {}
            for step, value in points[rid]:
                last[step] = value  # a step logged twice (a retried attempt): the last write
            for step, value in last.items():
                at.setdefault(step, []).append(value)
        steps = sorted(at)
        means = [math.fsum(at[s]) / len(at[s]) for s in steps]
        stds = [statistics.stdev(at[s]) if len(at[s]) > 1 else None for s in steps]
        out.append(
            {
                "key": list(key),
                "label": group_label(group_by, key),
                "runs": len(members[key]),
                "seeds": len({seed_of[rid] for rid in members[key]}),
                "steps": steps,
                "mean": means,
                "std": stds,
                "n": [len(at[s]) for s in steps],
            }
        )
    return out


# The score a learning curve's page and `higoc plot` show first: the evaluation score logged
# during training, else the one measured once after it.
SCORE_CURVES = ("curve/normalized_score", "eval/normalized_score")
EVAL_PREFIX = "eval/"  # measured by the evaluation stage, logged at step = its episode count
EVAL_NOTE = "eval/* is measured once, after training: drawn at the policy's last gradient step (policy.steps)"


def default_curve(names: Sequence[str]) -> str | None:
    """The curve shown when none is asked for: an evaluation score when the sweep logged one,
    else the first training curve, else the first name (None: nothing logged)."""
    for name in SCORE_CURVES:
        if name in names:
            return name
    return next((n for n in names if not n.startswith(EVAL_PREFIX)), names[0] if names else None)


def at_last_gradient_step(
    runs: Sequence[Mapping[str, Any]], points: Mapping[int, Sequence[tuple[int, float]]]
) -> dict[int, list[tuple[int, float]]]:
    """An eval/* curve's points moved to the x of a gradient-steps axis: the evaluation stage
    logs them at step = its episode count, after the policy's last gradient step, so each
    run's last value is drawn at its ``policy.steps``. Runs without policy.steps are dropped."""
    steps = {int(r["id"]): r.get("policy.steps") for r in runs}
    out = {}
    for rid, pts in points.items():
        last = steps.get(rid)
        if pts and isinstance(last, int):
            out[rid] = [(last, pts[-1][1])]
    return out


def _side(rows: Sequence[Mapping[str, Any]], field: str, value: str, metric: str) -> list[Mapping[str, Any]]:
    return [r for r in rows if value_label(r.get(field)) == value and r.get(metric) is not None]


def _per_seed(rows: Sequence[Mapping[str, Any]], metric: str) -> dict[int, float]:
    """seed -> the side's score at that seed: the mean over its runs with that seed (one run,
    unless the side spans several cells, e.g. tasks)."""
    by_seed: dict[int, list[float]] = {}
    for r in rows:
        by_seed.setdefault(int(r["seed"]), []).append(float(r[metric]))
    return {s: math.fsum(v) / len(v) for s, v in by_seed.items()}


def _strata(rows: Sequence[Mapping[str, Any]], metric: str) -> list[list[float]]:
    """Runs grouped by cell (their config but the seed: group_key)."""
    cells: dict[str, list[float]] = {}
    for r in rows:
        cells.setdefault(str(r["group_key"]), []).append(float(r[metric]))
    return list(cells.values())


def iqm_summary(rows: Sequence[Mapping[str, Any]], metric: str, reps: int, level: float) -> dict[str, Any]:
    strata = _strata(rows, metric)
    est = stratified_bootstrap_iqm(strata, reps=reps, level=level)
    return {
        "iqm": est.point,
        "low": est.low,
        "high": est.high,
        "runs": est.n,
        "strata": len(strata),
        "mean": math.fsum(float(r[metric]) for r in rows) / len(rows),
    }


def resampled_runs(
    rows: Sequence[Mapping[str, Any]], field: str, metric: str, values: Sequence[str] | None = None
) -> int:
    """The runs a bootstrap over ``values`` of ``field`` (all values: None) resamples: those
    with a result. A comparison's paired difference resamples their common seeds too, at
    most half as many again: counted, so reps x this bounds the request's work."""
    sides = [
        sum(1 for r in rows if r.get(metric) is not None and value_label(r.get(field)) == v)
        for v in (values if values is not None else values_of(rows, field))
    ]
    return sum(sides) + (min(sides) if values is not None and sides else 0)


def values_of(rows: Sequence[Mapping[str, Any]], field: str) -> list[str]:
    return [value_label(v) for v in order_values(r.get(field) for r in rows)]


def iqm_by(rows: Sequence[Mapping[str, Any]], field: str, metric: str, reps: int, level: float) -> list[dict[str, Any]]:
    """IQM and its stratified bootstrap interval for each value of ``field`` that has results;
    strata are the cells (runs that differ only by seed)."""
    out = []
    for value in values_of(rows, field):
        side = _side(rows, field, value, metric)
        if side:
            out.append({"value": value, **iqm_summary(side, metric, reps, level)})
    return out


# Fields a pairing never matches on: the seed pairs runs by itself, and a metric or a run's id
# is no config.
_NOT_CONTEXT = ("seed",)


def _hashable(value: Any) -> Any:
    """A config value as a dict key: a nested group (data.sac) as its sorted JSON."""
    if isinstance(value, dict | list):
        return json.dumps(value, sort_keys=True)
    return value


def _roles(sides: Sequence[Sequence[Mapping[str, Any]]], field: str) -> tuple[list[str], list[str]]:
    """The config fields that pair cells (context) and those that change with ``field``.

    Context: a field with more than one value within a side (among its runs with a result):
    the grid around the comparison (quality, a horizon, a label), matched exactly. It travels
    with ``field`` instead (``differs_with``) when it has one value on each side and they
    differ (HiGoC-no-noise's goal_noise_prob against HiGoC's), or when one side leaves it unset
    (a flat algo's horizon): then that side's runs at a seed average over it."""
    context, differs = [], []
    for f in TABLE_FIELDS:
        if f == field or f in _NOT_CONTEXT:
            continue
        values = [{_hashable(r.get(f)) for r in side} for side in sides]
        if all(len(v) == 1 for v in values):
            if values[0] != values[1]:
                differs.append(f)
        elif any(v == {None} for v in values):
            differs.append(f)
        else:
            context.append(f)
    return context, differs


def compare(
    rows: Sequence[Mapping[str, Any]],
    field: str,
    a: str,
    b: str,
    metric: str,
    reps: int,
    level: float,
    pool: bool = False,
) -> dict[str, Any]:
    """a - b on ``metric`` between the runs whose ``field`` reads ``a`` and those reading ``b``,
    paired within cells: a run of a and one of b pair when they have the same seed and agree
    on every context field (`_roles`: every config field that varies within a side), so
    H = 3 against H = 1 compares HiGoC with HiGoC, never IRIS at H = 3 with HiGoC at H = 1.
    A seed's difference is the mean over the paired cells that have it. Pairs that span
    several labels or algos are refused unless ``pool``. Rows hold every config field
    (TABLE_FIELDS). ValueError naming 'a', 'b' or 'pool' when there is nothing to pair."""
    sides = {}
    for name, value in (("a", a), ("b", b)):
        side = _side(rows, field, value, metric)
        if not side:
            present = ", ".join(values_of(rows, field)) or "none"
            raise ValueError(f"{name}: no succeeded run has {field} = {value!r} (values in this sweep: {present})")
        sides[name] = side
    context, differs = _roles([sides["a"], sides["b"]], field)

    def cells(side: Sequence[Mapping[str, Any]]) -> dict[Key, list[Mapping[str, Any]]]:
        out: dict[Key, list[Mapping[str, Any]]] = {}
        for r in side:
            out.setdefault(tuple(_hashable(r.get(f)) for f in context), []).append(r)
        return out

    cells_a, cells_b = cells(sides["a"]), cells(sides["b"])
    at_seed: dict[int, list[float]] = {}  # seed -> one difference per paired cell
    paired: list[Key] = []
    for key in ordered_keys(k for k in cells_a if k in cells_b):
        sa, sb = _per_seed(cells_a[key], metric), _per_seed(cells_b[key], metric)
        common = sorted(set(sa) & set(sb))
        if common:
            paired.append(key)
        for s in common:
            at_seed.setdefault(s, []).append(sa[s] - sb[s])
    if not at_seed:
        held = "; ".join(
            f"{f}: {', '.join(values_of(sides['a'], f))} against {', '.join(values_of(sides['b'], f))}" for f in context
        )
        raise ValueError(
            f"b: no run of {field} = {a!r} has a partner at {field} = {b!r} with the same seed"
            + (f" and the same {', '.join(context)} ({held})" if context else "")
            + "; runs pair only within cells otherwise equal: narrow the sides with --where (the API's where)"
        )
    matched_a = [r for k in paired for r in cells_a[k]]
    matched_b = [r for k in paired for r in cells_b[k]]
    labels = [value_label(v) for v in order_values(r.get("label") for r in [*matched_a, *matched_b])]
    algos = [value_label(v) for v in order_values(r.get("algo") for r in [*matched_a, *matched_b])]
    spans = ("label" in context and len(labels) > 1) or ("algo" in context and len(algos) > 1)
    if spans and not pool:
        raise ValueError(
            f"pool: {field} = {a!r} against {b!r} pairs runs of several labels ({', '.join(labels)}; algos "
            f"{', '.join(algos)}); compare within one with --where label={labels[0]} (the API's "
            f"where=label={labels[0]}), or average the labels' differences with --pool (pool=true)"
        )
    diffs = {s: math.fsum(v) / len(v) for s, v in sorted(at_seed.items())}
    d = paired_seed_difference(diffs, dict.fromkeys(diffs, 0.0), reps=reps, level=level)
    return {
        "field": field,
        "metric": metric,
        "level": level,
        "reps": reps,
        "pool": pool,
        "a": {"value": a, **iqm_summary(matched_a, metric, reps, level)},
        "b": {"value": b, **iqm_summary(matched_b, metric, reps, level)},
        "difference": {
            "mean": d.mean,
            "low": d.low,
            "high": d.high,
            "seeds": d.seeds,
            "per_seed": [{"seed": s, "difference": x} for s, x in zip(diffs, d.per_seed, strict=True)],
            "prob_improvement": d.prob_improvement,
            "verdict": d.verdict,
            "min_seeds": MIN_SEEDS_TO_CALL,
            "cells": len(paired),
            "labels": labels,
            "differs_with": differs,
        },
    }


def export_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """One line per run; columns in order of first appearance (a curve only some runs logged
    is empty for the others); cells as `service.tables.csv_cell` writes them (None empty,
    floats exact, text that reads as a formula quoted)."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    return csv_text(columns, ([r.get(c) for c in columns] for r in rows))
