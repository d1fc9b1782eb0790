"""Dataset files: collection, atomic save, and loads that fail clearly on bad files."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from higoc.cli import data as commands_data
from higoc.data.datasets import (
    FORMAT_VERSION,
    Dataset,
    DatasetError,
    collect_dataset,
    collection_seed,
    load_dataset,
    save_dataset,
)
from higoc.envs.evaluation import episode_seed
from higoc.envs.tasks import make_task


@pytest.fixture(scope="module")
def small() -> Dataset:
    return collect_dataset("pointmaze-umaze", "medium", episodes=4, seed=3, reference_episodes=3)


def test_collect_records_episodes_and_reference_scores(small: Dataset) -> None:
    m = small.meta
    assert (m.task, m.quality, m.episodes, m.seed, m.format_version) == (
        "pointmaze-umaze",
        "medium",
        4,
        3,
        FORMAT_VERSION,
    )
    assert small.num_episodes == 4 and small.num_transitions == m.transitions
    assert m.expert_return > m.random_return == -300.0  # random never reaches the goal in 300 steps
    np.testing.assert_allclose(small.episode_returns().mean(), m.behaviour_return, rtol=1e-6)
    # each episode ends exactly once: goal reached (terminal) or time limit
    ends = small.episode_starts[1:] - 1
    assert np.all(small.terminals[ends] | small.timeouts[ends])
    np.testing.assert_array_equal(
        small.observations[1:][~np.isin(np.arange(1, small.num_transitions), small.episode_starts)],
        small.next_observations[:-1][~np.isin(np.arange(1, small.num_transitions), small.episode_starts)],
    )
    again = collect_dataset("pointmaze-umaze", "medium", episodes=4, seed=3, reference_episodes=3)
    np.testing.assert_array_equal(again.actions, small.actions)


def test_round_trip_is_atomic_and_exact(small: Dataset, tmp_path: Path) -> None:
    path = tmp_path / "d" / "umaze.npz"
    save_dataset(small, path)
    assert [p.name for p in path.parent.iterdir()] == ["umaze.npz"], "no temp file left behind"
    back = load_dataset(path)
    assert back.meta == small.meta
    for name in (
        "observations",
        "actions",
        "rewards",
        "next_observations",
        "terminals",
        "timeouts",
        "collisions",
        "episode_starts",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(small, name))
        assert getattr(back, name).dtype == getattr(small, name).dtype


def test_truncated_file_is_a_clear_error(small: Dataset, tmp_path: Path) -> None:
    path = tmp_path / "d.npz"
    save_dataset(small, path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"d\.npz: (not a readable|corrupt or truncated)"):
        load_dataset(path)
    with pytest.raises(DatasetError, match="no such file"):
        load_dataset(tmp_path / "missing.npz")


def test_foreign_npz_and_wrong_version_are_refused(small: Dataset, tmp_path: Path) -> None:
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.arange(3))
    with pytest.raises(DatasetError, match="not a higoc dataset"):
        load_dataset(foreign)
    path = tmp_path / "v.npz"
    save_dataset(small, path)
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(str(arrays["header"]))
    header["format_version"] = FORMAT_VERSION + 1
    arrays["header"] = np.array(json.dumps(header))
    np.savez(path, **arrays)
    with pytest.raises(DatasetError, match=f"format_version {FORMAT_VERSION + 1}"):
        load_dataset(path)


def test_inconsistent_arrays_name_the_problem(small: Dataset, tmp_path: Path) -> None:
    path = tmp_path / "bad.npz"
    save_dataset(small, path)
    with np.load(path) as npz:
        good = {k: npz[k] for k in npz.files}
    cases = {
        "rewards has dtype float64": {"rewards": good["rewards"].astype(np.float64)},
        "actions has 5 rows": {"actions": good["actions"][:5]},
        "episode_starts must rise": {"episode_starts": good["episode_starts"][::-1].copy()},
        "missing array 'collisions'": {"collisions": None},
    }
    for message, change in cases.items():
        arrays = dict(good)
        for k, v in change.items():
            if v is None:
                arrays.pop(k)
            else:
                arrays[k] = v
        np.savez(path, **arrays)
        with pytest.raises(DatasetError, match=message):
            load_dataset(path)
    assert zipfile.is_zipfile(path)


def test_collect_command_writes_a_loadable_file(tmp_path: Path) -> None:
    app = typer.Typer()
    commands_data.register(app)
    app.command("noop")(lambda: None)  # a second command, so typer keeps `collect` as a subcommand
    out = tmp_path / "c.npz"
    res = CliRunner().invoke(
        app,
        [
            "collect",
            "--task",
            "pointmaze-umaze",
            "--quality",
            "expert",
            "--episodes",
            "3",
            "--seed",
            "1",
            "--reference-episodes",
            "2",
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    assert f"wrote {out}" in res.output and "collision rate" in res.output
    ds = load_dataset(out)
    assert ds.meta.episodes == 3 and ds.meta.quality == "expert"
    bad = CliRunner().invoke(app, ["collect", "--task", "nowhere", "--out", str(out)])
    assert bad.exit_code != 0 and "unknown task" in bad.output


def test_collection_never_replays_evaluation_episodes(small: Dataset) -> None:
    evaluation = {episode_seed(s, i) for s in range(20) for i in range(1000)}
    collection = {collection_seed(s, i) for s in range(20) for i in range(1000)}
    assert not evaluation & collection
    assert max(collection) < 2**32
    task = make_task("pointmaze-umaze")
    try:
        np.testing.assert_array_equal(task.reset(collection_seed(3, 0)), small.observations[0])
    finally:
        task.close()
