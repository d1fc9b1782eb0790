"""The paper's pictures of what a HiGoC run learned, from one state of its dataset:

- the value map (`higoc plot value-map`): V(s, g) = Q(s, pi(s, g, N), g, N) (paper eq. 3, the
  planner's segment value) over a grid of goal positions, the goal's other features taken from
  the data's state N steps ahead, with that true s_{t+N} marked. Maze: the goal's x, y over the
  whole maze. Driving: the goal's ego x, y around the car;
- sub-goal samples (`higoc plot subgoals`): K chains g_i = D(g_{i-1}, z_i), z_i ~ N(0, I),
  g_0 = s, of H sub-goals from the run's goal model (and another run's, e.g. a VAE against the
  CVAE), as the planner's population starts.

Drawn with matplotlib (Agg) as PNG, SVG or PDF, over the scene: a maze's walls, a road's lanes
and the other cars of the state.

Which way up: every picture of a scene shows it as `higoc render`'s GIF does, so that the three
side by side on a run page agree (tests/viz/test_figures.py checks it against a rendered frame):
- driving: highway-env's renderer (the GIF) draws world y down the screen (pixel row grows with
  y): on the roundabout the ego starts at y = 45 m driving to -y, so it approaches the ring (at
  y = 0) from below. The plots invert their y axis to match (``y_points_down``);
- mazes: gymnasium-robotics' own render (MuJoCo's free camera at azimuth 90 degrees, looking
  along +y) and the GIF (higoc.viz.episode) both draw +y up the image, the maze map's row 0
  (largest y) at the top; the plots keep matplotlib's y up.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from higoc.data.datasets import Dataset, load_dataset
from higoc.envs.tasks import Task, make_task, task_info
from higoc.planning.planner import decode_chain
from higoc.viz import scene
from higoc.viz.runs import RunFiles, RunNotFound

FORMATS = ("png", "svg", "pdf")
DRIVING_RADIUS_M = 25.0  # half the side of the driving value map's square, around the car
STYLE: dict[str, Any] = {
    "figure.dpi": 100,
    "savefig.dpi": 150,
    "font.size": 9,
    "svg.fonttype": "none",
    "pdf.fonttype": 42,
}


def check_format(out: Path) -> str:
    fmt = Path(out).suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"{out}: the file must end in .png, .svg or .pdf")
    return fmt


# -- the state drawn -------------------------------------------------------------------------


def pick_state(ds: Dataset, ahead: int, seed: int = 0, candidates: int = 256) -> int:
    """A transition index t whose episode goes on ``ahead`` steps: of ``candidates`` drawn
    with ``seed``, the one whose agent moves farthest by t + ahead (a picture where the goal
    is not where the agent stands)."""
    starts = ds.episode_starts
    ends = np.repeat(starts[1:], np.diff(starts))  # (T,) exclusive end of each index's episode
    valid = np.nonzero(np.arange(ds.num_transitions) + ahead < ends)[0]
    if valid.size == 0:
        raise RunNotFound(f"the dataset has no episode longer than {ahead} steps")
    rng = np.random.default_rng(seed)
    idx = rng.choice(valid, size=min(candidates, valid.size), replace=False)
    xy = scene.positions(ds.meta.task, ds.observations)
    moved = np.linalg.norm(xy[idx + ahead] - xy[idx], axis=-1)
    return int(idx[int(np.argmax(moved))])


def _check_index(ds: Dataset, index: int, ahead: int) -> None:
    starts = ds.episode_starts
    if not 0 <= index < ds.num_transitions:
        raise ValueError(f"--index: the dataset has transitions 0..{ds.num_transitions - 1}, not {index}")
    end = int(starts[np.searchsorted(starts, index, side="right")])
    if index + ahead >= end:
        raise ValueError(f"--index {index}: its episode ends within {ahead} steps")


# -- the value map ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ValueMap:
    task: str
    index: int  # the dataset transition t drawn
    goal_period: int
    state: np.ndarray  # s_t (obs_dim,)
    true_goal: np.ndarray  # the data's s_{t+N} (obs_dim,)
    xs: np.ndarray  # (nx,) goal x positions, m
    ys: np.ndarray  # (ny,) goal y positions, m
    values: np.ndarray  # (ny, nx) V(s_t, g); NaN where g lies in a wall
    peak: np.ndarray  # (2,) the goal position of the largest value

    @property
    def peak_distance(self) -> float:
        """Metres between the map's peak and the data's s_{t+N}."""
        return float(np.linalg.norm(self.peak - scene.positions(self.task, self.true_goal)))

    @property
    def true_goal_value(self) -> float:
        """V at the grid point nearest the data's s_{t+N}."""
        gx, gy = scene.positions(self.task, self.true_goal)
        return float(self.values[int(np.argmin(np.abs(self.ys - gy))), int(np.argmin(np.abs(self.xs - gx)))])

    @property
    def distance_correlation(self) -> float:
        """Spearman's rank correlation, over the map's goals (free cells), between V and the
        goal's distance from s_t: below 0 where nearer goals are worth more, as they are in truth
        (every step costs, and the TDM term charges the distance left after N steps)."""
        x, y = np.meshgrid(self.xs, self.ys)  # (ny, nx) each
        cx, cy = scene.positions(self.task, self.state)
        free = np.isfinite(self.values)
        dist, v = np.hypot(x - cx, y - cy)[free], self.values[free]

        def ranks(a: np.ndarray) -> np.ndarray:
            return np.argsort(np.argsort(a, kind="stable"), kind="stable").astype(np.float64)

        return float(np.corrcoef(ranks(dist), ranks(v))[0, 1])


