"""Our SAC behaviour run against stable-baselines3's SAC, env steps per second, in one script run
(issue 32, item 2): ours on the fused update (higoc.kernels.sac_fp32, what a run takes where the
CPU has AVX2+FMA), ours on the PyTorch update (SACTrainer's reference) and SB3.

    /tmp/sb3venv/bin/python -m bench.sac_compare [--task roundabout] [--steps 3000] [--rounds 2]
        [--sides fused,pytorch,sb3] [--learner 200]

SB3 is no dependency of the project: run this with a virtualenv that has both, e.g.

    python3 -m venv /tmp/sb3venv && /tmp/sb3venv/bin/pip install torch==2.13.0 \\
        && /tmp/sb3venv/bin/pip install stable-baselines3==2.9.2 && /tmp/sb3venv/bin/pip install -e .

(``--sides fused,pytorch`` runs without SB3, in the project's own environment.)

Both sides train on the same task (ours through ``train_sac``; SB3's through ``TaskEnv``, the
task as a gymnasium env whose episodes reset with the seeds our run uses) with equal networks
and settings: the standard SAC preset's actor and twin critics (2 x 128), lr 3e-4, batch 256, one
update per env step after the same warm-up of uniform actions, discount 0.99, tau 0.005, the
temperature tuned from 1 towards entropy -act_dim, a replay buffer that holds every step. One
thread (``--threads``). The two sides take turns, ``--rounds`` times, so that a burst of load on
the shared cores hits both; each side's best round is its figure. Ours is timed from its
step-0 checkpoint to its last (the training loop and one final evaluation episode), SB3's over
``learn``. Each rate is also given per CPU second, the work per step, which load from other
processes barely changes. With ``--learner N``, first the learner alone: CPU ms per update of
the two update paths in turns (N updates a round, synthetic batches of the task's shapes, the
run's settings). Prints one line per round and, last, one JSON object (with the CPU kind, the
fused build and the load average before and after).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time
from typing import Any

import numpy as np
import torch

from higoc import kernels
from higoc.algos.cql import TrainBatch
from higoc.algos.sac import CurvePoint, SACTrainer, UpdatePaths, make_sac_nets, train_sac, train_seed
from higoc.config import SACSettings
from higoc.config.presets import SAC_PRESETS
from higoc.envs.tasks import make_task
from higoc.kernels import sac_fp32


def settings(steps: int, warmup: int) -> SACSettings:
    std = SAC_PRESETS["standard"]
    return SACSettings(
        env_steps=steps,
        warmup_steps=warmup,
        hidden_dim=std["hidden_dim"],
        checkpoint_every=steps,
        checkpoint_episodes=1,
    )


def ours(task: str, s: SACSettings, seed: int, paths: UpdatePaths | None) -> dict[str, float]:
    marks: list[tuple[float, float]] = []

    def on_point(point: CurvePoint) -> None:
        marks.append((time.perf_counter(), time.process_time()))

    run = train_sac(task, s, seed, on_point=on_point, paths=paths)
    want = "float32, fused sac" if paths is not None else "float32, pytorch"
    assert run["update_path"].startswith(want), run["update_path"]
    (w0, c0), (w1, c1) = marks[0], marks[-1]
    return {"steps_per_s": s.env_steps / (w1 - w0), "steps_per_cpu_s": s.env_steps / (c1 - c0)}


def learner_ms(task: str, s: SACSettings, updates: int, rounds: int) -> dict[str, float]:
    """CPU ms per update of each path, best round: the same learner and batches, in turns."""
    info = make_task(task).info
    torch.manual_seed(0)
    nets = make_sac_nets(info.obs_dim, info.act_dim, s)
    rng = np.random.default_rng(0)
    b = s.batch_size
    batches = [
        TrainBatch.from_numpy(
            rng.uniform(-1, 1, (b, info.obs_dim)),
            rng.uniform(-1, 1, (b, info.act_dim)),
            rng.uniform(-1, 1, (b, info.obs_dim)),
            rng.normal(size=b),
            (rng.uniform(size=b) < 0.02).astype(np.float32),
        )
        for _ in range(8)
    ]
    ref = SACTrainer(nets, s, torch.Generator().manual_seed(0))
    fused = SACTrainer(copy.deepcopy(nets), s, torch.Generator().manual_seed(0))
    paths = kernels.sac_update_paths()
    path = paths.choose(nets.spec, s)
    assert path is not None, sac_fp32.why_not()
    fused.use_path(path, paths)
    best: dict[str, float] = {}
    for r in range(rounds):
        for name, tr in (("pytorch", ref), ("fused", fused)):
            for i in range(5):
                tr.update(batches[i % 8], i)
            c0 = time.process_time()
            for i in range(updates):
                tr.update(batches[i % 8], i)
            ms = (time.process_time() - c0) / updates * 1e3
            print(f"round {r} learner {name}: {ms:.2f} CPU ms an update")
            best[name] = min(best.get(name, float("inf")), ms)
    return best


def task_env(task: str, seed: int) -> Any:
    """The task as a gymnasium env; episode j resets with ``train_seed(seed, j)``, as our run's."""
    import gymnasium as gym

    class TaskEnv(gym.Env[np.ndarray, np.ndarray]):
        def __init__(self) -> None:
            self.task = make_task(task)
            info = self.task.info
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (info.obs_dim,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (info.act_dim,), np.float32)
            self.episode = 0

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
            super().reset(seed=seed)
            obs = self.task.reset(train_seed(seed_, self.episode))
            self.episode += 1
            return obs, {}

        def step(self, action: np.ndarray) -> Any:
            st = self.task.step(np.asarray(action, dtype=np.float32))
            return st.obs, st.reward, st.terminated, st.truncated, {"crashed": st.crashed}

        def close(self) -> None:
            self.task.close()

    seed_ = seed
    return TaskEnv()


