"""What the antmaze data costs (docs/antmaze.md): one thread, short runs, the numbers the hours of
the goal-reaching ant's SAC run and of D4RL-sized datasets are estimated from.

- the ant's tasks under uniform random actions: ``ant-goal`` (and the bare Ant-v5 inside it) and
  ``antmaze-umaze`` / ``-medium`` / ``-large``, env steps/s;
- the 2 x 256 actor of the config (examples/behaviour/ant-goal-sac.json), one observation per
  forward pass (what the waypoint follower and the checkpoint evaluations pay per step);
- data collection on antmaze-medium, diverse: the waypoint follower with an untrained 2 x 256
  actor, 1,000-step trajectories (higoc.data.datasets.collect_antmaze_dataset), steps/s;
- SAC on ``ant-goal`` at the config's size (2 x 256, batch 256, one update per env step): env
  steps/s after the warm-up, timed between the warm-up's end and the run's last step;
- the estimates: hours of the config's 1M-step run and of 1M-transition datasets.

    OMP_NUM_THREADS=1 nice -n 15 .venv/bin/python -m bench.ant_bench            # about 5 minutes
    OMP_NUM_THREADS=1 nice -n 15 .venv/bin/python -m bench.ant_bench --small    # about 1 minute

The last line of the output is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from higoc.config import ANT_GOAL_TASK, ExperimentConfig  # noqa: E402
from higoc.envs.tasks import make_task  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "behaviour" / "ant-goal-sac.json"
D4RL_TRANSITIONS = 1_000_000  # D4RL's antmaze datasets: 1M transitions, 1,000-step episodes
TABLE3_DATASETS = 6  # umaze, umaze-diverse, medium-play, medium-diverse, large-play, large-diverse


def machine() -> dict[str, Any]:
    """The CPU, its cores and the load while the bench starts (the numbers are one thread's)."""
    model = platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count() or 0, "load_avg_1min": os.getloadavg()[0]}


def task_steps_per_s(name: str, steps: int) -> dict[str, float]:
    """Env steps/s of a task under uniform random actions (resets excluded); for ant-goal also its
    bare Ant-v5 env.step alone."""
    task = make_task(name)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, task.info.act_dim)).astype(np.float32)
    try:
        task.reset(0)
        t, cpu, episode = 0.0, 0.0, 0
        for a in actions:
            start, start_cpu = time.perf_counter(), time.process_time()
            step = task.step(a)
            t += time.perf_counter() - start
            cpu += time.process_time() - start_cpu
            if step.terminated or step.truncated:
                episode += 1
                task.reset(episode)
        out = {"task_steps_per_s": steps / t, "task_steps_per_cpu_s": steps / cpu}
        if name == ANT_GOAL_TASK:
            env = task.env
            env.reset(seed=0)
            start, start_cpu = time.perf_counter(), time.process_time()
            for a in actions:
                env.step(a)
            out["bare_steps_per_s"] = steps / (time.perf_counter() - start)
            out["bare_steps_per_cpu_s"] = steps / (time.process_time() - start_cpu)
        return out
    finally:
        task.close()


def _actor(obs_dim: int, act_dim: int, hidden: int, layers: int) -> Any:
    import torch

    from higoc.algos.sac import make_sac_nets

    cfg = ExperimentConfig.model_validate(json.loads(EXAMPLE.read_text()))
    assert cfg.data is not None and cfg.data.sac is not None
    settings = cfg.data.sac.model_copy(update={"hidden_dim": hidden, "hidden_layers": layers})
    torch.manual_seed(0)
    return make_sac_nets(obs_dim, act_dim, settings).actor


def actor_forward_per_s(n: int) -> dict[str, float]:
    import torch

    actor = _actor(29, 8, 256, 2)
    x = torch.zeros(1, 29)
    with torch.inference_mode():
        for _ in range(50):
            actor.mean_action(x)
        start, start_cpu = time.perf_counter(), time.process_time()
        for _ in range(n):
            actor.mean_action(x)
    return {"per_s": n / (time.perf_counter() - start), "per_cpu_s": n / (time.process_time() - start_cpu)}


def collection_steps_per_s(trajectories: int) -> dict[str, float]:
    import torch

    from higoc.data.datasets import collect_antmaze_dataset

    actor = _actor(29, 8, 256, 2)

    @torch.inference_mode()
    def policy(obs: np.ndarray) -> np.ndarray:
        return actor.mean_action(torch.as_tensor(obs).unsqueeze(0))[0].numpy()

    start, start_cpu = time.perf_counter(), time.process_time()
    ds = collect_antmaze_dataset("antmaze-medium", "diverse", policy, trajectories, 0)
    seconds, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    n = ds.num_transitions
    return {"transitions": n, "seconds": seconds, "steps_per_s": n / seconds, "steps_per_cpu_s": n / cpu}