def value_map(run: RunFiles, index: int | None = None, resolution: int = 61, seed: int = 0) -> ValueMap:
    """V(s_t, g) of the run's goal-conditioned low level at k = N steps left (the planner's value),
    over goal positions."""
    from higoc.pipeline.stages import load_policy

    cfg = run.cfg
    pol = load_policy(run.need("policy"))
    nets = pol.cql if pol.cql is not None else pol.iql  # the IQL low level: its V(s, g, N)
    if nets is None or not nets.spec.goal_conditioned or cfg.goal_period is None:
        raise RunNotFound(f"algo {cfg.algo!r}: a value map needs a goal-conditioned critic (higoc)")
    n = cfg.goal_period
    ds = load_dataset(run.need("dataset"))
    t = pick_state(ds, n, seed) if index is None else index
    _check_index(ds, t, n)
    s, g_true = ds.observations[t], ds.observations[t + n]
    if task_info(cfg.task).kind in ("maze", "antmaze"):
        env = make_task(cfg.task)
        try:
            layout = scene.maze_layout(env)
        finally:
            env.close()
        x0, x1, y0, y1 = layout.extent
    else:
        layout = None
        cx, cy = scene.positions(cfg.task, s)
        r = DRIVING_RADIUS_M
        x0, x1, y0, y1 = cx - r, cx + r, cy - r, cy + r
    xs, ys = np.linspace(x0, x1, resolution), np.linspace(y0, y1, resolution)
    grid = np.stack(np.meshgrid(xs, ys), -1)  # (ny, nx, 2)
    goals = scene.with_position(cfg.task, g_true, grid.reshape(-1, 2))  # (ny * nx, obs_dim)
    states = np.broadcast_to(s, goals.shape).copy()
    with torch.inference_mode():  # not around the loading: inference parameters have no version counter
        v = nets.value_n(
            nets.normalizer(torch.as_tensor(states)),
            nets.normalizer(torch.as_tensor(goals)),
            torch.full((goals.shape[0],), float(n)),
        )
    values = v.float().numpy().reshape(resolution, resolution).astype(np.float64)
    if layout is not None:
        values[~layout.is_free(grid)] = np.nan
    peak = grid.reshape(-1, 2)[int(np.nanargmax(values))]
    return ValueMap(cfg.task, t, n, s, g_true, xs, ys, values, peak)