def sb3(task: str, s: SACSettings, seed: int) -> dict[str, float]:
    from stable_baselines3 import SAC

    env = task_env(task, seed)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=s.lr,
        buffer_size=s.env_steps,
        learning_starts=s.warmup_steps,
        batch_size=s.batch_size,
        tau=s.tau,
        gamma=s.discount,
        train_freq=1,
        gradient_steps=s.updates_per_step,
        ent_coef=f"auto_{s.initial_temperature}",
        target_entropy="auto",
        policy_kwargs={"net_arch": [s.hidden_dim] * s.hidden_layers},
        device="cpu",
        seed=seed,
        verbose=0,
    )
    w0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=s.env_steps)
    w1, c1 = time.perf_counter(), time.process_time()
    env.close()
    return {"steps_per_s": s.env_steps / (w1 - w0), "steps_per_cpu_s": s.env_steps / (c1 - c0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="roundabout")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sides", default="fused,pytorch,sb3", help="which runs take turns: fused, pytorch, sb3")
    ap.add_argument("--learner", type=int, default=0, help="updates a round of the learner alone first (0: none)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    s = settings(args.steps, args.warmup)
    load_before = os.getloadavg()
    summary: dict[str, Any] = {
        "task": args.task,
        "env_steps": args.steps,
        "warmup_steps": args.warmup,
        "hidden": [s.hidden_dim] * s.hidden_layers,
        "threads": args.threads,
        "cpu_kind": kernels.cpu_kind(),
        "fused_build": sac_fp32.variant(),
    }
    if args.learner:
        ms = learner_ms(args.task, s, args.learner, args.rounds)
        summary["learner_cpu_ms"] = {k: round(v, 2) for k, v in ms.items()}
    sides = {
        "fused": lambda: ours(args.task, s, args.seed, kernels.sac_update_paths()),
        "pytorch": lambda: ours(args.task, s, args.seed, None),
        "sb3": lambda: sb3(args.task, s, args.seed),
    }
    names = [n for n in args.sides.split(",") if n]
    best: dict[str, dict[str, float]] = {}
    for r in range(args.rounds):
        for name in names:
            res = sides[name]()
            print(f"round {r} {name}: {res['steps_per_s']:.1f} env steps/s, {res['steps_per_cpu_s']:.1f} per CPU s")
            for k, v in res.items():
                best.setdefault(name, {})[k] = max(best.get(name, {}).get(k, 0.0), v)
    for name in names:
        summary[f"{name}_steps_per_s"] = round(best[name]["steps_per_s"], 1)
        summary[f"{name}_steps_per_cpu_s"] = round(best[name]["steps_per_cpu_s"], 1)
    if "sb3" in best:
        for name in (n for n in names if n != "sb3"):
            summary[f"{name}_over_sb3"] = round(best[name]["steps_per_s"] / best["sb3"]["steps_per_s"], 2)
            summary[f"{name}_over_sb3_cpu"] = round(best[name]["steps_per_cpu_s"] / best["sb3"]["steps_per_cpu_s"], 2)
    summary["load_average"] = [round(v, 2) for v in (*load_before, *os.getloadavg())]
    summary["torch"] = torch.__version__
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
