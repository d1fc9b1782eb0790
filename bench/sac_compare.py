"""Our SAC behaviour run against stable-baselines3's SAC, env steps per second, in one script run
(issue 32, item 2).

    /tmp/sb3venv/bin/python -m bench.sac_compare [--task roundabout] [--steps 3000] [--rounds 2]

SB3 is no dependency of the project: run this with a virtualenv that has both, e.g.

    python3 -m venv /tmp/sb3venv && /tmp/sb3venv/bin/pip install torch==2.13.0 \\
        && /tmp/sb3venv/bin/pip install stable-baselines3 -e .

Both sides train on the same task (ours through ``train_sac``; SB3's through ``TaskEnv``, the
task as a gymnasium env whose episodes reset with the seeds our run uses) with equal networks
and settings: the standard SAC preset's actor and twin critics (2 x 128), lr 3e-4, batch 256, one
update per env step after the same warm-up of uniform actions, discount 0.99, tau 0.005, the
temperature tuned from 1 towards entropy -act_dim, a replay buffer that holds every step. One
thread (``--threads``). The two sides take turns, ``--rounds`` times, so that a burst of load on
the shared cores hits both; each side's best round is its figure. Ours is timed from its
step-0 checkpoint to its last (the training loop and one final evaluation episode), SB3's over
``learn``. Each rate is also given per CPU second, the work per step, which load from other
processes barely changes. Prints one line per round and, last, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
import torch

from higoc.algos.sac import CurvePoint, train_sac, train_seed
from higoc.config import SACSettings
from higoc.config.presets import SAC_PRESETS
from higoc.envs.tasks import make_task


def settings(steps: int, warmup: int) -> SACSettings:
    std = SAC_PRESETS["standard"]
    return SACSettings(
        env_steps=steps,
        warmup_steps=warmup,
        hidden_dim=std["hidden_dim"],
        checkpoint_every=steps,
        checkpoint_episodes=1,
    )


def ours(task: str, s: SACSettings, seed: int) -> dict[str, float]:
    marks: list[tuple[float, float]] = []

    def on_point(point: CurvePoint) -> None:
        marks.append((time.perf_counter(), time.process_time()))

    train_sac(task, s, seed, on_point=on_point)
    (w0, c0), (w1, c1) = marks[0], marks[-1]
    return {"steps_per_s": s.env_steps / (w1 - w0), "steps_per_cpu_s": s.env_steps / (c1 - c0)}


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
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    s = settings(args.steps, args.warmup)
    best: dict[str, dict[str, float]] = {}
    for r in range(args.rounds):
        for name, run in (("ours", ours), ("sb3", sb3)):
            res = run(args.task, s, args.seed)
            print(f"round {r} {name}: {res['steps_per_s']:.1f} env steps/s, {res['steps_per_cpu_s']:.1f} per CPU s")
            for k, v in res.items():
                best.setdefault(name, {})[k] = max(best.get(name, {}).get(k, 0.0), v)
    summary = {
        "task": args.task,
        "env_steps": args.steps,
        "warmup_steps": args.warmup,
        "hidden": [s.hidden_dim] * s.hidden_layers,
        "threads": args.threads,
        "ours_steps_per_s": round(best["ours"]["steps_per_s"], 1),
        "sb3_steps_per_s": round(best["sb3"]["steps_per_s"], 1),
        "ours_steps_per_cpu_s": round(best["ours"]["steps_per_cpu_s"], 1),
        "sb3_steps_per_cpu_s": round(best["sb3"]["steps_per_cpu_s"], 1),
        "speedup": round(best["ours"]["steps_per_s"] / best["sb3"]["steps_per_s"], 2),
        "speedup_cpu": round(best["ours"]["steps_per_cpu_s"] / best["sb3"]["steps_per_cpu_s"], 2),
        "torch": torch.__version__,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