# -- sub-goal samples ------------------------------------------------------------------------


@dataclass(frozen=True)
class SubgoalSamples:
    label: str  # which goal model (its kind and run)
    subgoals: np.ndarray  # (K, H, obs_dim) raw


def sample_subgoals(run: RunFiles, state: np.ndarray, samples: int, horizon: int, seed: int = 0) -> SubgoalSamples:
    """K chains of H sub-goals from the run's goal model, z ~ N(0, I) (the planner's prior)."""
    from higoc.pipeline.stages import load_goal_model

    gm = load_goal_model(run.need("goal_model"))
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn((samples, horizon, gm.latent_dim), generator=gen)  # (K, H, zd)
    with torch.inference_mode():
        s0_n = gm.normalizer(torch.as_tensor(np.asarray(state, dtype=np.float32)).unsqueeze(0))[0]  # (obs,)
        chains = gm.normalizer.denormalize(decode_chain(gm, s0_n, z)).numpy()  # (K, H, obs)
    kind = run.cfg.goal_model or "goal model"
    return SubgoalSamples(f"{kind} ({run.cfg.label or run.cfg.algo}, seed {run.cfg.seed})", chains)


def shared_goal_model(a: RunFiles, b: RunFiles) -> str | None:
    """The goal-model stage key two runs share (one trained model drawn twice), else None."""
    ka, kb = a.cfg.goal_model_key(), b.cfg.goal_model_key()
    return ka if ka is not None and ka == kb else None


def state_for(run: RunFiles, index: int | None, ahead: int, seed: int = 0) -> tuple[int, np.ndarray, np.ndarray]:
    """The dataset index drawn, its state and the data's states every N steps after it up to
    ``ahead`` steps (within its episode): (t, s_t (obs,), future (m, obs))."""
    n = run.cfg.goal_period or 1
    ds = load_dataset(run.need("dataset"))
    t = pick_state(ds, n, seed) if index is None else index
    _check_index(ds, t, n)
    end = int(ds.episode_starts[np.searchsorted(ds.episode_starts, t, side="right")])
    future = ds.observations[np.arange(t + n, min(t + ahead, end - 1) + 1, n)]
    return t, ds.observations[t], future


# -- drawing ---------------------------------------------------------------------------------


def _scene_env(task: str) -> Task:
    env = make_task(task)
    env.reset(0)  # a driving scene builds its road at reset
    return env


def draw_scene(ax: Any, task: str, env: Task, state: np.ndarray) -> None:
    """A maze's walls, or the road's lanes and the state's other cars, under a picture."""
    from matplotlib.patches import Rectangle

    if task_info(task).kind in ("maze", "antmaze"):
        layout = scene.maze_layout(env)
        x0, _, _, y1 = layout.extent
        for i, j in zip(*np.nonzero(layout.walls), strict=True):
            ax.add_patch(
                Rectangle((x0 + j * layout.cell, y1 - (i + 1) * layout.cell), layout.cell, layout.cell, color="0.35")
            )
        return
    for line in scene.lane_polylines(env):
        ax.plot(line[:, 0], line[:, 1], color="0.6", lw=0.6, zorder=1)
    cars = scene.others(task, state)
    if len(cars):
        ax.scatter(cars[:, 0], cars[:, 1], marker="s", s=30, color="tab:cyan", edgecolor="k", zorder=4, label="cars")


def y_points_down(task: str) -> bool:
    """Whether the task's GIF (and so its plots) draw world y down the screen: driving yes
    (highway-env's renderer), mazes no (gymnasium-robotics' render and ours: y up)."""
    return task_info(task).kind == "driving"


def frame_axes(ax: Any, task: str, extent: tuple[float, float, float, float]) -> None:
    """Limits, equal aspect and labels of a scene's axes, the y axis the GIF's way up."""
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m), down the screen as in the GIF" if y_points_down(task) else "y (m)")
    if y_points_down(task):
        ax.invert_yaxis()


