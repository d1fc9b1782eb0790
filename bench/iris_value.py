"""IRIS with its two task values side by side (policy.iris_value cql | bcq): a measurement of
the learners at a small budget, not a speed figure (docs/baselines.md, "IRIS's task value").

    .venv/bin/python -m bench.iris_value [--task pointmaze-umaze] [--quality expert]
        [--behaviour scripted] [--seeds 0 1] [--steps 2000] [--data-episodes 50] [--episodes 20]
        [--workdir var/iris_value]

Each seed trains one dataset and goal model, then IRIS with each value on them (same GCBC
budget), and evaluates the agent. Besides the evaluation it reports how well each value ranks
the dataset's states of successful episodes by the steps left to the goal (Spearman's rho of
V(s) against -steps to go; 1 is a perfect ranking), the quantity IRIS's proposer relies on
(undirected data, whose episodes never end at the task's goal, has none: NaN).
Prints one JSON object per run, then the mean and std over seeds per value.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
import torch

from bench.variants import parser, print_summaries, small_config


def _rank(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    from higoc import pipeline
    from higoc.data.datasets import load_dataset
    from higoc.planning.agents import bcq_task_value, cql_task_value

    args = parser(__doc__, behaviour="scripted", data_episodes=50, workdir="var/iris_value").parse_args(argv)
    torch.set_num_threads(1)
    runs: list[dict[str, Any]] = []
    for seed in args.seeds:
        for value in ("cql", "bcq"):
            cfg = small_config(args, "iris", seed, iris_value=value)
            t0 = time.perf_counter()
            res = pipeline.run_local(cfg, args.workdir, progress=False)
            ds = load_dataset(args.workdir / f"dataset-{cfg.dataset_key()}.npz")
            pol = pipeline.load_policy(args.workdir / f"policy-{cfg.policy_key()}.pt")
            assert cfg.policy is not None
            s = cfg.policy
            v_fn = (
                bcq_task_value(pol.bcq, s.bcq_samples, s.bcq_lambda) if pol.bcq is not None else cql_task_value(pol.cql)  # type: ignore[arg-type]
            )
            with torch.inference_mode():
                v = v_fn(torch.as_tensor(ds.observations), torch.Generator().manual_seed(0)).numpy()
            starts = ds.episode_starts
            togo = np.concatenate([np.arange(b - a, 0, -1) for a, b in zip(starts[:-1], starts[1:], strict=True)])
            ok = np.concatenate(
                [np.full(b - a, bool(ds.terminals[b - 1])) for a, b in zip(starts[:-1], starts[1:], strict=True)]
            )
            rho = float(np.corrcoef(_rank(v[ok]), _rank(-togo[ok]))[0, 1]) if ok.sum() > 1 else float("nan")
            run = {
                "iris_value": value,
                "seed": seed,
                "normalized_score": round(float(res["normalized_score"]), 1),
                "success_rate": float(res["success_rate"]),
                "value_rank_rho": round(rho, 3),
                "value_mean": round(float(v.mean()), 2),
                "policy_s": res["stage_times_s"].get("policy"),
                "wall_s": round(time.perf_counter() - t0, 1),
            }
            print(json.dumps(run), flush=True)
            runs.append(run)
    print_summaries(runs, "iris_value", ("cql", "bcq"), ("normalized_score", "success_rate", "value_rank_rho"))
    return runs


if __name__ == "__main__":
    main()
