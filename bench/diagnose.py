"""Where a driving policy's score goes: train one config's policy (the pipeline's own stages)
and roll it out, reporting per episode what the normalized score hides: length, collisions,
steps off the road, mean speed, success. The measurements of docs/results-scripted.md, "Diagnosis".

    .venv/bin/python -m bench.diagnose --dataset D.npz --algo cql --steps 10000 --seed 0
        [--set policy.backup_entropy=true] [--episodes 40] [--behaviour medium]

--behaviour Q rolls out the task's behaviour policy of quality Q instead of training anything;
--run ID rolls out the policy a stored run trained (the service at --url, its artifacts
under --artifacts), without training. Prints one line of figures, then one JSON object on
the last line. Crashes are split into collisions with a vehicle and leaving the road (the
ego's centre 1 m past its lane's edge, higoc.envs.driving.OFF_ROAD_MARGIN), with the mean step
at which each happened.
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


def rollout(agent: Any, task: Any, episodes: int, seed: int) -> dict[str, float | None]:
    """Mean return, length, collision and success rates, off-road steps and speed."""
    from higoc.envs.driving import OFF_ROAD_MARGIN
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
        hit = bool(step.crashed and ego.crashed)  # a vehicle; otherwise the road was left
        left = bool(step.crashed and not hit)
        # a real departure has no lane of the whole network within the margin of the ego (0
        # since the driving tasks judge by position against every lane, higoc.envs.driving.off_road)
        near_a_lane = left and any(
            lane.on_lane(ego.position, margin=OFF_ROAD_MARGIN)
            for tos in task.env.road.network.graph.values()
            for lanes in tos.values()
            for lane in lanes
        )
        rows.append((ret, len(speeds), step.crashed, step.success, off, float(np.mean(speeds)), hit, left, near_a_lane))
    a = np.asarray(rows, dtype=np.float64)

    def mean_step(col: int) -> float | None:
        chosen = a[a[:, col] > 0, 1]
        return round(float(chosen.mean()), 1) if chosen.size else None

    return {
        "mean_return": float(a[:, 0].mean()),
        "return_se": float(a[:, 0].std(ddof=1) / np.sqrt(len(a))),
        "length": float(a[:, 1].mean()),
        "collision_rate": float(a[:, 2].mean()),
        "vehicle_collision_rate": float(a[:, 6].mean()),
        "off_road_rate": float(a[:, 7].mean()),
        "vehicle_collision_step": mean_step(6),
        "off_road_step": mean_step(7),
        "off_road_ends_near_another_lane": int(a[:, 8].sum()),
        "success_rate": float(a[:, 3].mean()),
        "offroad_steps": float(a[:, 4].mean()),
        "speed": float(a[:, 5].mean()),
        "episodes": episodes,
    }


def stored_agent(url: str, artifacts: Path, run_id: int) -> tuple[Any, dict[str, Any]]:
    """The agent a stored run evaluated: its config from the service, its goal model and
    policy files from the artifacts folder (higoc.artifacts.store_artifact_path)."""
    import httpx

    from higoc.artifacts import store_artifact_path
    from higoc.config import ExperimentConfig
    from higoc.pipeline import load_agent

    run = httpx.get(f"{url}/api/v1/runs/{run_id}", timeout=30).raise_for_status().json()
    files = {a["kind"]: store_artifact_path(artifacts, a["kind"], a["key"]) for a in run["artifacts"]}
    cfg = ExperimentConfig.model_validate(run["config"])
    return load_agent(cfg, files.get("goal_model"), files["policy"]), run


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from higoc.config import ExperimentConfig, set_dotted
    from higoc.data.datasets import load_dataset
    from higoc.envs.behaviour import make_behaviour
    from higoc.envs.tasks import make_task
    from higoc.pipeline import build_goal_model, build_policy, load_agent

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None, help="required unless --run")
    ap.add_argument("--algo", default="cql")
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON")
    ap.add_argument("--behaviour", default=None, help="roll out this behaviour quality instead")
    ap.add_argument("--run", type=int, default=None, help="roll out a stored run's policy instead")
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--artifacts", type=Path, default=Path("var/artifacts"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.run is not None:
        agent, run = stored_agent(args.url, args.artifacts, args.run)
        data = next(a for a in run["artifacts"] if a["kind"] == "dataset")
        args.dataset = args.artifacts / "dataset" / f"{data['key']}.npz"
    if args.dataset is None:
        ap.error("--dataset: required unless --run names a stored run")
    meta = load_dataset(args.dataset).meta
    task = make_task(meta.task)
    out: dict[str, Any] = {"dataset": str(args.dataset), "seed": args.seed}
    t0 = time.perf_counter()
    if args.run is not None:
        out.update(
            what=f"run {args.run}: {run['label']} {run['quality']} seed {run['seed']}",
            **rollout(agent, task, args.episodes, args.seed),
        )
    elif args.behaviour:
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
        f"(vehicle {out['vehicle_collision_rate']:.2f}, off road {out['off_road_rate']:.2f})  "
        f"success {out['success_rate']:.2f}  off-road steps {out['offroad_steps']:5.1f}  speed {out['speed']:5.2f}"
    )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