def plot_value_map(vm: ValueMap, out: Path, title: str | None = None) -> Path:
    check_format(out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = _scene_env(vm.task)
    try:
        with plt.rc_context(cast(Any, STYLE)):
            fig, ax = plt.subplots(figsize=(5.4, 4.6), layout="constrained")
            extent = (vm.xs[0], vm.xs[-1], vm.ys[0], vm.ys[-1])
            im = ax.imshow(vm.values, origin="lower", extent=extent, cmap="viridis", zorder=0, interpolation="nearest")
            fig.colorbar(im, ax=ax, label=f"V(s, g), k = N = {vm.goal_period}")
            draw_scene(ax, vm.task, env, vm.state)
            s_xy = scene.positions(vm.task, vm.state)
            g_xy = scene.positions(vm.task, vm.true_goal)
            ax.scatter(s_xy[0], s_xy[1], marker="o", s=60, color="tab:blue", edgecolor="w", zorder=5, label="s_t")
            ax.scatter(g_xy[0], g_xy[1], marker="*", s=180, color="w", edgecolor="k", zorder=6, label="data's s_{t+N}")
            ax.scatter(vm.peak[0], vm.peak[1], marker="x", s=80, color="tab:red", zorder=6, label="peak of V")
            frame_axes(ax, vm.task, extent)
            ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
            ax.set_title(title or f"{vm.task}: V(s_t, g) over goal positions (t = {vm.index})")
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(out)
            plt.close(fig)
    finally:
        env.close()
    return Path(out)


def plot_subgoals(
    task: str, state: np.ndarray, future: np.ndarray, sets: list[SubgoalSamples], out: Path, title: str | None = None
) -> Path:
    """One panel per goal model: its K chains from s, and the data's states every N steps after s."""
    check_format(out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = _scene_env(task)
    s_xy = scene.positions(task, state)
    try:
        if task_info(task).kind in ("maze", "antmaze"):
            extent = scene.maze_layout(env).extent
        else:
            pts = np.concatenate([scene.positions(task, x.subgoals).reshape(-1, 2) for x in sets] + [s_xy[None]])
            r = max(float(np.abs(pts - s_xy).max()) + 5.0, 15.0)
            extent = (s_xy[0] - r, s_xy[0] + r, s_xy[1] - r, s_xy[1] + r)
        with plt.rc_context(cast(Any, STYLE)):
            fig, axes = plt.subplots(1, len(sets), figsize=(4.6 * len(sets), 4.4), layout="constrained", squeeze=False)
            for ax, samples in zip(axes[0], sets, strict=True):
                draw_scene(ax, task, env, state)
                chains = scene.positions(task, samples.subgoals)  # (K, H, 2)
                for k, chain in enumerate(chains):
                    path = np.concatenate([s_xy[None], chain])
                    ax.plot(path[:, 0], path[:, 1], "-", color="tab:orange", alpha=0.5, lw=1, zorder=2)
                    ax.scatter(
                        chain[:, 0],
                        chain[:, 1],
                        s=10,
                        color="tab:orange",
                        zorder=3,
                        label="sub-goals" if k == 0 else None,
                    )
                if len(future):
                    f = scene.positions(task, future)
                    ax.plot(*np.concatenate([s_xy[None], f]).T, "k--", lw=1, zorder=4)
                    ax.scatter(f[:, 0], f[:, 1], s=16, color="k", zorder=4, label="data every N steps")
                ax.scatter(s_xy[0], s_xy[1], marker="o", s=60, color="tab:blue", edgecolor="w", zorder=5, label="s")
                frame_axes(ax, task, extent)
                k, h = samples.subgoals.shape[:2]
                ax.set_title(f"{samples.label}: {k} x {h} sub-goals")
                ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
            if title:
                fig.suptitle(title)
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(out)
            plt.close(fig)
    finally:
        env.close()
    return Path(out)
