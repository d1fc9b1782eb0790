"""The goal-reaching ant's SAC run (issue 36, item 1): a cached stage of its own key, shared by every
antmaze dataset of one ant; trained by `higoc behaviour train` resumably: SIGTERM'd or killed
with kill -9 and started again, it writes the run an uninterrupted one writes, tensor for tensor
(fp32, one thread), its wall times aside; and the rule that picks the checkpoint the data uses."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from higoc.algos.sac import select_goal_reacher
from higoc.artifacts import store_artifact_path
from higoc.config import ANT_GOAL_TASK, ANT_RUN_SEED, SAC_PRESETS, ExperimentConfig
from higoc.pipeline.behaviour import behaviour_path, load_or_train_run, resume_path

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "behaviour" / "ant-goal-sac.json"

ENV_STEPS = 900
_SAC = {
    "env_steps": ENV_STEPS,
    "warmup_steps": 100,
    "hidden_dim": 16,
    "batch_size": 32,
    "checkpoint_every": 300,
    "checkpoint_episodes": 1,
}
_VALUES: dict[str, Any] = {"task": "antmaze-umaze", "preset": "smoke", "data": {"behaviour": "diverse", "sac": _SAC}}


def _cfg(**data: Any) -> ExperimentConfig:
    return ExperimentConfig.model_validate({**_VALUES, "data": {**_VALUES["data"], **data}})


# -- the stage key ---------------------------------------------------------------------------


def test_one_ant_run_serves_every_maze_behaviour_data_seed_and_algo() -> None:
    key = _cfg().behaviour_key()
    assert key is not None and _cfg().behaviour_run() == (ANT_GOAL_TASK, ANT_RUN_SEED)
    for task in ("antmaze-umaze", "antmaze-medium", "antmaze-large"):
        for behaviour in ("diverse", "play", "directed"):
            for seed in (0, 7):
                for algo in ("higoc", "cql", "bc"):
                    cfg = ExperimentConfig.model_validate(
                        {
                            **_VALUES,
                            "task": task,
                            "algo": algo,
                            "data": {"behaviour": behaviour, "seed": seed, "sac": _SAC},
                        }
                    )
                    assert cfg.behaviour_key() == key, (task, behaviour, seed, algo)
    # the datasets differ by maze, behaviour and data seed, and each hashes the run's key
    datasets = {
        ExperimentConfig.model_validate(
            {**_VALUES, "task": t, "data": {"behaviour": b, "seed": s, "sac": _SAC}}
        ).dataset_key()
        for t in ("antmaze-umaze", "antmaze-large")
        for b in ("diverse", "play")
        for s in (0, 1)
    }
    assert len(datasets) == 8


def test_the_run_key_moves_with_the_runs_settings_and_not_with_the_rules() -> None:
    base = _cfg()
    for name, value in [
        ("env_steps", 1200),
        ("hidden_dim", 32),
        ("warmup_steps", 50),
        ("checkpoint_episodes", 2),
        ("crash_penalty", 50.0),
    ]:
        moved = _cfg(sac={**_SAC, name: value})
        assert moved.behaviour_key() != base.behaviour_key(), name
        assert moved.dataset_key() != base.dataset_key(), name
    # no penalty is the task's reward alone, the run every key before the field named
    assert _cfg(sac={**_SAC, "crash_penalty": 0.0}).behaviour_key() == base.behaviour_key()
    # the ant's task: the default is every earlier run's; the chained walk is another run
    assert _cfg(sac={**_SAC, "ant_task": "ant-goal"}).behaviour_key() == base.behaviour_key()
    chained = _cfg(sac={**_SAC, "ant_task": "ant-goal-chain"})
    assert chained.behaviour_run() == ("ant-goal-chain", ANT_RUN_SEED)
    assert chained.behaviour_key() != base.behaviour_key() and chained.dataset_key() != base.dataset_key()
    with pytest.raises(ValueError, match="data.sac.ant_task"):
        ExperimentConfig(
            task="roundabout", preset="smoke", data={"behaviour": "sac", "sac": {**_SAC, "ant_task": "ant-goal-chain"}}
        )
    ruled = _cfg(sac={**_SAC, "expert_window": 5})  # picks another checkpoint of the same run
    assert ruled.behaviour_key() == base.behaviour_key() and ruled.dataset_key() != base.dataset_key()
    # not the key of a SAC run of the maze task itself, nor of any driving run of these settings
    driving = ExperimentConfig(task="roundabout", preset="smoke", data={"behaviour": "sac", "sac": _SAC})
    assert driving.behaviour_key() != base.behaviour_key()


def test_the_example_config_is_the_standard_presets_ant() -> None:
    """`higoc behaviour train examples/behaviour/ant-goal-sac.json` trains the run every standard
    antmaze config's dataset stage reads (the file spells the settings out: a later preset change
    cannot orphan it)."""
    example = ExperimentConfig.model_validate(json.loads(EXAMPLE.read_text()))
    assert example.behaviour_run() == (ANT_GOAL_TASK, ANT_RUN_SEED)
    sac = example.data.sac if example.data else None
    assert sac is not None and (sac.env_steps, sac.hidden_dim, sac.checkpoint_episodes) == (1_000_000, 256, 100)
    for task in ("antmaze-umaze", "antmaze-medium", "antmaze-large"):
        for behaviour in ("diverse", "play", "directed"):
            cfg = ExperimentConfig(task=task, data={"behaviour": behaviour})
            assert cfg.behaviour_key() == example.behaviour_key()
    assert "standard" in SAC_PRESETS  # the driving runs keep their own budget


def test_antmaze_data_refuses_what_it_cannot_be() -> None:
    with pytest.raises(ValueError, match="data.behaviour: 'scripted' is not a behaviour of antmaze tasks"):
        ExperimentConfig(task="antmaze-umaze", data={"behaviour": "scripted"})
    with pytest.raises(ValueError, match="data.behaviour: 'sac' is not a behaviour of antmaze tasks"):
        ExperimentConfig(task="antmaze-umaze", data={"behaviour": "sac"})
    with pytest.raises(ValueError, match="quality: antmaze data is D4RL's one kind"):
        ExperimentConfig(task="antmaze-umaze", quality="medium")
    with pytest.raises(ValueError, match="data.behaviour: 'directed' is not a behaviour of maze tasks"):
        ExperimentConfig(task="pointmaze-umaze", data={"behaviour": "directed"})
    with pytest.raises(ValueError, match="data.sac: means nothing unless"):
        ExperimentConfig(task="pointmaze-umaze", data={"behaviour": "diverse", "sac": _SAC})
    # the preset's default behaviour on antmaze is D4RL's diverse, and its ant comes with it
    cfg = ExperimentConfig(task="antmaze-large")
    assert cfg.data is not None and cfg.data.behaviour == "diverse" and cfg.data.sac is not None


# -- the checkpoint the data uses ------------------------------------------------------------


def test_the_goal_reacher_is_the_best_success_of_the_last_checkpoints() -> None:
    successes = [0.0, 0.5, 0.95, 0.9, 0.9, 0.8]
    flips = [0.0, 0.1, 0.02, 0.0, 0.0, 0.0]
    returns = [0.0, 10.0, 50.0, 40.0, 45.0, 60.0]
    assert select_goal_reacher(successes, flips, returns, window=3) == 4  # 0.95 is older than the window
    assert select_goal_reacher(successes, flips, returns, window=5) == 2
    assert select_goal_reacher([0.9, 0.9], [0.1, 0.0], [1.0, 0.0], window=3) == 1  # never the untrained one
    assert select_goal_reacher([0.0], [0.0], [0.0], window=3) == 0
    assert select_goal_reacher([0.0, 0.9, 0.9], [0.0, 0.0, 0.0], [0.0, 5.0, 5.0], window=3) == 2  # the latest
    with pytest.raises(ValueError, match="one value per checkpoint"):
        select_goal_reacher([0.1], [0.0, 0.0], [0.0], window=3)


def test_the_bar_is_90_percent_within_2_m_and_no_flip() -> None:
    """goal_reacher: the checkpoint the data uses and whether it meets issue 36's bar."""
    from types import SimpleNamespace

    from higoc.algos.sac import CurvePoint
    from higoc.pipeline.behaviour import goal_reacher

    def run(*points: tuple[float, float]) -> Any:
        curve = [CurvePoint(1000 * i, 0.0, flip, success, 0.0) for i, (success, flip) in enumerate(points)]
        return SimpleNamespace(curve=curve)

    assert goal_reacher(run((0.0, 0.0), (0.9, 0.0), (0.95, 0.01)), 3) == (2, False)  # best success, one flip
    assert goal_reacher(run((0.0, 0.0), (0.9, 0.0), (0.89, 0.0)), 3) == (1, True)
    assert goal_reacher(run((0.0, 0.0), (0.89, 0.0), (0.5, 0.0)), 3) == (1, False)
    assert goal_reacher(run((0.0, 0.0)), 3) == (0, False)  # the untrained actor, all there is


