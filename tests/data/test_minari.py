"""Minari datasets in and out (higoc.config.minari_root, higoc.data.minari_io, `higoc data export
--minari`), on datasets written here from gymnasium-robotics' real PointMaze and from our own
data stages: nothing is downloaded. Runs of the learners on them: tests/workers/test_minari_runs.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import h5py
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "workers"))  # minari_support, shared with the runs' tests

from minari_support import Episode, record_pointmaze  # noqa: E402

from higoc.config import TASKS, ExperimentConfig  # noqa: E402
from higoc.config.minari_root import MinariDatasetError, files_hash  # noqa: E402
from higoc.data.datasets import DatasetError, collect_dataset, load_dataset, save_dataset  # noqa: E402
from higoc.data.minari_io import MinariFilesChanged, export_minari, minari_dataset, read_export  # noqa: E402
from higoc.envs.mazes import MazeTask  # noqa: E402
from higoc.pipeline.stages import build_dataset  # noqa: E402


@pytest.fixture
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """This test's own local Minari root."""
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def _cfg(dataset_id: str, **data: object) -> ExperimentConfig:
    return ExperimentConfig(
        algo="cql", preset="smoke", data={"behaviour": "minari", "minari_dataset": dataset_id, **data}
    )


def test_a_pointmaze_dataset_reads_as_the_maze_task_lays_it_out(root: Path) -> None:
    """The task, the files' hash and the episodes come from the dataset; observations are the
    maze task's flat (observation ++ desired_goal), ends as D4RL's loaders read them, rewards
    the file's; PointMaze's own ref scores are not the task's reward, so the references are
    measured on the task and say why."""
    rec = record_pointmaze(
        "tests/pointmaze/umaze-v0",
        root,
        [Episode(300), Episode(25), Episode(20, end="cut")],  # to the goal; truncated; cut short
        ref_scores=(0.0, 250.0),
    )
    assert (
        rec.terminations[0][-1] and rec.truncations[1][-1] and not (rec.terminations[2][-1] or rec.truncations[2][-1])
    )
    cfg = _cfg("tests/pointmaze/umaze-v0", reference_episodes=2)
    assert cfg.data is not None
    assert cfg.task == "pointmaze-umaze" and cfg.data.episodes == 3  # from its env spec, all of its episodes
    assert cfg.data.minari_hash == files_hash(rec.path / "data", reuse=False)
    assert ExperimentConfig.model_validate(cfg.to_dict()) == cfg  # the stored config validates as it is

    ds = minari_dataset(cfg.task, cfg.quality, cfg.data)
    maze = MazeTask("pointmaze-umaze")
    lengths = [len(r) for r in rec.rewards]
    np.testing.assert_array_equal(np.diff(ds.episode_starts), lengths)
    for e, (s, t) in enumerate(zip(ds.episode_starts[:-1], ds.episode_starts[1:], strict=True)):
        o = rec.observations[e]
        flat = np.concatenate([o["observation"], o["desired_goal"]], axis=1).astype(np.float32)
        np.testing.assert_array_equal(ds.observations[s:t], flat[:-1])
        np.testing.assert_array_equal(ds.next_observations[s:t], flat[1:])
        # the maze task's own flattening of the env's observation dict, row by row
        np.testing.assert_array_equal(ds.observations[s], maze._flat({k: v[0] for k, v in o.items()}))
        np.testing.assert_array_equal(ds.actions[s:t], rec.actions[e])
        np.testing.assert_array_equal(ds.rewards[s:t], rec.rewards[e].astype(np.float32))
    ends = ds.episode_starts[1:] - 1
    assert ds.terminals[ends].tolist() == [True, False, False] and int(ds.terminals.sum()) == 1
    assert ds.timeouts[ends].tolist() == [False, True, True]  # a truncation; the end of a cut episode
    assert int(ds.timeouts.sum()) == 2

    m = ds.meta
    assert m.behaviour_source == "minari" and m.episodes == 3 and m.transitions == sum(lengths)
    assert m.behaviour_return == pytest.approx(np.mean([r.sum() for r in rec.rewards]))
    assert m.behaviour_success_rate == pytest.approx(1 / 3) and m.goal_reached_fraction == pytest.approx(1 / 3)
    assert m.source["minari_hash"] == cfg.data.minari_hash and m.source["env_id"] == "PointMaze_UMaze-v3"
    refs = m.references()
    assert refs["references_from"] == "measured" and refs["minari_dataset"] == "tests/pointmaze/umaze-v0"
    assert "PointMaze_UMaze-v3's own reward" in refs["expert"] and "measured on the task" in refs["random"]
    assert refs["behaviour_ns"] is None  # the file's return is of another reward than the scores'
    assert m.random_return == pytest.approx(-300.0) and -300.0 < m.expert_return < -50.0

    first = minari_dataset(cfg.task, cfg.quality, _cfg("tests/pointmaze/umaze-v0", episodes=2).data)
    assert first.num_episodes == 2 and np.array_equal(first.observations, ds.observations[: ds.episode_starts[2]])


