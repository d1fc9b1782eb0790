"""Benchmark of the task layer, side by side in one run:

- per task, random actions, same resets: the bare simulator's steps/s (the time in its own
  `env.step`: highway-env with its own observation code, and with higoc.envs.highway_fast's) and our
  Task's around it, in the same episodes; the Task wrapper's overhead over the bare simulator;
- driving under the expert behaviour policy: the Task end to end with each observation code, the
  policy's own time included (what dataset collection runs);
- roundabout evaluation of trained agents (a short-trained HiGoC at H = 3, N = 4, and a flat
  BC agent): evaluation wall time against the bare simulator's time (its steps and resets)
  for the same episodes;
- the time to collect a roundabout expert dataset.

    .venv/bin/python -m bench.env_bench            # full
    .venv/bin/python -m bench.env_bench --small    # a few seconds per part

The last line of the output is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")

from higoc.config import TASKS  # noqa: E402
from higoc.data.datasets import collect_dataset, save_dataset  # noqa: E402
from higoc.envs.behaviour import make_behaviour  # noqa: E402
from higoc.envs.driving import OBSERVATIONS  # noqa: E402
from higoc.envs.evaluation import episode_seed  # noqa: E402
from higoc.envs.tasks import Step, Task, make_task, task_info  # noqa: E402


class _TimedTask(Task):
    """A Task that adds up the time spent in its simulator's ``env.step`` (``sim_s``) and
    ``env.reset`` (``reset_s``)."""

    def __init__(self, inner: Task) -> None:
        super().__init__(inner.info)
        self.inner = inner
        self.env = inner.env
        self.observation = inner.observation
        self.sim_s = self.reset_s = 0.0
        step, reset = inner.env.step, inner.env.reset

        def timed(action: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return step(action)
            finally:
                self.sim_s += time.perf_counter() - t0

        def timed_reset(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return reset(*args, **kwargs)
            finally:
                self.reset_s += time.perf_counter() - t0

        inner.env.step = timed
        inner.env.reset = timed_reset

    def reset(self, seed: int) -> np.ndarray:
        return self.inner.reset(seed)

    def step(self, action: np.ndarray) -> Step:
        return self.inner.step(action)

    def close(self) -> None:
        self.inner.close()


def _steps(task: _TimedTask, actions: np.ndarray, seed: int) -> tuple[int, float, float]:
    """Step the Task through ``actions`` (a new episode, seed + 1, whenever one ends): (steps,
    seconds in Task.step, seconds of those in the simulator's own env.step)."""
    n, t = 0, 0.0
    episode = 0
    task.reset(seed)
    sim0 = task.sim_s
    for a in actions:
        start = time.perf_counter()
        step = task.step(a)
        t += time.perf_counter() - start
        n += 1
        if step.terminated or step.truncated:
            episode += 1
            task.reset(seed + episode)
    return n, t, task.sim_s - sim0


def bench_task(name: str, steps: int, repeats: int = 3) -> dict[str, float]:
    """Best-of-``repeats`` steps/s of the bare simulator (its env.step alone) and of our Task
    around it, measured in the same episodes, for each observation code of a driving task
    (alternating, to cancel drift); ``overhead_pct`` is the Task's over the bare simulator with
    the default code. The action sequences and resets are the same for every code, and so
    (tests/envs/test_highway_fast.py) are the episodes."""
    impls = OBSERVATIONS if TASKS[name] == "driving" else ("",)
    tasks = {impl: _TimedTask(make_task(name, impl or None)) for impl in impls}
    best: dict[str, float] = {}
    try:
        act_dim = task_info(name).act_dim
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, act_dim)).astype(np.float32)
        for _ in range(repeats):
            for impl, task in tasks.items():
                tag = f"_{impl.replace('-', '_')}" if impl else ""
                n, t, sim = _steps(task, actions, 0)
                best[f"raw{tag}_steps_per_s"] = max(best.get(f"raw{tag}_steps_per_s", 0.0), n / sim)
                best[f"task{tag}_steps_per_s"] = max(best.get(f"task{tag}_steps_per_s", 0.0), n / t)
    finally:
        for task in tasks.values():
            task.close()
    tag = "_numpy" if TASKS[name] == "driving" else ""
    out = dict(best)
    out["overhead_pct"] = 100.0 * (best[f"raw{tag}_steps_per_s"] / best[f"task{tag}_steps_per_s"] - 1.0)
    if TASKS[name] == "driving":
        out["task_speedup"] = best["task_numpy_steps_per_s"] / best["task_highway_env_steps_per_s"]
    return out


def bench_behaviour(name: str, quality: str, episodes: int) -> dict[str, float]:
    """Task steps/s end to end under a behaviour policy, with each observation code; the same
    episodes (the policy's noise seeded alike)."""
    out: dict[str, float] = {}
    for impl in OBSERVATIONS:
        task = make_task(name, impl)
        agent = make_behaviour(task, quality, 0)
        n, start = 0, time.perf_counter()
        try:
            for i in range(episodes):
                obs = task.reset(episode_seed(0, i))
                agent.reset(obs)
                while True:
                    step = task.step(np.asarray(agent.act(obs), dtype=np.float32))
                    n += 1
                    obs = step.obs
                    if step.terminated or step.truncated:
                        break
        finally:
            task.close()
        out[f"{impl.replace('-', '_')}_steps_per_s"] = n / (time.perf_counter() - start)
        out["steps"] = n
    out["speedup"] = out["numpy_steps_per_s"] / out["highway_env_steps_per_s"]
    return out


