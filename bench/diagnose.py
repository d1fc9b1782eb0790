"""Where a driving policy's score goes: train one config's policy (the pipeline's own stages)
and roll it out, reporting per episode what the normalized score hides: length, collisions,
steps off the road, mean speed, success. The measurements of docs/results.md, "Diagnosis".

    .venv/bin/python -m bench.diagnose --dataset D.npz --algo cql --steps 10000 --seed 0
        [--set policy.backup_entropy=true] [--episodes 40] [--behaviour medium]

--behaviour Q rolls out the task's behaviour policy of quality Q instead of training anything.
Prints one line of figures, then one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch


def rollout(agent: Any, task: Any, episodes: int, seed: int) -> dict[str, float]:
    """Mean return, length, collision and success rates, off-road steps and speed."""
    from higoc.envs.evaluation import episode_seed

    rows = []
    for i in range(episodes):
        obs = task.reset(episode_seed(seed, i))
        agent.reset(obs)
        ret, off, speeds = 0.0, 0, []
        while True:
            step = task.step(np.asarray(agent.act(obs), dtype=np.float32))
            ret += step.reward
            obs = step.obs
            ego = task.env.vehicle
            off += int(not ego.on_road)
            speeds.append(float(ego.speed))
            if step.terminated or step.truncated:
                break
        rows.append((ret, len(speeds), step.crashed, step.success, off, float(np.mean(speeds))))
    a = np.asarray(rows, dtype=np.float64)
    return {
        "mean_return": float(a[:, 0].mean()),
        "return_se": float(a[:, 0].std(ddof=1) / np.sqrt(len(a))),
        "length": float(a[:, 1].mean()),
        "collision_rate": float(a[:, 2].mean()),
        "success_rate": float(a[:, 3].mean()),
        "offroad_steps": float(a[:, 4].mean()),
        "speed": float(a[:, 5].mean()),
        "episodes": episodes,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from higoc.config import ExperimentConfig, set_dotted
    from higoc.data.datasets import load_dataset
    from higoc.envs.behaviour import make_behaviour
    from higoc.envs.tasks import make_task
    from higoc.pipeline import build_goal_model, build_policy, load_agent

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--algo", default="cql")
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON")
    ap.add_argument("--behaviour", default=None, help="roll out this behaviour quality instead")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    meta = load_dataset(args.dataset).meta
    task = make_task(meta.task)
    out: dict[str, Any] = {"dataset": str(args.dataset), "seed": args.seed}
    t0 = time.perf_counter()
    if args.behaviour:
        out.update(
            what=f"behaviour {args.behaviour}",
            **rollout(make_behaviour(task, args.behaviour, args.seed), task, args.episodes, args.seed),
        )
    else:
        values: dict[str, Any] = {
            "task": meta.task,
            "quality": meta.quality,
            "algo": args.algo,
            "seed": args.seed,
            "policy": {"steps": args.steps},
        }
        for item in args.set:
            field, _, raw = item.partition("=")
            set_dotted(values, field, json.loads(raw))
        cfg = ExperimentConfig.model_validate(values)
        with tempfile.TemporaryDirectory() as tmp:
            gm = Path(tmp) / "goal_model.pt" if cfg.uses_goal_model else None
            if gm is not None:
                build_goal_model(cfg, args.dataset, gm)
            pol = Path(tmp) / "policy.pt"
            build_policy(cfg, args.dataset, gm if cfg.policy_reads_goal_model else None, pol)
            out["train_s"] = round(time.perf_counter() - t0, 3)
            agent = load_agent(cfg, gm, pol)
            out.update(
                what=f"{args.algo} {args.steps} steps {' '.join(args.set)}".strip(),
                **rollout(agent, task, args.episodes, args.seed),
            )
    task.close()
    span = meta.expert_return - meta.random_return
    out["normalized_score"] = 100.0 * (out["mean_return"] - meta.random_return) / span
    print(
        f"{out['what']:50s} NS {out['normalized_score']:6.1f}  return {out['mean_return']:6.1f} "
        f"± {out['return_se']:4.1f}  length {out['length']:6.1f}  collisions {out['collision_rate']:.2f}  "
        f"success {out['success_rate']:.2f}  off-road steps {out['offroad_steps']:5.1f}  speed {out['speed']:5.2f}"
    )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
