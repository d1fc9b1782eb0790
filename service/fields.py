"""The config fields a sweep's runs are grouped by, read and ordered the one way the tables
(service.tables), the curves and comparisons (service.analysis) and the rows they read
(service.records) all use.

A field is a top-level config field or a group field named with a dot (``policy.steps``).
Pure: no database, no statistics.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from higoc.config import GROUPS, ExperimentConfig

Key = tuple[Any, ...]  # one value per grouping field, in the fields' order


def _config_fields() -> tuple[str, ...]:
    top = tuple(n for n in ExperimentConfig.model_fields if n not in GROUPS)
    return top + tuple(f"{g}.{f}" for g, model in GROUPS.items() for f in model.model_fields)


# every field a table (or a curve plot, or a comparison) can group by
TABLE_FIELDS: tuple[str, ...] = _config_fields()


def config_value(config: Mapping[str, Any], field: str) -> Any:
    """``field`` of a stored (resolved) config; dotted names reach into a group. None when
    the run's config has no such value (a group its algo does not use)."""
    node: Any = config
    for part in field.split("."):
        if not isinstance(node, Mapping):
            return None
        node = node.get(part)
    return node


def order_values(values: Iterable[Any]) -> list[Any]:
    """The distinct values: numbers numerically, strings in order of first appearance (the
    sweep's own order), None last."""
    seen: list[Any] = []
    for v in values:
        if v not in seen:
            seen.append(v)
    nums = sorted(v for v in seen if isinstance(v, int | float) and not isinstance(v, bool))
    others = [v for v in seen if v is not None and v not in nums]
    return nums + others + ([None] if None in seen else [])


def ordered_keys(keys: Iterable[Key]) -> list[Key]:
    """The distinct keys, ordered field by field as `order_values` orders each field's values."""
    unique = list(dict.fromkeys(keys))
    if not unique:
        return []
    orders = [order_values(k[i] for k in unique) for i in range(len(unique[0]))]
    return sorted(unique, key=lambda k: tuple(orders[i].index(v) for i, v in enumerate(k)))


NONE_TEXT = "-"  # a missing value (the horizon of CQL) in a filter, a query and on the page


@dataclass(frozen=True)
class Where:
    """One ``field=value`` filter: ``value`` is the text parsed as YAML, the way a config file
    or ``higoc run --set`` reads it (3 -> int, 0.2 -> float, true -> bool, cvae -> str; '-'
    for None), so it equals the value the stored config holds."""

    field: str
    text: str
    value: Any

    def matches(self, row: Mapping[str, Any]) -> bool:
        stored = row.get(self.field)
        if isinstance(stored, bool) or isinstance(self.value, bool):
            return stored is self.value
        return bool(stored == self.value) or (stored is not None and str(stored) == self.text)

    def __str__(self) -> str:
        return f"{self.field}={self.text}"


def parse_where(items: Iterable[str]) -> list[Where]:
    """``field=value`` strings as filters; ValueError naming the bad one (no '=', an unknown
    field, a value YAML cannot read)."""
    import yaml

    out = []
    for item in items:
        field, sep, text = item.partition("=")
        field, text = field.strip(), text.strip()
        if not sep or not field:
            raise ValueError(f"{item!r}: expected field=value (label=HiGoC, policy.steps=2000, horizon=-)")
        if field not in TABLE_FIELDS:
            raise ValueError(
                f"{item!r}: unknown field {field!r}; a config field or a group's field as policy.steps, data.behaviour"
            )
        if text == NONE_TEXT:
            value: Any = None
        else:
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError:
                raise ValueError(f"{item!r}: the value does not parse") from None
        out.append(Where(field, text, value))
    return out


def filter_rows(rows: Iterable[Mapping[str, Any]], where: Iterable[Where]) -> list[Any]:
    """The rows every filter matches (each row holds the filters' fields)."""
    conds = list(where)
    return [r for r in rows if all(w.matches(r) for w in conds)]
