"""Sweep expansion (pure): union grids, dotted axes, merging, base knobs dropped per algo,
and refusals that name the field; settings refuse unsafe values."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from higoc.config import CONFIG_FIELDS, ExperimentConfig
from service.errors import RequestInvalid
from service.settings import Settings
from service.sweeps import count_cells, expand, grid_entries

BASE = {"task": "roundabout", "preset": "smoke", "goal_period": 4}


def _errors(base: dict, grid: object, max_runs: int = 100) -> list[dict]:
    with pytest.raises(RequestInvalid) as info:
        expand(base, grid, max_runs)  # type: ignore[arg-type]
    return info.value.errors


def test_union_and_merge() -> None:
    cells = expand(
        BASE,
        [
            {"algo": "higoc", "horizon": [1, 3], "seed": [0, 1]},
            {"algo": "higoc", "horizon": 3, "seed": 1},
            {"algo": "cql", "seed": [0, 1]},
        ],
        100,
    )
    assert len(cells) == 6
    assert [c.grid_entry for c in cells] == [0, 0, 0, 0, 2, 2]
    assert len({c.config.config_hash() for c in cells}) == 6
    cql = [c.config for c in cells if c.config.algo == "cql"]
    # base goal_period dropped for CQL: its cells hash as if it had never been set
    assert all(c.goal_period is None for c in cql)
    assert cql[0].config_hash() == ExperimentConfig(task="roundabout", preset="smoke", algo="cql").config_hash()
    # seeds differ only by seed: same group key
    assert cells[0].config.group_key() == cells[1].config.group_key()


def test_dotted_axes_override_groups() -> None:
    cells = expand(BASE, {"policy.steps": [3, 4], "planner.population": 8}, 10)
    assert [c.config.policy.steps for c in cells if c.config.policy] == [3, 4]
    assert all(c.config.planner and c.config.planner.population == 8 for c in cells)
    err = _errors(BASE, {"policy.stepz": 3})
    assert err[0]["loc"][-2:] == ["policy", "stepz"] and "Extra inputs" in err[0]["msg"]
    err = _errors(BASE, {"planner.elites": 100})
    assert "elites must not exceed" in err[0]["msg"]


def test_cell_count_before_expansion() -> None:
    entries = grid_entries([{"seed": [0, 1, 2], "horizon": [1, 2]}, {"algo": "cql"}])
    assert count_cells(entries) == 7
    err = _errors(BASE, {"seed": list(range(101))}, max_runs=100)
    assert err[0]["cells"] == 101 and err[0]["max_runs"] == 100


def test_refusals_name_the_field() -> None:
    assert _errors(BASE, {"horizon": 0})[0]["loc"] == ["body", "grid", "horizon"]
    assert _errors({**BASE, "horizon": 0}, {})[0]["loc"] == ["body", "base", "horizon"]
    err = _errors(BASE, [{"algo": "iris", "goal_noise_prob": 0.1}])
    assert err[0]["loc"] == ["body", "grid", 0, "goal_noise_prob"] and "'iris'" in err[0]["msg"]
    assert _errors({"task": "roundabout", "label": "a\x00b"}, {})[0]["loc"] == ["body", "base", "label"]
    assert "finite" in _errors({**BASE, "beta": float("inf")}, {})[0]["msg"]
    assert "out of range" in _errors(BASE, {"seed": 2**60})[0]["msg"]
    assert _errors(BASE, [1])[0]["loc"] == ["body", "grid", 0]
    assert _errors(BASE, {"": 1})[0]["loc"] == ["body", "grid", ""]
    # objects where a single value belongs: refused, not a crash in the config's lookups
    for field in ("task", "algo", "preset", "quality"):
        err = _errors({**BASE, field: {"a": 1}}, {})
        assert err[0]["loc"] == ["body", "base", field] and "single value" in err[0]["msg"]
    assert _errors(BASE, {"algo": [{"x": 1}]})[0]["loc"] == ["body", "grid", "algo"]
    assert "Extra inputs" in _errors({**BASE, "bogus": {"a": 1}}, {})[0]["msg"]


def test_settings_refuse_unsafe_values(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIGOC_MAX_RUNS", "12")
    monkeypatch.setenv("HIGOC_API_TOKEN", "   ")
    s = Settings()
    assert s.max_runs == 12 and s.token is None  # a blank token is no token
    with pytest.raises(ValidationError, match="database_url"):
        Settings(database_url="mysql://x")
    with pytest.raises(ValidationError, match="max_runs"):
        Settings(max_runs=0)


_json = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-3, 2**54)
    | st.floats(allow_nan=True)
    | st.text(max_size=5)
    | st.sampled_from(["roundabout", "higoc", "cql", "iris", "smoke", "expert", "vae"]),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6,
)
_fields = st.sampled_from([*CONFIG_FIELDS, "policy.steps", "planner.elites", "bogus"])


@settings(max_examples=300, deadline=None, database=None, derandomize=True)
@given(
    base=st.dictionaries(_fields, _json, max_size=5),
    grid=st.dictionaries(_fields, _json, max_size=3)
    | st.lists(st.dictionaries(_fields, _json, max_size=3), max_size=3),
)
def test_any_json_is_a_config_or_a_named_refusal(base: dict, grid: object) -> None:
    """Odd JSON in any config field gives RequestInvalid with a location, never a crash."""
    try:
        cells = expand({"task": "roundabout", **base}, grid, 50)  # type: ignore[arg-type]
    except RequestInvalid as exc:
        assert exc.errors and all(e["loc"] and e["msg"] for e in exc.errors)
    else:
        assert all(isinstance(c.config, ExperimentConfig) for c in cells)
