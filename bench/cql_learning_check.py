"""Learning unchanged by bf16: flat CQL's normalized score on a roundabout dataset, bf16 against
fp32 over several seeds (issue 6, goal 1). Real training and evaluation, not a speed figure.

    .venv/bin/python -m bench.cql_learning_check [--seeds 3] [--steps 3000] [--episodes 60]
        [--eval-episodes 20] [--quality expert] [--threads 2] [--small]

One dataset (collected once and kept under var/bench/, reused by later runs), then for each
seed a policy in float32 and one in bfloat16 through the same pipeline a worker runs
(higoc.pipeline.build_policy and run_evaluation, standard preset otherwise). The check passes
when |mean_bf16 - mean_fp32| <= std_fp32 (one standard deviation over seeds, as the paper's
tables report). Prints one line per run and, last, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
WORKDIR = ROOT / "var" / "bench" / "cql_learning_check"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3000, help="gradient steps per policy")
    ap.add_argument("--episodes", type=int, default=60, help="dataset episodes")
    ap.add_argument(
        "--reference-episodes",
        type=int,
        default=20,
        help="random and expert episodes for the normalized score's reference returns",
    )
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--quality", default="expert", choices=("expert", "medium"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--small", action="store_true", help="seconds: checks the script, proves nothing")
    ap.add_argument("--workdir", type=Path, default=WORKDIR)
    args = ap.parse_args(argv)
    if args.small:
        args.seeds, args.steps, args.episodes, args.reference_episodes, args.eval_episodes = 2, 20, 3, 2, 2

    import torch

    from higoc.config import ExperimentConfig
    from higoc.pipeline import build_dataset, build_policy, run_evaluation

    torch.set_num_threads(args.threads)
    workdir = args.workdir / ("small" if args.small else "full")
    workdir.mkdir(parents=True, exist_ok=True)

    def config(seed: int, dtype: str) -> ExperimentConfig:
        return ExperimentConfig(
            task="roundabout",
            quality=args.quality,
            algo="cql",
            preset="standard",
            seed=seed,
            data={"episodes": args.episodes, "reference_episodes": args.reference_episodes},
            policy={"steps": args.steps, "compute_dtype": dtype, "metrics_every": max(1, args.steps)},
            evaluation={"episodes": args.eval_episodes},
        )

    base = config(0, "float32")
    dataset_path = workdir / f"dataset-{base.dataset_key()}.npz"
    t0 = time.perf_counter()
    if not dataset_path.exists():
        meta = build_dataset(base, dataset_path)
        print(
            f"dataset: {args.episodes} {args.quality} episodes in {time.perf_counter() - t0:.0f} s "
            f"(random {meta.get('random_return')}, expert {meta.get('expert_return')})",
            file=sys.stderr,
        )
    else:
        print(f"dataset: reusing {dataset_path}", file=sys.stderr)

    runs: list[dict[str, Any]] = []
    scores: dict[str, list[float]] = {"float32": [], "bfloat16": []}
    for seed in range(args.seeds):
        for dtype in ("float32", "bfloat16"):
            cfg = config(seed, dtype)
            policy_path = workdir / f"policy-{cfg.policy_key()}.pt"
            start = time.perf_counter()
            build_policy(cfg, dataset_path, None, policy_path)
            train_s = time.perf_counter() - start
            result = run_evaluation(cfg, dataset_path, None, policy_path)
            score = float(result["normalized_score"])
            scores[dtype].append(score)
            runs.append(
                {
                    "seed": seed,
                    "dtype": dtype,
                    "normalized_score": round(score, 2),
                    "collision_rate": result.get("collision_rate"),
                    "train_s": round(train_s, 1),
                    "steps_per_s": round(args.steps / train_s, 1),
                }
            )
            print(
                f"seed {seed} {dtype}: normalized score {score:.1f}, collision rate "
                f"{result.get('collision_rate')}, {args.steps} steps in {train_s:.0f} s",
                file=sys.stderr,
            )

    def stats(xs: list[float]) -> tuple[float, float]:
        return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)

    m32, s32 = stats(scores["float32"])
    m16, s16 = stats(scores["bfloat16"])
    out: dict[str, Any] = {
        "task": "roundabout",
        "quality": args.quality,
        "algo": "cql",
        "seeds": args.seeds,
        "steps": args.steps,
        "dataset_episodes": args.episodes,
        "eval_episodes": args.eval_episodes,
        "threads": args.threads,
        "small": args.small,
        "hidden": f"{base.policy.hidden_layers}x{base.policy.hidden_dim}" if base.policy else None,
        "fp32_score_mean": round(m32, 2),
        "fp32_score_std": round(s32, 2),
        "bf16_score_mean": round(m16, 2),
        "bf16_score_std": round(s16, 2),
        "bf16_within_one_std": abs(m16 - m32) <= s32,
        "runs": runs,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(
        f"fp32 {m32:.1f} ± {s32:.1f}, bf16 {m16:.1f} ± {s16:.1f}: "
        f"{'within' if out['bf16_within_one_std'] else 'NOT within'} one std of fp32",
        file=sys.stderr,
    )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
