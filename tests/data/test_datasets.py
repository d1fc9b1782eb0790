"""Dataset files: collection, atomic save, and loads that fail clearly on bad files."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from higoc.cli import data as commands_data
from higoc.config import DataSettings
from higoc.data.datasets import (
    FORMAT_VERSION,
    Dataset,
    DatasetError,
    collect_dataset,
    collection_seed,
    load_dataset,
    save_dataset,
)
from higoc.data.sampler import GoalSampler
from higoc.envs.evaluation import episode_seed
from higoc.envs.tasks import make_task


@pytest.fixture(scope="module")
def small() -> Dataset:
    return collect_dataset("pointmaze-umaze", "medium", episodes=4, seed=3, reference_episodes=3, behaviour="scripted")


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
    again = collect_dataset("pointmaze-umaze", "medium", episodes=4, seed=3, reference_episodes=3, behaviour="scripted")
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


def _digest(ds: Dataset) -> str:
    h = hashlib.sha256()
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "collisions"):
        h.update(np.ascontiguousarray(getattr(ds, name)).tobytes())
    h.update(ds.episode_starts.tobytes())
    return h.hexdigest()


def test_scripted_is_the_config_default_and_records_its_coverage(small: Dataset) -> None:
    # the default lives in the config alone: collect_dataset is told the behaviour every time
    assert DataSettings.model_fields["behaviour"].default == "scripted"
    assert small.meta.behaviour_source == "scripted"
    # start to goal: every episode starts at the task's start and reaches its goal
    assert small.meta.start_near_start_fraction == 1.0
    assert small.meta.goal_reached_fraction == small.meta.behaviour_success_rate == 1.0


@pytest.fixture(scope="module")
def diverse() -> Dataset:
    return collect_dataset(
        "pointmaze-umaze", "expert", episodes=4, seed=3, reference_episodes=3, behaviour="diverse", episode_steps=400
    )


def test_undirected_data_is_long_never_terminates_and_keeps_the_task_references(
    diverse: Dataset, small: Dataset
) -> None:
    m = diverse.meta
    assert (m.behaviour_source, m.episodes, m.transitions) == ("diverse", 4, 1600)
    assert m.behaviour.startswith("diverse:")
    np.testing.assert_array_equal(np.diff(diverse.episode_starts), [400] * 4)
    assert not diverse.terminals.any()
    np.testing.assert_array_equal(np.nonzero(diverse.timeouts)[0], diverse.episode_starts[1:] - 1)
    # the task's observation (its goal in the last two dims, fixed per episode) and reward
    for e in range(4):
        rows = slice(diverse.episode_starts[e], diverse.episode_starts[e + 1])
        assert np.unique(diverse.observations[rows, 4:6], axis=0).shape == (1, 2)
    reached_goal = np.hypot(*(diverse.next_observations[:, 0:2] - diverse.next_observations[:, 4:6]).T) <= 0.45
    np.testing.assert_array_equal(diverse.rewards == 0.0, reached_goal)
    per_episode = np.logical_or.reduceat(reached_goal, diverse.episode_starts[:-1])
    assert m.goal_reached_fraction == m.behaviour_success_rate == float(per_episode.mean())
    assert m.start_near_start_fraction == 0.0
    # NS references are the task's: the random policy and the scripted start-to-goal expert
    assert (m.random_return, m.expert_return) == (small.meta.random_return, small.meta.expert_return)
    again = collect_dataset(
        "pointmaze-umaze", "expert", episodes=4, seed=3, reference_episodes=3, behaviour="diverse", episode_steps=400
    )
    assert _digest(again) == _digest(diverse) and again.meta == diverse.meta
    other = collect_dataset(
        "pointmaze-umaze", "expert", episodes=4, seed=4, reference_episodes=3, behaviour="diverse", episode_steps=400
    )
    assert _digest(other) != _digest(diverse)


def test_undirected_data_feeds_the_relabelling_and_flat_samplers(diverse: Dataset, tmp_path: Path) -> None:
    save_dataset(diverse, tmp_path / "d.npz")
    back = load_dataset(tmp_path / "d.npz")
    assert back.meta == diverse.meta and _digest(back) == _digest(diverse)
    sampler = GoalSampler(
        back,
        (1.0, 1.0, 0.0, 0.0, 0.0, 0.0),
        goal_period=10,
        beta=1.0,
        goal_noise_prob=0.0,
        future_goal_prob=0.2,
        crash_penalty=0.0,
    )
    batch = sampler.sample(4096, np.random.default_rng(0))
    # goals from the same 400-step trajectory, at or after s_{t+1}; done only where the segment ends
    episode = np.searchsorted(back.episode_starts, batch.indices, side="right")
    np.testing.assert_array_equal(episode, np.searchsorted(back.episode_starts, batch.goal_indices, side="right"))
    assert np.all(batch.goal_indices >= batch.indices)
    np.testing.assert_array_equal(batch.dones, (batch.steps_left == 1).astype(np.float32))
    flat = sampler.sample_transitions(4096, np.random.default_rng(1))
    assert not flat.dones.any() and set(np.unique(flat.rewards)) <= {-1.0, 0.0}


def test_old_files_without_the_new_fields_still_load(small: Dataset, tmp_path: Path) -> None:
    path = tmp_path / "old.npz"
    meta = small.meta.to_dict()
    for name in ("behaviour_source", "goal_reached_fraction", "start_near_start_fraction"):
        del meta[name]
    header = {"format": "higoc-dataset", "format_version": FORMAT_VERSION, "meta": meta}
    arrays = {name: getattr(small, name) for name in ("observations", "actions", "rewards", "next_observations")}
    arrays |= {name: getattr(small, name) for name in ("terminals", "timeouts", "collisions", "episode_starts")}
    np.savez(path, header=np.array(json.dumps(header)), **arrays)
    old = load_dataset(path)
    assert old.meta.behaviour_source == "scripted" and old.meta.goal_reached_fraction is None
    assert _digest(old) == _digest(small)


def test_collect_command_records_undirected_data(tmp_path: Path) -> None:
    app = typer.Typer()
    commands_data.register(app)
    app.command("noop")(lambda: None)
    out = tmp_path / "p.npz"
    args = ["collect", "--task", "pointmaze-medium", "--behaviour", "play", "--episodes", "2", "--episode-steps"]
    res = CliRunner().invoke(app, [*args, "300", "--reference-episodes", "1", "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "start within one cell of its start" in res.output
    ds = load_dataset(out)
    assert ds.meta.behaviour_source == "play" and ds.num_transitions == 600
    for behaviour, task in (("sac", "roundabout"), ("diverse", "roundabout"), ("sac", "pointmaze-umaze")):
        bad = CliRunner().invoke(app, ["collect", "--task", task, "--behaviour", behaviour, "--out", str(out)])
        assert bad.exit_code != 0 and "--behaviour" in bad.output
    with pytest.raises(ValueError, match="behaviour"):
        collect_dataset("roundabout", "expert", 1, 0, 1, behaviour="sac")