def test_a_layout_the_task_flattens_otherwise_is_refused(root: Path) -> None:
    """The reader's flat rows are checked against the task's own flattening of the env's
    observation dict: rows it would lay out otherwise, or a dict it cannot flatten, are refused."""
    from higoc.config.minari_root import locate
    from higoc.data.minari_io import _check_layout, flat_observations

    rec = record_pointmaze("tests/pointmaze/umaze-v0", root, [Episode(5)])
    found = locate("tests/pointmaze/umaze-v0")
    obs = rec.observations[0]
    flat = flat_observations(obs, "here")
    _check_layout(found, "pointmaze-umaze", obs, flat[0])  # the maze task's layout: accepted
    swapped = np.concatenate([flat[0, 4:], flat[0, :4]])  # the goal first: same width, another layout
    with pytest.raises(MinariDatasetError, match="own flattening .* differs"):
        _check_layout(found, "pointmaze-umaze", obs, swapped)
    with pytest.raises(MinariDatasetError, match="own flattening .* differs"):
        _check_layout(found, "pointmaze-umaze", {"observation": obs["observation"]}, flat[0])


def test_missing_unknown_and_mismatched_datasets_are_refused_and_nothing_is_written(root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError) as missing:
        _cfg("D4RL/antmaze/umaze-v1")
    text = str(missing.value)
    assert "D4RL/antmaze/umaze-v1" in text and str(root) in text and "`minari download D4RL/antmaze/umaze-v1`" in text
    assert not root.exists()  # the root searched is not even created

    for bad in ("../etc/passwd-v0", "t/x-v0", "umaze"):
        with pytest.raises(ValueError, match="data.minari_dataset"):
            _cfg(bad)

    record_pointmaze("tests/pointmaze/open-v0", root, [Episode(5)], env_id="PointMaze_Open-v3")
    with pytest.raises(ValueError) as unknown:
        _cfg("tests/pointmaze/open-v0")
    text = str(unknown.value)
    assert "'PointMaze_Open-v3'" in text and "no task for" in text
    assert f"known tasks: {', '.join(sorted(TASKS))}" in text and "pointmaze-umaze, roundabout" in text

    record_pointmaze("tests/pointmaze/umaze-v0", root, [Episode(10), Episode(10)])
    with pytest.raises(ValueError, match="task 'pointmaze-umaze'.*config's task is 'pointmaze-large'"):
        ExperimentConfig(
            task="pointmaze-large",
            algo="cql",
            preset="smoke",
            data={"behaviour": "minari", "minari_dataset": "tests/pointmaze/umaze-v0"},
        )
    with pytest.raises(ValueError, match="data.episodes: 5, but .* holds 2 episodes"):
        _cfg("tests/pointmaze/umaze-v0", episodes=5)
    # a config that pins the files' hash is not read from disk (a stored one validates anywhere),
    # and must then say how many episodes it reads (else the preset's number would)
    pinned = {"behaviour": "minari", "minari_dataset": "D4RL/antmaze/umaze-v1", "minari_hash": "0" * 32}
    cfg = ExperimentConfig(task="pointmaze-umaze", preset="smoke", data={**pinned, "episodes": 7})
    assert cfg.data is not None and cfg.data.episodes == 7 and not root.joinpath("D4RL").exists()
    with pytest.raises(ValueError, match="data.episodes: a config that pins data.minari_hash"):
        ExperimentConfig(task="pointmaze-umaze", preset="smoke", data=pinned)
    with pytest.raises(ValueError, match="means nothing unless data.behaviour is 'minari'"):
        ExperimentConfig(task="pointmaze-umaze", preset="smoke", data={"minari_dataset": "tests/pointmaze/umaze-v0"})
    # the CLI says the same and writes nothing
    cfg_file = tmp_path / "c.json"
    cfg_file.write_text(
        json.dumps({"preset": "smoke", "data": {"behaviour": "minari", "minari_dataset": "no/such-v3"}})
    )
    proc = subprocess.run(
        [sys.executable, "-m", "workers.cli", "run", str(cfg_file), "--workdir", str(tmp_path / "wd")],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "`minari download no/such-v3`" in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "wd").exists()