# -- resumable, through `higoc behaviour train` ----------------------------------------------


def _same(a: Any, b: Any, where: str = "run") -> None:
    """Equal to the bit, wall times aside."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            if k != "wall_s":
                _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), where
    else:
        assert a == b, where


def _train(cfg_file: Path, root: Path, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "MUJOCO_GL": "egl"}
    args = [sys.executable, "-m", "workers.cli", "behaviour", "train", str(cfg_file), "--artifacts", str(root)]
    return subprocess.Popen([*args, *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the uninterrupted run's dataset goes (its run beside it, in the behaviour folder),
    trained in this process through the dataset stage's own loader."""
    cfg = _cfg()
    dataset = tmp_path_factory.mktemp("reference") / "dataset" / "x.npz"
    path = behaviour_path(cfg, dataset)
    run = load_or_train_run(cfg, path)
    assert run.task == ANT_GOAL_TASK and len(run.curve) == ENV_STEPS // 300 + 1
    assert not resume_path(path).exists()
    return dataset


@pytest.fixture(scope="module")
def reference(trained: Path) -> dict[str, Any]:
    """The uninterrupted run."""
    return dict(torch.load(behaviour_path(_cfg(), trained), weights_only=True))


def test_the_dataset_stage_records_with_the_trained_ant_and_trains_nothing(trained: Path) -> None:
    from higoc import pipeline
    from higoc.data.datasets import load_dataset

    cfg = _cfg(episodes=1)
    run = behaviour_path(cfg, trained)
    before = run.stat().st_mtime_ns
    pipeline.build_dataset(cfg, trained)
    assert run.stat().st_mtime_ns == before  # read, not trained again
    ds = load_dataset(trained)
    m = ds.meta
    assert (m.task, m.behaviour_source, ds.num_transitions) == ("antmaze-umaze", "diverse", 1000)
    assert m.source["ant_run_key"] == cfg.behaviour_key() and m.source["ant_task"] == ANT_GOAL_TASK
    assert m.source["ant_env_steps"] in (300, 600, 900)  # a trained checkpoint, never the untrained actor
    assert m.source["ant_meets_bar"] is False  # 900 env steps teach no ant to walk
    assert m.start_near_start_fraction == 0.0 and 0 < m.source["free_area_share"] <= 1


