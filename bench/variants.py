"""What the learner-variant measurements (bench.higoc_low_level, bench.iris_value) share: their
command line, the small-budget maze config each variant trains under, and the summary over seeds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from higoc.config import ExperimentConfig


def parser(doc: str, behaviour: str, data_episodes: int, workdir: str) -> argparse.ArgumentParser:
    """The shared options, with the defaults each measurement was run at."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--task", default="pointmaze-umaze")
    ap.add_argument("--quality", default="expert")
    ap.add_argument("--behaviour", default=behaviour, help="data.behaviour (mazes: scripted, diverse, play)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--data-episodes", type=int, default=data_episodes)
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes")
    ap.add_argument("--workdir", type=Path, default=Path(workdir))
    return ap


def small_config(args: argparse.Namespace, algo: str, seed: int, **policy: Any) -> ExperimentConfig:
    """The smoke preset at the measurement's budget: 2x64 networks, a 2-latent goal model, a
    64-sample planner; ``policy`` sets the variant's knob (low_level, iris_value)."""
    return ExperimentConfig.model_validate(
        {
            "task": args.task,
            "algo": algo,
            "quality": args.quality,
            "preset": "smoke",
            "seed": seed,
            "data": {"episodes": args.data_episodes, "reference_episodes": 10, "behaviour": args.behaviour},
            "goal_model_train": {"steps": 1000, "hidden_dim": 64, "latent_dim": 2, "batch_size": 128},
            "policy": {
                "steps": args.steps,
                "hidden_dim": 64,
                "hidden_layers": 2,
                "batch_size": 128,
                "metrics_every": 500,
                **policy,
            },
            "planner": {"population": 64, "elites": 8, "iterations": 3},
            "evaluation": {"episodes": args.episodes},
        }
    )


def print_summaries(runs: list[dict[str, Any]], knob: str, variants: tuple[str, ...], fields: tuple[str, ...]) -> None:
    """One JSON line per variant: mean ± sample std over its seeds of each field."""
    for variant in variants:
        mine = [r for r in runs if r[knob] == variant]
        summary: dict[str, Any] = {knob: variant, "seeds": len(mine)}
        for k in fields:
            xs = np.array([r[k] for r in mine], dtype=np.float64)
            summary[k] = f"{xs.mean():.2f} ± {xs.std(ddof=1) if len(xs) > 1 else 0.0:.2f}"
        print(json.dumps(summary, ensure_ascii=False), flush=True)