def test_changed_files_get_a_new_key_and_a_stale_config_is_refused(root: Path, tmp_path: Path) -> None:
    rec = record_pointmaze("tests/pointmaze/umaze-v0", root, [Episode(15), Episode(15)])
    old = _cfg("tests/pointmaze/umaze-v0", reference_episodes=1)
    assert old.data is not None
    built = tmp_path / "artifacts" / "dataset" / f"{old.dataset_key()}.npz"
    build_dataset(old, built)
    kept = built.read_bytes()

    with h5py.File(rec.path / "data" / "main_data.hdf5", "r+") as f:  # one reward of the file changes
        f["episode_0"]["rewards"][3] = 7.0
    new = _cfg("tests/pointmaze/umaze-v0", reference_episodes=1)
    assert new.data is not None and new.data.minari_hash != old.data.minari_hash
    assert new.dataset_key() != old.dataset_key()  # a changed file rebuilds
    assert load_dataset(built).rewards[3] == 0.0

    stale = tmp_path / "artifacts" / "dataset" / "stale.npz"
    with pytest.raises(MinariFilesChanged) as changed:
        build_dataset(old, stale)  # a run configured before the change (its stored config holds the old hash)
    text = str(changed.value)
    assert old.data.minari_hash in text and new.data.minari_hash in text and "tests/pointmaze/umaze-v0" in text
    assert not stale.exists() and built.read_bytes() == kept  # nothing written, nothing stored changed
    rebuilt = tmp_path / "artifacts" / "dataset" / f"{new.dataset_key()}.npz"
    build_dataset(new, rebuilt)
    assert load_dataset(rebuilt).rewards[3] == 7.0


def _sac_data(tmp_path: Path) -> Path:
    """A medium-replay dataset of a tiny SAC run (the replay buffer: episodes the way SAC met them)."""
    sac = {"env_steps": 120, "warmup_steps": 60, "hidden_dim": 16, "batch_size": 16}
    cfg = ExperimentConfig(
        task="roundabout",
        algo="bc",
        preset="smoke",
        quality="medium-replay",
        data={
            "behaviour": "sac",
            "reference_episodes": 1,
            "sac": {**sac, "checkpoint_every": 60, "checkpoint_episodes": 1},
        },
    )
    path = tmp_path / "runs" / f"dataset-{cfg.dataset_key()}.npz"
    build_dataset(cfg, path, behaviour_dir=tmp_path / "behaviour")
    return path


