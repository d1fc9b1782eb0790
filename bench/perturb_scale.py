"""How far the goal perturbation (paper 4.B.2) moves a goal, against how far a segment moves
the state: a measurement of one trained goal model, not a speed figure (docs/findings.md).

    .venv/bin/python -m bench.perturb_scale --dataset D.npz --goal-model G.pt [--task roundabout]
        [--goal-period 4] [--perturb-scale 1.0] [--pairs 4096]

Distances are the task's weighted metric d(s, g) over (s_t, s_{t+N}) pairs of the dataset:
the segment itself d(c, g), the CVAE's reconstruction d(g, D(c, E(g | c))), and the perturbed
goal d(g, g'), g' = D(c, E(g | c) + eps), eps ~ N(0, sigma_p^2 I). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from higoc.algos.goal_models import goal_model_loss
    from higoc.config import HIERARCHICAL_DEFAULTS
    from higoc.data.datasets import load_dataset
    from higoc.data.sampler import TransitionSampler
    from higoc.envs.tasks import task_info, weighted_distance
    from higoc.pipeline import load_goal_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--goal-model", type=Path, required=True)
    ap.add_argument("--task", default="roundabout")
    ap.add_argument("--goal-period", type=int, default=4)
    ap.add_argument(
        "--perturb-scale",
        type=float,
        default=HIERARCHICAL_DEFAULTS["perturb_scale"],
        help="sigma_p, the config's perturb_scale (default: the config's)",
    )
    ap.add_argument("--pairs", type=int, default=4096)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ds = load_dataset(args.dataset)
    gm = load_goal_model(args.goal_model)
    info = task_info(args.task)
    pairs = TransitionSampler(ds, args.goal_period).sample_goal_pairs(args.pairs, np.random.default_rng(0))
    c, g = pairs.contexts, pairs.goals
    w = np.asarray(info.distance_weights, dtype=np.float32)

    def d(s: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return weighted_distance(s, goal, w)

    g_perturbed = gm.perturb(g, c, np.random.default_rng(1), scale=args.perturb_scale)
    with torch.no_grad():
        c_t, g_t = torch.as_tensor(c), torch.as_tensor(g)
        mu, _ = gm.encode(g_t, c_t)
        recon = gm.decode(c_t, mu).numpy()
        _, terms = goal_model_loss(gm, gm.normalizer(c_t), gm.normalizer(g_t), 1.0, torch.Generator().manual_seed(0))
    out = {
        "pairs": int(len(g)),
        "perturb_scale": args.perturb_scale,
        "segment_median": float(np.median(d(c, g))),
        "reconstruction_median": float(np.median(d(g, recon))),
        "perturbed_median": float(np.median(d(g, g_perturbed))),
        "perturbed_p90": float(np.percentile(d(g, g_perturbed), 90)),
        "kl_mean": float(terms["goal_model/kl"]),
        "encoder_mean_std": float(mu.std(0).mean()),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