def sac_steps_per_s(warmup: int, updates: int, fused: bool = True) -> dict[str, Any]:
    """SAC on ant-goal at the example config's size, ``warmup`` uniform steps then ``updates``
    env steps with one gradient step each; steps/s of the latter. ``fused``: on the update a
    new run takes here (higoc.kernels.sac_update_paths: the fused C update where the CPU has
    AVX2), else on the PyTorch update."""
    from higoc.algos.sac import REFERENCE_PATH, train_sac
    from higoc.kernels import sac_update_paths

    cfg = ExperimentConfig.model_validate(json.loads(EXAMPLE.read_text()))
    assert cfg.data is not None and cfg.data.sac is not None
    total = warmup + updates
    settings = cfg.data.sac.model_copy(
        update={"env_steps": total, "warmup_steps": warmup, "checkpoint_every": total, "checkpoint_episodes": 1}
    )
    stamps: dict[int, tuple[float, float]] = {}

    def on_step(t: int) -> None:
        if t in (warmup, total):
            stamps[t] = (time.perf_counter(), time.process_time())

    run = train_sac(ANT_GOAL_TASK, settings, 0, on_step=on_step, paths=sac_update_paths() if fused else None)
    return {
        "update_path": str(run.get("update_path", REFERENCE_PATH)),
        "warmup_steps": warmup,
        "update_steps": updates,
        "batch_size": settings.batch_size,
        "hidden": f"{settings.hidden_layers}x{settings.hidden_dim}",
        "steps_per_s": updates / (stamps[total][0] - stamps[warmup][0]),
        "steps_per_cpu_s": updates / (stamps[total][1] - stamps[warmup][1]),
    }


def estimates(res: dict[str, Any], rate: str) -> dict[str, float]:
    """Hours of the example config's run and of D4RL-sized datasets at the measured rates:
    ``rate`` "steps_per_s" (wall clock, under the load the bench ran in) or "steps_per_cpu_s"
    (the process's CPU time: a core of this machine to itself)."""
    cfg = ExperimentConfig.model_validate(json.loads(EXAMPLE.read_text()))
    assert cfg.data is not None and cfg.data.sac is not None
    s = cfg.data.sac
    from higoc.envs.ant import EPISODE_STEPS

    task = res["tasks"][ANT_GOAL_TASK][f"task_{rate}"]
    actor = res["actor_forward"]["per_cpu_s" if rate == "steps_per_cpu_s" else "per_s"]
    warm = s.warmup_steps / task
    train = (s.env_steps - s.warmup_steps) / res["sac"][rate]
    # checkpoint evaluations: at step 0 and every checkpoint_every, each checkpoint_episodes
    # episodes of at most EPISODE_STEPS steps, a step costing the task's step and the actor's pass
    eval_rate = 1.0 / (1.0 / task + 1.0 / actor)
    evals = (s.env_steps // s.checkpoint_every + 1) * s.checkpoint_episodes * EPISODE_STEPS / eval_rate
    dataset = D4RL_TRANSITIONS / res["collect"][rate]
    return {
        "sac_run_hours": (warm + train) / 3600,
        "sac_checkpoint_evals_hours_at_most": evals / 3600,
        "d4rl_dataset_hours": dataset / 3600,
        "table3_datasets_hours": TABLE3_DATASETS * dataset / 3600,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="short run (about a minute)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    res: dict[str, Any] = {"small": args.small, "machine": machine(), "tasks": {}}
    m = res["machine"]
    print(f"{m['cpu']}, {m['cores']} cores, load average {m['load_avg_1min']:.1f}; one thread", flush=True)
    steps = 1000 if args.small else 5000
    for name in (ANT_GOAL_TASK, "antmaze-umaze", "antmaze-medium", "antmaze-large"):
        r = res["tasks"][name] = task_steps_per_s(name, steps)
        print(
            f"{name:16s} random actions {r['task_steps_per_s']:7.0f} steps/s ({r['task_steps_per_cpu_s']:.0f} a CPU s)"
        )
    r = res["tasks"][ANT_GOAL_TASK]
    print(f"{'':16s} bare Ant-v5     {r['bare_steps_per_s']:7.0f} steps/s ({r['bare_steps_per_cpu_s']:.0f} a CPU s)")
    r = res["actor_forward"] = actor_forward_per_s(2000 if args.small else 10_000)
    print(f"2x256 actor, one observation: {r['per_s']:.0f} passes/s ({r['per_cpu_s']:.0f} a CPU s)")
    r = res["collect"] = collection_steps_per_s(1 if args.small else 3)
    print(f"collect antmaze-medium diverse: {r['steps_per_s']:.0f} steps/s ({r['steps_per_cpu_s']:.0f} a CPU s)")
    sizes = (300, 300) if args.small else (1000, 2000)
    r = res["sac"] = sac_steps_per_s(*sizes)
    res["sac_reference"] = sac_steps_per_s(*sizes, fused=False)
    for r in (res["sac"], res["sac_reference"]):
        print(
            f"SAC on ant-goal ({r['hidden']}, batch {r['batch_size']}, {r['update_path']}): "
            f"{r['steps_per_s']:.1f} env steps/s ({r['steps_per_cpu_s']:.1f} a CPU s)"
        )
    res["estimates"] = {"wall": estimates(res, "steps_per_s"), "cpu": estimates(res, "steps_per_cpu_s")}
    for label, e in (("under this load", res["estimates"]["wall"]), ("on a core of its own", res["estimates"]["cpu"])):
        print(
            f"{label}: the config's run {e['sac_run_hours']:.1f} h (+ at most "
            f"{e['sac_checkpoint_evals_hours_at_most']:.2f} h of checkpoint evaluations); a 1M-transition "
            f"dataset {e['d4rl_dataset_hours']:.2f} h, Table III's six {e['table3_datasets_hours']:.1f} h"
        )
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