def test_our_sac_scripted_and_undirected_data_round_trip_through_minari(root: Path, tmp_path: Path) -> None:
    """ours -> Minari (`higoc data export --minari`) -> ours: the same arrays and header; minari's
    own reader sees flat observations and NS / 100 in get_normalized_score; data.behaviour minari
    trains on it with the same references."""
    import minari

    scripted = tmp_path / "scripted.npz"
    save_dataset(collect_dataset("pointmaze-umaze", "medium", 2, 0, 1, behaviour="scripted"), scripted)
    undirected = tmp_path / "diverse.npz"
    save_dataset(
        collect_dataset("pointmaze-umaze", "expert", 2, 0, 1, behaviour="diverse", episode_steps=60), undirected
    )
    sources = {"sac": _sac_data(tmp_path), "scripted": scripted, "diverse": undirected}
    for name, path in sources.items():
        ds = load_dataset(path)
        dataset_id = f"tests/ours/{name}-v0"
        proc = subprocess.run(
            [sys.executable, "-m", "workers.cli", "data", "export", str(path), "--minari", dataset_id],
            env={**os.environ, "PYTHONPATH": str(REPO)},
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        key = path.name.removeprefix("dataset-").removesuffix(".npz") if name == "sac" else None
        assert f"stage key {key or 'not known'}" in proc.stdout

        back = read_export(dataset_id, None)
        for f in fields(ds):
            if f.name != "meta":
                a, b = getattr(ds, f.name), getattr(back, f.name)
                assert a.dtype == b.dtype and np.array_equal(a, b), (name, f.name)
        assert back.meta == ds.meta

        meta = json.loads((root / dataset_id / "data" / "metadata.json").read_text())
        assert meta["higoc"]["task"] == ds.meta.task and meta["higoc"]["stage_key"] == key
        assert meta["higoc"]["meta"]["behaviour_source"] == ds.meta.behaviour_source
        assert "task_version" in meta["higoc"] and meta["higoc"]["references"] == ds.meta.references()
        md = minari.load_dataset(dataset_id)
        assert md.total_episodes == ds.num_episodes and md.observation_space.shape == (ds.observations.shape[1],)
        ns = minari.get_normalized_score(md, np.array([ds.meta.expert_return, ds.meta.random_return]))
        np.testing.assert_allclose(ns, [1.0, 0.0])

        again = subprocess.run(
            [sys.executable, "-m", "workers.cli", "data", "export", str(path), "--minari", dataset_id],
            env={**os.environ, "PYTHONPATH": str(REPO)},
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert again.returncode == 2 and "never overwritten" in again.stderr

    # read back as a data source: the arrays, and NS against the dataset's own ref scores
    cfg = ExperimentConfig(
        algo="cql", preset="smoke", data={"behaviour": "minari", "minari_dataset": "tests/ours/diverse-v0"}
    )
    assert cfg.task == "pointmaze-umaze" and cfg.data is not None
    ds, src = load_dataset(undirected), minari_dataset(cfg.task, cfg.quality, cfg.data)
    np.testing.assert_array_equal(src.observations, ds.observations)
    np.testing.assert_array_equal(src.timeouts, ds.timeouts)
    refs = src.meta.references()
    assert (refs["random_return"], refs["expert_return"]) == (ds.meta.random_return, ds.meta.expert_return)
    assert (
        refs["references_from"] == "dataset"
        and "ref_max_score of Minari dataset tests/ours/diverse-v0" in refs["expert"]
    )
    assert refs["behaviour_ns"] == pytest.approx(ds.meta.references()["behaviour_ns"])

    broken = load_dataset(scripted)
    broken.next_observations[2] += 1.0
    with pytest.raises(DatasetError, match="not the following row"):
        export_minari(broken, "tests/ours/broken-v0", None, None)
    assert not (root / "tests" / "ours" / "broken-v0").exists()
    with pytest.raises(MinariDatasetError, match="not a Minari dataset id"):
        export_minari(ds, "broken", None, None)


D4RL_ANTMAZE = {
    "D4RL/antmaze/umaze-v1": "antmaze-umaze",
    "D4RL/antmaze/umaze-diverse-v1": "antmaze-umaze",
    "D4RL/antmaze/medium-play-v1": "antmaze-medium",
    "D4RL/antmaze/medium-diverse-v1": "antmaze-medium",
    "D4RL/antmaze/large-play-v1": "antmaze-large",
    "D4RL/antmaze/large-diverse-v1": "antmaze-large",
}


def test_the_d4rl_sweep_is_table_iii_on_the_six_datasets_the_readme_downloads(root: Path) -> None:
    """examples/sweeps/table3-d4rl.json: BC, CQL, IQL, IRIS and HiGoC x the six antmaze datasets
    x 5 seeds, each dataset on its maze's task; the README downloads exactly those six. Without
    the files here, its configs are refused naming the download command."""
    sweep = json.loads((REPO / "examples" / "sweeps" / "table3-d4rl.json").read_text())
    cells = {}
    for entry in sweep["grid"]:
        assert entry["data.behaviour"] == "minari" and entry["seed"] == [0, 1, 2, 3, 4]
        assert D4RL_ANTMAZE[entry["data.minari_dataset"]] == entry["task"]
        cells[(entry["data.minari_dataset"], entry["label"])] = entry["algo"]
    assert len(cells) == len(sweep["grid"]) == 30
    assert {label for _, label in cells} == {"BC", "CQL", "IQL", "IRIS", "HiGoC"}
    assert {d for d, _ in cells} == set(D4RL_ANTMAZE)
    readme = (REPO / "README.md").read_text()
    assert [f"minari download {d}" for d in D4RL_ANTMAZE] == [
        line for line in readme.splitlines() if line.startswith("minari download ")
    ]
    entry = sweep["grid"][0]
    with pytest.raises(ValueError, match=f"`minari download {entry['data.minari_dataset']}`"):
        ExperimentConfig(
            **sweep["base"],
            algo=entry["algo"],
            task=entry["task"],
            data={"behaviour": "minari", "minari_dataset": entry["data.minari_dataset"]},
        )