def _run_path(root: Path) -> Path:
    cfg = _cfg()
    return behaviour_path(cfg, store_artifact_path(root, "dataset", cfg.dataset_key()))


def test_sigterm_stops_the_cli_and_the_same_command_resumes_to_the_uninterrupted_run(
    tmp_path: Path, reference: dict[str, Any]
) -> None:
    cfg_file = tmp_path / "ant.json"
    cfg_file.write_text(json.dumps(_VALUES))
    root = tmp_path / "artifacts"
    path = _run_path(root)
    child = _train(cfg_file, root, "--progress")
    assert child.stderr is not None
    # SIGTERM once the run is well under way (past its warm-up: the learner's state matters), as
    # its progress bar (tqdm, on stderr) says
    seen, deadline = "", time.monotonic() + 300
    while child.poll() is None and time.monotonic() < deadline:
        seen += os.read(child.stderr.fileno(), 4096).decode(errors="replace")
        steps = [int(n) for n in re.findall(rf"(\d+)/{ENV_STEPS}", seen)]
        if steps and max(steps) >= 350:
            break
    assert child.poll() is None, seen
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 128 + 15 and "the same command resumes it" in err, err
    assert not path.exists()
    saved = torch.load(resume_path(path), weights_only=True)
    done = int(saved["t"])
    assert 100 < done < ENV_STEPS, done
    assert done in saved["episode_starts"] and saved["task"] == ANT_GOAL_TASK
    again = _train(cfg_file, root, "--no-progress")
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0 and "done:" in err, err
    assert "on ant-goal (seed 0)" in err
    # it says which checkpoint the data will use, and that 900 env steps teach no ant the bar
    assert re.search(r"the data's ant: the checkpoint at (300|600|900) env steps", err), err
    assert "does not meet the bar (90 %, no flips)" in err, err
    _same(dict(torch.load(path, weights_only=True)), reference)
    assert not resume_path(path).exists()


def test_kill_9_after_a_checkpoint_resumes_to_the_uninterrupted_run(tmp_path: Path, reference: dict[str, Any]) -> None:
    code = (
        "import json, sys\nfrom pathlib import Path\nimport torch\ntorch.set_num_threads(1)\n"
        "from higoc.config import ExperimentConfig\nfrom higoc.pipeline.behaviour import load_or_train_run\n"
        "cfg = ExperimentConfig.model_validate(json.loads(sys.argv[1]))\n"
        "load_or_train_run(cfg, Path(sys.argv[2]), resume_every=150)\n"
    )
    cfg = _cfg()
    path = behaviour_path(cfg, tmp_path / "dataset" / "x.npz")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "MUJOCO_GL": "egl"}
    child = subprocess.Popen(
        [sys.executable, "-c", code, json.dumps(cfg.to_dict()), str(path)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ckpt = resume_path(path)
    deadline = time.monotonic() + 300
    while not ckpt.exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    child.kill()
    child.wait()
    assert child.returncode == -signal.SIGKILL, child.stderr.read() if child.stderr else ""
    done = int(torch.load(ckpt, weights_only=True)["t"])
    assert 150 <= done < ENV_STEPS, done
    load_or_train_run(cfg, path)
    _same(dict(torch.load(path, weights_only=True)), reference)
    assert not ckpt.exists()