def bench_evaluation(episodes: int, data_episodes: int, steps: int) -> dict[str, Any]:
    """Train HiGoC (H = 3, N = 4) and BC briefly on roundabout medium data, then evaluate each:
    wall time of `evaluate` against the simulator's time inside it (the same episodes)."""
    from higoc.config import ExperimentConfig
    from higoc.envs.evaluation import evaluate
    from higoc.pipeline import build_goal_model, build_policy, load_agent

    out: dict[str, Any] = {"episodes": episodes, "train_steps": steps}
    with tempfile.TemporaryDirectory() as tmp:
        ds_path = Path(tmp) / "dataset.npz"
        save_dataset(collect_dataset("roundabout", "medium", data_episodes, 0, 2, behaviour="scripted"), ds_path)
        for algo in ("higoc", "bc"):
            values: dict[str, Any] = {
                "task": "roundabout",
                "quality": "medium",
                "algo": algo,
                "seed": 0,
                "policy": {"steps": steps, "eval_every": 0},
            }
            if algo == "higoc":
                values.update(horizon=3, goal_period=4, goal_model_train={"steps": min(steps, 2000)})
            cfg = ExperimentConfig.model_validate(values)
            gm = Path(tmp) / f"{algo}-gm.pt" if cfg.uses_goal_model else None
            if gm is not None:
                build_goal_model(cfg, ds_path, gm)
            pol = Path(tmp) / f"{algo}-policy.pt"
            build_policy(cfg, ds_path, gm if cfg.policy_reads_goal_model else None, pol)
            agent = load_agent(cfg, gm, pol)
            task = _TimedTask(make_task("roundabout"))
            try:
                res = evaluate(agent, task, episodes, 0, 0.0, 1.0)
            finally:
                task.close()
            sim_s = task.sim_s + task.reset_s  # the bare simulator's own steps and resets
            out[algo] = {
                "env_steps": res.env_steps,
                "eval_s": res.wall_time_s,
                "simulator_s": sim_s,
                "simulator_reset_s": task.reset_s,
                "overhead_pct": 100.0 * (res.wall_time_s / sim_s - 1.0),
                "eval_steps_per_s": res.env_steps / res.wall_time_s,
            }
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="short run (CI smoke)")
    parser.add_argument(
        "--parts",
        default="tasks,behaviour,evaluation,collect",
        help="comma-separated subset of tasks, behaviour, evaluation, collect",
    )
    args = parser.parse_args(argv)
    parts = set(args.parts.split(","))
    torch.set_num_threads(1)
    results: dict[str, Any] = {"small": args.small, "tasks": {}, "behaviour": {}}
    for name, kind in TASKS.items():
        if "tasks" not in parts:
            break
        # the ant's MuJoCo steps are about 10x a point's: fewer of them (bench/ant_bench.py has the rest)
        small, full = {"driving": (300, 2000), "maze": (3000, 50_000), "antmaze": (300, 5000)}[kind]
        steps = small if args.small else full
        res = bench_task(name, steps)
        results["tasks"][name] = res
        if kind == "driving":
            print(
                f"{name:18s} bare highway-env {res['raw_highway_env_steps_per_s']:6.0f}  bare numpy "
                f"{res['raw_numpy_steps_per_s']:6.0f}  task highway-env {res['task_highway_env_steps_per_s']:6.0f}  "
                f"task numpy {res['task_numpy_steps_per_s']:6.0f} steps/s  ({res['task_speedup']:.2f}x, "
                f"wrapper {res['overhead_pct']:5.1f} %)",
                flush=True,
            )
        else:
            print(
                f"{name:18s} bare {res['raw_steps_per_s']:9.0f} steps/s  task {res['task_steps_per_s']:9.0f} "
                f"steps/s  wrapper {res['overhead_pct']:5.1f} %",
                flush=True,
            )
    for name in (n for n, k in TASKS.items() if k == "driving" and "behaviour" in parts):
        res = bench_behaviour(name, "expert", 2 if args.small else 20)
        results["behaviour"][name] = res
        print(
            f"{name:18s} under the expert: highway-env {res['highway_env_steps_per_s']:6.0f}  numpy "
            f"{res['numpy_steps_per_s']:6.0f} steps/s  ({res['speedup']:.2f}x, {res['steps']} steps)",
            flush=True,
        )
    ev = bench_evaluation(*((3, 5, 200) if args.small else (30, 30, 2000))) if "evaluation" in parts else {}
    results["evaluation"] = ev
    for algo in ("higoc", "bc") if ev else ():
        e = ev[algo]
        print(
            f"roundabout eval {algo:5s}: {e['env_steps']} steps in {e['eval_s']:.2f} s, simulator "
            f"{e['simulator_s']:.2f} s (+{e['overhead_pct']:.0f} %), {e['eval_steps_per_s']:.0f} steps/s",
            flush=True,
        )
    if "collect" not in parts:
        print(json.dumps(results))
        return results
    episodes = 5 if args.small else 300
    start = time.perf_counter()
    ds = collect_dataset("roundabout", "expert", episodes=episodes, seed=0, reference_episodes=1, behaviour="scripted")
    collect_s = time.perf_counter() - start
    results["collect_roundabout"] = {
        "episodes": episodes,
        "reference_episodes": 1,
        "seconds": collect_s,
        "transitions": ds.num_transitions,
        "steps_per_s": ds.num_transitions / collect_s,
    }
    print(
        f"collect roundabout expert: {episodes} episodes (+1+1 reference) in {collect_s:.1f} s "
        f"({ds.num_transitions} transitions)",
        flush=True,
    )
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
