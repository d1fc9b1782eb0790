"""`higoc render`: an evaluation episode of a stored policy, re-run and drawn, is the episode
the stored result counted (same return, length and outcome), one frame per step, not blank,
with the planner's sub-goals and a marker at a crash."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from higoc.config import ExperimentConfig
from higoc.pipeline import run_local
from higoc.viz.episode import CRASH, SUBGOAL, render_episode, write_video
from higoc.viz.runs import RunNotFound, local_run
from workers.cli import app

torch.set_num_threads(1)


def _run(tmp: Path, task: str, episodes: int) -> Path:
    cfg = ExperimentConfig.model_validate(
        {"task": task, "algo": "higoc", "preset": "smoke", "evaluation": {"episodes": episodes}}
    )
    run_local(cfg, tmp, progress=False)
    return tmp


@pytest.fixture(scope="module")
def roundabout_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _run(tmp_path_factory.mktemp("roundabout"), "roundabout", 2)


@pytest.fixture(scope="module")
def maze_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _run(tmp_path_factory.mktemp("umaze"), "pointmaze-umaze", 1)


def _has_colour(frame: np.ndarray, rgb: tuple[int, int, int]) -> bool:
    return bool(np.all(frame == np.array(rgb, dtype=np.uint8), axis=-1).any())


def test_rendered_driving_episode_is_the_stored_one(roundabout_run: Path) -> None:
    run = local_run(roundabout_run)
    stored = run.stored_result()
    ep = render_episode(run, episode=1)  # the second episode: the planner's generator carried on from the first
    assert len(ep.frames) == ep.length == stored["lengths"][1]
    assert ep.ret == stored["returns"][1]
    assert ep.crashed == stored["crashes"][1] and ep.success == stored["successes"][1]
    assert sum(ep.rewards) == pytest.approx(ep.ret)
    first, last = ep.frames[0], ep.frames[-1]
    assert first.shape == (600, 600, 3) and first.dtype == np.uint8
    assert first.std() > 10 and len(np.unique(first.reshape(-1, 3), axis=0)) > 20  # a road drawn, not a blank surface
    assert not np.array_equal(first, last)
    # the hierarchical agent's sub-goals: H positions on every step, drawn
    assert all(g is not None and g.shape == (run.cfg.horizon, 2) for g in ep.subgoals)
    assert _has_colour(first, SUBGOAL)
    # the last frame shows the recorded outcome: a crash (or leaving the road) marked in red
    assert stored["crashes"][1], "the smoke policy was expected to crash (its collision rate is 1.0)"
    assert _has_colour(last, CRASH) and not _has_colour(first, CRASH)


def test_rendered_maze_episode_is_the_stored_one(maze_run: Path, tmp_path: Path) -> None:
    run = local_run(maze_run)
    stored = run.stored_result()
    ep = render_episode(run, episode=0)
    assert len(ep.frames) == ep.length == stored["lengths"][0]
    assert ep.ret == stored["returns"][0] and ep.success == stored["successes"][0]
    assert not ep.crashed
    assert all(f.std() > 10 for f in ep.frames[:: max(len(ep.frames) // 5, 1)])  # walls, agent, goal
    assert not np.array_equal(ep.frames[0], ep.frames[-1])  # the step counter, at least
    gif = write_video(ep, tmp_path / "maze.gif")
    with Image.open(gif) as im:
        assert im.n_frames == len(ep.frames)
    # MP4 (H.264): one decoded frame per step, at the drawn size, and the drawn pictures
    mp4 = write_video(ep, tmp_path / "maze.mp4")
    decoded = iio.imread(mp4, extension=".mp4")  # (T, H, W, 3)
    assert decoded.shape == (len(ep.frames), *ep.frames[0].shape)
    for k in (0, len(ep.frames) - 1):
        assert np.abs(decoded[k].astype(np.int16) - ep.frames[k].astype(np.int16)).mean() < 8  # lossy, close
    assert (
        np.abs(decoded[0].astype(np.int16) - ep.frames[-1].astype(np.int16)).mean()
        > np.abs(decoded[0].astype(np.int16) - ep.frames[0].astype(np.int16)).mean()
    )  # and each is its own step's
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        write_video(ep, tmp_path / "maze.avi")
    with pytest.raises(ValueError, match="episodes 0..0"):
        render_episode(run, episode=1)


def test_cli_renders_into_the_runs_media_folder(roundabout_run: Path) -> None:
    res = CliRunner().invoke(app, ["render", str(roundabout_run), "--episode", "0"])
    assert res.exit_code == 0, res.output
    run = local_run(roundabout_run)
    gif = run.media_dir / "episode-0.gif"
    assert gif.is_file() and f"wrote {gif}" in res.output
    stored = run.stored_result()
    with Image.open(gif) as im:
        assert im.n_frames == stored["lengths"][0]
    assert f"return {stored['returns'][0]:.3f} over {stored['lengths'][0]} steps" in res.output
    bad = CliRunner().invoke(app, ["render", str(roundabout_run / "nowhere")])
    assert bad.exit_code == 1 and "no such run" in bad.output


def test_a_run_directory_names_its_evaluation(tmp_path: Path) -> None:
    with pytest.raises(RunNotFound, match="no evaluation"):
        local_run(tmp_path)
    for key in ("a", "b"):
        (tmp_path / f"evaluation-{key}.json").write_text(json.dumps({"result": {}}))
    with pytest.raises(RunNotFound, match="2 evaluations"):
        local_run(tmp_path)
