"""One evaluation episode of a run's policy, drawn frame by frame (`higoc render`).

The episode is re-run through the evaluation stage's own code (higoc.pipeline.stages.
evaluation_episodes: the same agent, seeds and generators), with an observer that draws the
chosen episode: episode K of the drawing is episode K of the stored result, the same actions
and the same outcome. Episodes before K are run again too (not drawn), since the planner's
generator carries on from one episode to the next.

Driving: highway-env's own renderer, off screen (pygame's dummy video driver), world y down
the screen (the roundabout's ego approaches the ring from below). Mazes: walls, agent, goal and
the agent's trail drawn from positions with Pillow (MuJoCo needs a GL context to render), +y up
the image as gymnasium-robotics' render has it (the maze map's row 0 at the top). The value map
and sub-goal plots (higoc.viz.figures) are drawn the same way up. Overlaid on both: the planner's current sub-goals (its H decoded positions; IRIS:
its chosen goal), the step, the return so far, and at a collision or off-road end a marker.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from higoc.envs.driving import DrivingTask, off_road
from higoc.envs.evaluation import Agent
from higoc.envs.tasks import Step, Task
from higoc.planning.agents import HierarchicalAgent, IrisAgent
from higoc.viz import scene
from higoc.viz.runs import RunFiles

MAZE_PX_PER_M = 60
SUBGOAL = (255, 140, 0)
AGENT = (40, 90, 220)
GOAL = (30, 170, 60)
CRASH = (220, 30, 30)
TEXT = (20, 20, 20)


@dataclass
class RenderedEpisode:
    """The frames of one episode (one per step, the state after it) and its outcome."""

    task: str
    episode: int
    frames: list[np.ndarray] = field(default_factory=list)  # each (H, W, 3) uint8
    rewards: list[float] = field(default_factory=list)
    subgoals: list[np.ndarray | None] = field(default_factory=list)  # per step: (H, 2) positions, or None
    ret: float = 0.0
    length: int = 0
    crashed: bool = False
    off_road: bool = False
    success: bool = False
    step_period_s: float = 0.1


def current_subgoals(task: str, agent: Agent) -> np.ndarray | None:
    """The positions (H, 2) of the sub-goals the agent is acting on now, if it plans."""
    if isinstance(agent, HierarchicalAgent) and agent.last_plan is not None:
        raw = agent.goal_model.normalizer.denormalize(agent.last_plan.subgoals_n).numpy()  # (H, obs_dim)
        return scene.positions(task, raw)
    if isinstance(agent, IrisAgent) and agent._goal is not None:
        return scene.positions(task, agent._goal.numpy())  # (1, 2)
    return None


def _font(size: int) -> Any:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


class _Drawer:
    """Draws the state of ``env`` after a step, in pixels of its own frame."""

    def __init__(self, env: Task) -> None:
        self.env = env
        self.task = env.info.name
        self.trail: list[np.ndarray] = []
        self.font = _font(14)
        if isinstance(env, DrivingTask):
            from highway_env.envs.common.graphics import EnvViewer

            hw = env.env.unwrapped
            hw.config["offscreen_rendering"] = True
            self.viewer = EnvViewer(hw)
            # highway-env turns its viewer off under the dummy video driver; off screen it
            # draws on a plain surface, which needs no display
            self.viewer.enabled = True
            self.layout = None
        else:
            self.viewer = None
            self.layout = scene.maze_layout(env)

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()

    def to_px(self, xy: np.ndarray) -> tuple[int, int]:
        if self.viewer is not None:
            x, y = self.viewer.sim_surface.pos2pix(float(xy[0]), float(xy[1]))
            return int(x), int(y)
        assert self.layout is not None
        x_min, _, _, y_max = self.layout.extent
        return int((xy[0] - x_min) * MAZE_PX_PER_M), int((y_max - xy[1]) * MAZE_PX_PER_M)

    def base(self, obs: np.ndarray) -> Image.Image:
        if self.viewer is not None:
            self.viewer.display()
            return Image.fromarray(np.ascontiguousarray(self.viewer.get_image()))
        assert self.layout is not None
        rows, cols = self.layout.walls.shape
        img = Image.new("RGB", (cols * MAZE_PX_PER_M, rows * MAZE_PX_PER_M), (245, 245, 240))
        d = ImageDraw.Draw(img)
        for i, j in zip(*np.nonzero(self.layout.walls), strict=True):
            d.rectangle(
                [j * MAZE_PX_PER_M, i * MAZE_PX_PER_M, (j + 1) * MAZE_PX_PER_M - 1, (i + 1) * MAZE_PX_PER_M - 1],
                fill=(90, 90, 90),
            )
        gx, gy = self.to_px(obs[4:6])
        r = int(0.45 * MAZE_PX_PER_M)  # PointMaze's success radius
        d.ellipse([gx - r, gy - r, gx + r, gy + r], outline=GOAL, width=3)
        if len(self.trail) > 1:
            d.line([self.to_px(p) for p in self.trail], fill=(150, 170, 230), width=2)
        ax, ay = self.to_px(obs[0:2])
        d.ellipse([ax - 8, ay - 8, ax + 8, ay + 8], fill=AGENT)
        return img

    def frame(self, obs: np.ndarray, t: int, ret: float, subgoals: np.ndarray | None, end: str | None) -> np.ndarray:
        self.trail.append(scene.positions(self.task, obs))
        img = self.base(obs)
        d = ImageDraw.Draw(img)
        here = self.to_px(scene.positions(self.task, obs))
        if subgoals is not None and len(subgoals):
            pts = [here, *(self.to_px(g) for g in subgoals)]
            d.line(pts, fill=SUBGOAL, width=2)
            for k, p in enumerate(pts[1:]):
                r = 6 if k == 0 else 4
                d.ellipse([p[0] - r, p[1] - r, p[0] + r, p[1] + r], fill=SUBGOAL, outline=(0, 0, 0))
        label = f"step {t + 1}   return {ret:.2f}"
        if subgoals is not None:
            label += f"   sub-goals {len(subgoals)}"
        d.rectangle([0, 0, 9 * len(label) + 10, 22], fill=(255, 255, 255))
        d.text((5, 3), label, fill=TEXT, font=self.font)
        if end is not None:
            x, y = here
            d.line([x - 14, y - 14, x + 14, y + 14], fill=CRASH, width=5)
            d.line([x - 14, y + 14, x + 14, y - 14], fill=CRASH, width=5)
            w, h = img.size
            d.rectangle([0, h - 26, 12 * len(end) + 10, h], fill=CRASH)
            d.text((5, h - 22), end, fill=(255, 255, 255), font=self.font)
        return np.asarray(img.convert("RGB"), dtype=np.uint8)


class EpisodeRecorder:
    """An evaluation observer (higoc.envs.evaluation.EpisodeObserver) that draws one episode."""

    def __init__(self, episode: int) -> None:
        self.episode = episode
        self.drawer: _Drawer | None = None
        self.out: RenderedEpisode | None = None

    def episode_start(self, episode: int, env: Task, agent: Agent, obs: np.ndarray) -> None:
        if episode == self.episode:
            self.drawer = _Drawer(env)
            self.out = RenderedEpisode(env.info.name, episode, step_period_s=env.info.step_period_s)

    def step(self, episode: int, t: int, env: Task, agent: Agent, step: Step, ret: float) -> None:
        if episode != self.episode or self.drawer is None or self.out is None:
            return
        out = self.out
        goals = current_subgoals(out.task, agent)
        end = None
        if step.crashed:
            out.crashed = True
            ego = env.env.unwrapped.vehicle if isinstance(env, DrivingTask) else None
            out.off_road = ego is not None and not ego.crashed and off_road(ego)
            end = "off road" if out.off_road else "collision"
        out.frames.append(self.drawer.frame(step.obs, t, ret, goals, end))
        out.rewards.append(step.reward)
        out.subgoals.append(goals)
        out.ret, out.length = ret, t + 1
        out.success = bool(step.success)
        if step.terminated or step.truncated:
            self.drawer.close()


def render_episode(run: RunFiles, episode: int = 0, progress: bool = False) -> RenderedEpisode:
    """Evaluation episode ``episode`` of the run's stored policy, re-run and drawn."""
    from higoc.pipeline.stages import evaluation_episodes

    cfg = run.cfg
    assert cfg.evaluation is not None
    if not 0 <= episode < cfg.evaluation.episodes:
        raise ValueError(
            f"--episode: the run's evaluation has episodes 0..{cfg.evaluation.episodes - 1}, not {episode}"
        )
    gm = run.need("goal_model") if cfg.uses_goal_model else None
    rec = EpisodeRecorder(episode)
    critic = run.need("task_critic") if cfg.reads_task_critic else None
    evaluation_episodes(
        cfg,
        run.need("dataset"),
        gm,
        run.need("policy"),
        episodes=episode + 1,
        observer=rec,
        progress=progress,
        task_critic_path=critic,
    )
    assert rec.out is not None
    return rec.out


