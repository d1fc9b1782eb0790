"""Benchmark of the task layer: env steps/s of each task raw vs through higoc's Task wrapper
(the target is an overhead under 10 %), and the time to collect a roundabout dataset.

    .venv/bin/python bench/env_bench.py            # full: 300 roundabout episodes
    .venv/bin/python bench/env_bench.py --small    # a few seconds per task, 5 episodes

The last line of the output is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")

from higoc.config import TASKS  # noqa: E402
from higoc.data import collect_dataset  # noqa: E402
from higoc.tasks import MazeTask, Task, make_task  # noqa: E402


def _raw_steps(task: Task, actions: np.ndarray, seed: int) -> tuple[int, float]:
    """Steps of the underlying env (highway-env / unwrapped PointMaze), same resets."""
    env = task.env  # type: ignore[attr-defined]
    maze = isinstance(task, MazeTask)
    options: dict[str, Any] = task._options if maze else {}  # type: ignore[attr-defined]
    n, t = 0, 0.0
    episode = 0
    env.reset(seed=seed, options=dict(options)) if maze else env.reset(seed=seed)
    steps_in_episode = 0
    for a in actions:
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(a)
        t += time.perf_counter() - start
        n += 1
        steps_in_episode += 1
        if terminated or truncated or steps_in_episode >= task.info.max_episode_steps:
            episode += 1
            env.reset(seed=seed + episode, options=dict(options)) if maze else env.reset(seed=seed + episode)
            steps_in_episode = 0
    return n, t


def _task_steps(task: Task, actions: np.ndarray, seed: int) -> tuple[int, float]:
    n, t = 0, 0.0
    episode = 0
    task.reset(seed)
    for a in actions:
        start = time.perf_counter()
        step = task.step(a)
        t += time.perf_counter() - start
        n += 1
        if step.terminated or step.truncated:
            episode += 1
            task.reset(seed + episode)
    return n, t


def bench_task(name: str, steps: int, repeats: int = 3) -> dict[str, float]:
    """Best-of-`repeats` steps/s, raw and wrapped, alternating to cancel drift."""
    task = make_task(name)
    try:
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, task.info.act_dim)).astype(np.float32)
        raw, ours = [], []
        for _ in range(repeats):
            n, t = _raw_steps(task, actions, 0)
            raw.append(n / t)
            n, t = _task_steps(task, actions, 0)
            ours.append(n / t)
    finally:
        task.close()
    r, o = max(raw), max(ours)
    return {"raw_steps_per_s": r, "task_steps_per_s": o, "overhead_pct": 100.0 * (r / o - 1.0)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="short run (CI smoke)")
    args = parser.parse_args(argv)
    results: dict[str, Any] = {"small": args.small, "tasks": {}}
    for name, kind in TASKS.items():
        steps = (300 if args.small else 2000) if kind == "driving" else (3000 if args.small else 50_000)
        res = bench_task(name, steps)
        results["tasks"][name] = res
        print(f"{name:18s} raw {res['raw_steps_per_s']:9.0f} steps/s  task {res['task_steps_per_s']:9.0f} steps/s  "
              f"overhead {res['overhead_pct']:5.1f} %", flush=True)
    episodes = 5 if args.small else 300
    start = time.perf_counter()
    ds = collect_dataset("roundabout", "expert", episodes=episodes, seed=0, reference_episodes=1)
    collect_s = time.perf_counter() - start
    results["collect_roundabout"] = {
        "episodes": episodes, "reference_episodes": 1, "seconds": collect_s,
        "transitions": ds.num_transitions, "steps_per_s": ds.num_transitions / collect_s,
    }
    print(f"collect roundabout expert: {episodes} episodes (+1+1 reference) in {collect_s:.1f} s "
          f"({ds.num_transitions} transitions)", flush=True)
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
