"""A SAC behaviour run's learning curve (higoc.algos.sac): its checkpoints' deterministic return
and collision rate, where the expert and medium rules put their checkpoints, and a figure of
both curves. Read from the finished run's artifact or, while it trains, from its resumable
checkpoint (the curve so far), so a study can show its expert before the run ends.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from higoc.algos.sac import select_expert, select_medium
from higoc.artifacts import packed_path
from higoc.config import SACSettings


@dataclass(frozen=True)
class SACCurve:
    """A run's curve and what the rules make of it (``rules``: the config's data.sac)."""

    key: str
    task: str
    finished: bool  # the run's artifact (else: its resumable checkpoint, the curve so far)
    env_steps_done: int
    env_steps: int  # the run's budget (a cap with stop_when_flat)
    random_return: float  # the uniform policy on the checkpoints' episodes
    steps: list[int]
    returns: list[float]
    collision_rates: list[float]
    wall_s: list[float]
    expert: int  # index into the curve
    medium: int
    converged: bool
    medium_in_band: bool
    stopped_flat: int | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def read_sac_curve(run_path: Path, resume_path: Path, key: str, rules: SACSettings) -> SACCurve:
    """The curve of the run of ``key``: its artifact at ``run_path`` when written, else its
    resumable checkpoint at ``resume_path`` (or that checkpoint's packed copy). FileNotFoundError when neither is this run's."""
    for path, finished in ((run_path, True), (resume_path, False), (packed_path(resume_path), False)):
        try:
            ckpt: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            continue
        if not isinstance(ckpt, dict) or ckpt.get("key", key) != key or "curve" not in ckpt:
            continue
        if not finished and ckpt.get("kind") != "behaviour-resume":
            continue
        curve = ckpt["curve"]
        if not curve:
            continue
        returns = [float(p["mean_return"]) for p in curve]
        random_return = float(ckpt["random_return"])
        expert, converged = select_expert(returns, rules.expert_window, rules.expert_tolerance, random_return)
        medium, in_band = select_medium(returns, expert, random_return, returns[expert], rules.medium_band)
        settings = ckpt.get("settings") or {}
        done = int(curve[-1]["env_steps"]) if finished else int(ckpt["t"])
        stopped = ckpt.get("stopped_flat")
        return SACCurve(
            key=key,
            task=str(ckpt["task"]),
            finished=finished,
            env_steps_done=done,
            env_steps=int(settings.get("env_steps", rules.env_steps)),
            random_return=random_return,
            steps=[int(p["env_steps"]) for p in curve],
            returns=returns,
            collision_rates=[float(p["collision_rate"]) for p in curve],
            wall_s=[float(p["wall_s"]) for p in curve],
            expert=expert,
            medium=medium,
            converged=converged,
            medium_in_band=in_band,
            stopped_flat=None if stopped is None else int(stopped),
        )
    raise FileNotFoundError(f"no SAC run {key} at {run_path} and no checkpoint of it at {resume_path}")


def plot_sac_curve(curve: SACCurve, out: Path, title: str | None = None) -> Path:
    """Return (with the random policy's and the expert and medium checkpoints marked) above the
    collision rate, against env steps; PNG, SVG or PDF by ``out``'s suffix."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [s / 1000 for s in curve.steps]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 5.2), sharex=True, height_ratios=(2, 1))
    top.plot(steps, curve.returns, color="#1f77b4", lw=1.6, marker="o", ms=2.5, label="deterministic return")
    top.axhline(curve.random_return, color="0.5", ls="--", lw=1, label=f"random policy ({curve.random_return:.1f})")
    for index, name, color in ((curve.expert, "expert", "#d62728"), (curve.medium, "medium", "#2ca02c")):
        top.plot(
            [steps[index]],
            [curve.returns[index]],
            "o",
            ms=8,
            mfc="none",
            mec=color,
            mew=2,
            label=f"{name}: {curve.steps[index]:,} steps ({curve.returns[index]:.1f})",
        )
    top.set_ylabel("return")
    top.legend(loc="lower right", fontsize=8)
    top.grid(alpha=0.3)
    bottom.plot(steps, curve.collision_rates, color="#ff7f0e", lw=1.4, marker="o", ms=2.5)
    bottom.set_ylabel("collision rate")
    bottom.set_ylim(-0.03, 1.03)
    bottom.set_xlabel("env steps (thousands)")
    bottom.grid(alpha=0.3)
    state = "finished" if curve.finished else f"running: {curve.env_steps_done:,} of {curve.env_steps:,}"
    fig.suptitle(title or f"SAC on {curve.task} ({state}; run {curve.key[:8]})", fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
