"""HiGoC with its two low-level learners side by side (policy.low_level cql | iql): a measurement
of the learners at a small budget, not a speed figure (docs/baselines.md, "HiGoC's low level").

    .venv/bin/python -m bench.higoc_low_level [--task pointmaze-umaze] [--quality expert]
        [--behaviour diverse] [--seeds 0 1] [--steps 2000] [--data-episodes 20] [--episodes 20]
        [--workdir var/higoc_low_level]

Each seed trains one dataset and goal model, then HiGoC with each low level on them (same
budget, same relabelled batches), and evaluates the planner's agent. Besides the evaluation it
reports how the planner's value V(s, g) at k = N orders goals: over 512 dataset states s_t (fixed
draw), the share where V(s_t, s_{t+N}) > V(s_t, s_{t+40}) (a goal N steps ahead above one 40
ahead) and the mean gap between them in each value's own units.
Prints one JSON object per run, then the mean and std over seeds per low level.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
import torch

from bench.variants import parser, print_summaries, small_config

FAR = 40  # steps ahead of the "far" goal


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    from higoc import pipeline
    from higoc.data.datasets import load_dataset
    from higoc.planning.agents import goal_value_fn

    args = parser(__doc__, behaviour="diverse", data_episodes=20, workdir="var/higoc_low_level").parse_args(argv)
    torch.set_num_threads(1)
    runs: list[dict[str, Any]] = []
    for seed in args.seeds:
        for low in ("cql", "iql"):
            cfg = small_config(args, "higoc", seed, low_level=low)
            assert cfg.goal_period is not None and cfg.policy is not None
            t0 = time.perf_counter()
            res = pipeline.run_local(cfg, args.workdir, progress=False)
            ds = load_dataset(args.workdir / f"dataset-{cfg.dataset_key()}.npz")
            pol = pipeline.load_policy(args.workdir / f"policy-{cfg.policy_key()}.pt")
            gm = pipeline.load_goal_model(args.workdir / f"goal_model-{cfg.goal_model_key()}.pt")
            nets = pol.iql if low == "iql" else pol.cql
            assert nets is not None
            value = goal_value_fn(nets, gm, cfg.goal_period)
            starts = ds.episode_starts
            t = np.concatenate([np.arange(a, b - FAR) for a, b in zip(starts[:-1], starts[1:], strict=True)])
            t = np.random.default_rng(0).choice(t, min(512, len(t)), replace=False)
            with torch.inference_mode():
                s_n = gm.normalizer(torch.as_tensor(ds.observations[t]))
                near = value(s_n, gm.normalizer(torch.as_tensor(ds.observations[t + cfg.goal_period]))).numpy()
                far = value(s_n, gm.normalizer(torch.as_tensor(ds.observations[t + FAR]))).numpy()
            run = {
                "low_level": low,
                "seed": seed,
                "normalized_score": round(float(res["normalized_score"]), 1),
                "success_rate": float(res["success_rate"]),
                "near_above_far": round(float((near > far).mean()), 3),
                "near_minus_far": round(float(near.mean() - far.mean()), 3),
                "policy_s": res["stage_times_s"].get("policy"),
                "evaluation_s": res["stage_times_s"].get("evaluation"),
                "wall_s": round(time.perf_counter() - t0, 1),
            }
            print(json.dumps(run), flush=True)
            runs.append(run)
    print_summaries(
        runs, "low_level", ("cql", "iql"), ("normalized_score", "success_rate", "near_above_far", "policy_s")
    )
    return runs


if __name__ == "__main__":
    main()
