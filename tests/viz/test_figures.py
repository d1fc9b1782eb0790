"""The paper's pictures of a run: the value map V(s, g) over goal positions peaks near the
data's s_{t+N} on a small trained pointmaze-umaze HiGoC policy; sub-goal samples come from the
run's goal model (and another run's beside them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from higoc.config import ExperimentConfig
from higoc.envs.tasks import make_task
from higoc.pipeline import run_local
from higoc.viz import figures, scene
from higoc.viz.runs import RunNotFound, local_run
from workers.cli import app

torch.set_num_threads(1)

# undirected data over the whole maze and N = 10 (the point moves about 0.55 m in 10 steps);
# 1,500 CQL steps of a 2x64 critic: about 70 s of training on a loaded 2-core machine
TRAINED = {
    "task": "pointmaze-umaze",
    "algo": "higoc",
    "preset": "smoke",
    "goal_period": 10,
    "goal_noise_prob": 0.0,
    "data": {"episodes": 10, "behaviour": "diverse"},
    "policy": {"steps": 1500, "hidden_dim": 64, "batch_size": 128, "n_action_samples": 4},
    "evaluation": {"episodes": 1},
}
PEAK_MARGIN_M = 1.0


@pytest.mark.slow
def test_value_map_peaks_near_the_datas_future_state(tmp_path: Path) -> None:
    run_local(ExperimentConfig.model_validate(TRAINED), tmp_path, progress=False)
    run = local_run(tmp_path)
    maps = {}
    for seed in range(6):
        vm = figures.value_map(run, None, resolution=41, seed=seed)
        maps[vm.index] = vm
    assert len(maps) >= 3  # distinct states of the data
    for vm in maps.values():
        assert (
            vm.values.shape == (41, 41) and np.isfinite(vm.values).sum() > 0.25 * vm.values.size
        )  # 8 of the 25 cells are free
        assert np.linalg.norm(scene.positions(vm.task, vm.true_goal - vm.state)) > 0.4  # the agent moves
    dists = [vm.peak_distance for vm in maps.values()]
    # chance: a goal drawn uniformly over the maze's free area lies ~1.9 m from s_{t+N}
    vm = next(iter(maps.values()))
    free = np.stack(np.meshgrid(vm.xs, vm.ys), -1)[np.isfinite(vm.values)]
    chance = float(np.mean(np.linalg.norm(free - scene.positions(vm.task, vm.true_goal), axis=-1)))
    assert chance > 1.5
    assert float(np.median(dists)) < PEAK_MARGIN_M, dists
    # nearer goals are worth more, as in truth (each step costs -1 and the TDM term the distance left)
    rhos = [vm.distance_correlation for vm in maps.values()]
    assert float(np.median(rhos)) < -0.2, rhos
    for vm in maps.values():  # the data's s_{t+N} is among the better goals of its map
        assert vm.true_goal_value > float(np.nanquantile(vm.values, 0.5)), (vm.index, vm.true_goal_value)
    out = figures.plot_value_map(vm, tmp_path / "vm.svg")
    assert out.stat().st_size > 10_000 and b"<svg" in out.read_bytes()[:500]


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for kind in ("cvae", "vae"):
        wd = tmp_path_factory.mktemp(kind)
        run_local(
            ExperimentConfig.model_validate(
                {
                    "task": "pointmaze-umaze",
                    "algo": "higoc",
                    "preset": "smoke",
                    "goal_model": kind,
                    "evaluation": {"episodes": 1},
                }
            ),
            wd,
            progress=False,
        )
        out[kind] = wd
    return out


def test_subgoal_samples_follow_the_chain_of_the_goal_model(smoke_runs: dict[str, Path]) -> None:
    run = local_run(smoke_runs["cvae"])
    h, n = run.cfg.horizon or 1, run.cfg.goal_period or 1
    t, state, future = figures.state_for(run, None, h * n)
    a = figures.sample_subgoals(run, state, samples=8, horizon=h, seed=3)
    b = figures.sample_subgoals(run, state, samples=8, horizon=h, seed=3)
    assert a.subgoals.shape == (8, h, 6) and np.array_equal(a.subgoals, b.subgoals)  # seeded
    assert 1 <= len(future) <= h
    vae = figures.sample_subgoals(local_run(smoke_runs["vae"]), state, samples=8, horizon=h, seed=3)
    assert vae.label.startswith("vae") and a.label.startswith("cvae")
    assert not np.allclose(vae.subgoals, a.subgoals)


def test_cli_draws_value_map_and_subgoals(smoke_runs: dict[str, Path], tmp_path: Path) -> None:
    cvae, vae = (str(smoke_runs[k]) for k in ("cvae", "vae"))
    res = CliRunner().invoke(app, ["plot", "value-map", cvae, "--resolution", "21"])
    assert res.exit_code == 0, res.output
    media = local_run(smoke_runs["cvae"]).media_dir
    assert (media / "value-map.png").stat().st_size > 5_000 and "m from the data's s_(t+" in res.output
    assert "rank correlation of V with the goal's distance from s_t" in res.output
    out = tmp_path / "sg.pdf"
    res = CliRunner().invoke(app, ["plot", "subgoals", cvae, "--against", vae, "--samples", "4", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:4] == b"%PDF"
    assert "share one goal model" not in res.output  # a CVAE beside a VAE: two models
    same = tmp_path / "same.svg"
    res = CliRunner().invoke(app, ["plot", "subgoals", cvae, "--against", cvae, "--samples", "4", "--out", str(same)])
    assert res.exit_code == 0, res.output
    key = local_run(smoke_runs["cvae"]).cfg.goal_model_key()
    assert key is not None and f"share one goal model (goal_model stage {key[:12]})" in res.output
    assert "one goal model (stage" in same.read_text()  # the figure's title says so too
    bad = CliRunner().invoke(app, ["plot", "value-map", cvae, "--out", str(tmp_path / "x.jpg")])
    assert bad.exit_code == 1 and ".png, .svg or .pdf" in bad.output


def test_value_map_needs_a_goal_conditioned_critic(tmp_path: Path) -> None:
    run_local(
        ExperimentConfig.model_validate(
            {"task": "pointmaze-umaze", "algo": "cql", "preset": "smoke", "evaluation": {"episodes": 1}}
        ),
        tmp_path,
        progress=False,
    )
    with pytest.raises(RunNotFound, match="goal-conditioned critic"):
        figures.value_map(local_run(tmp_path))


def test_maze_layout_matches_the_tasks_cells() -> None:
    env = make_task("pointmaze-umaze")
    try:
        layout = scene.maze_layout(env)
        for cell in ((1, 1), (3, 1), (2, 3)):
            assert layout.is_free(env.cell_center(cell)) == (env.maze_map[cell[0]][cell[1]] == 0)
        assert not layout.is_free(env.cell_center((2, 2)))  # the U's inner wall
    finally:
        env.close()


@pytest.mark.parametrize("task", ["roundabout", "pointmaze-umaze"])
def test_plots_show_the_scene_the_way_up_the_gif_does(task: str) -> None:
    """A point 2 m further along +y than the agent: drawn in a GIF frame (higoc render's own
    drawer, the sub-goal marker's pixels) and in a plot's axes (figures.frame_axes, which the
    value map and the sub-goal plot use), it lies on the same side of the agent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from higoc.viz.episode import SUBGOAL, _Drawer

    env = make_task(task)
    try:
        obs = env.reset(0)
        obs = np.asarray(getattr(obs, "obs", obs[0] if isinstance(obs, tuple) else obs))
        drawer = _Drawer(env)
        here = scene.positions(task, obs)
        ahead = here + np.array([0.0, 2.0])
        img = drawer.frame(obs, 0, 0.0, ahead[None], None)
        drawer.close()
    finally:
        env.close()
    rows, _ = np.nonzero(np.all(img == np.array(SUBGOAL, dtype=np.uint8), axis=-1))
    assert len(rows) > 20  # the marker and its line were drawn
    ego_row = drawer.to_px(here)[1]
    gif_down = float(rows.mean()) > ego_row  # +y further down the frame than the agent
    assert gif_down == (task == "roundabout")  # highway-env: y down the screen; mazes: y up

    fig, ax = plt.subplots()
    figures.frame_axes(ax, task, (here[0] - 10, here[0] + 10, here[1] - 10, here[1] + 10))
    (_, ego_y), (_, ahead_y) = ax.transData.transform([here, ahead])  # display y grows upwards
    plt.close(fig)
    assert (ahead_y < ego_y) == gif_down
    assert ax.yaxis_inverted() == gif_down == figures.y_points_down(task)


def test_gymnasium_robotics_draws_a_maze_y_up_as_the_gif_does() -> None:
    """gymnasium-robotics' own render of PointMaze (MuJoCo, off screen): the goal (red) and the
    agent (green) stand in the image as their x, y say with +y up, as higoc's maze GIF draws."""
    gym = pytest.importorskip("gymnasium")
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    gym.register_envs(gymnasium_robotics)
    try:
        env = gym.make("PointMaze_UMaze-v3", render_mode="rgb_array")
        obs, _ = env.reset(seed=0)
        img = np.asarray(env.render()).astype(int)
    except Exception as exc:  # no GL context on this machine (MUJOCO_GL=egl needs libEGL)
        pytest.skip(f"MuJoCo cannot render here: {exc}")
    env.close()
    agent, goal = obs["observation"][:2], obs["desired_goal"]
    red = np.nonzero(img[..., 0] - img[..., 1] - img[..., 2] > 100)
    green = np.nonzero(img[..., 1] - np.maximum(img[..., 0], img[..., 2]) > 60)
    assert len(red[0]) > 20 and len(green[0]) > 20
    (gr, gc), (ar, ac) = (float(red[0].mean()), float(red[1].mean())), (float(green[0].mean()), float(green[1].mean()))
    assert abs(goal[1] - agent[1]) > 0.2 and abs(goal[0] - agent[0]) > 0.2  # apart on both axes
    assert (gr < ar) == (goal[1] > agent[1])  # larger y: higher up the image
    assert (gc > ac) == (goal[0] > agent[0])  # larger x: further right
    assert not figures.y_points_down("pointmaze-umaze")