def write_video(ep: RenderedEpisode, out: Path) -> Path:
    """A GIF (Pillow) or MP4 (H.264 through imageio and imageio-ffmpeg) of the frames.
    Driving plays in real time (10 Hz); a maze's 100 Hz steps play at 25 frames a second."""
    out = Path(out)
    fmt = out.suffix.lower().lstrip(".")
    if fmt not in ("gif", "mp4"):
        raise ValueError(f"{out}: the file must end in .gif or .mp4")
    if not ep.frames:
        raise ValueError("the episode has no frames")
    frame_s = max(ep.step_period_s, 0.04)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")  # the writer reads the format from the suffix
    if fmt == "gif":
        images = [Image.fromarray(f) for f in ep.frames]
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 * frame_s), loop=0)
    else:
        import imageio.v3 as iio  # with imageio-ffmpeg, whose wheel ships the ffmpeg binary

        frames = np.stack(ep.frames)  # (T, H, W, 3)
        # H.264 in yuv420p needs even sides: pad the last row or column rather than let the
        # writer resize every frame to a multiple of 16
        pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
        if pad_h or pad_w:
            frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
        iio.imwrite(tmp, frames, extension=".mp4", fps=round(1.0 / frame_s), codec="libx264", macro_block_size=1)
    tmp.replace(out)
    return out
