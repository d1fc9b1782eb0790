"""The CEM planner in fp32: ms per plan at H = 1, 3, 5, 7 on a driving task (roundabout
observations, 35 dims, latent 8) and a maze (pointmaze, 6 dims, latent 4) with the standard
preset's networks and planner (2x128, population 256, elites 25, 5 iterations), three ways in the
same run, interleaved plan by plan:

- ``reference``: SubgoalPlanner's readable objective (plan_objective), no plan kernel;
- ``torch``: the fused objective (higoc.kernels.fused_planner) with the C kernel turned off;
- ``kernel``: the same with higoc/kernels/planner_fp32.c, what kernels.plan_kernel chooses here.

    .venv/bin/python -m bench.planner_bench [--small] [--repeats 21]

Random weights, as at initialisation (about half of each relu layer's outputs nonzero), and
the same weights with every hidden bias lowered by 0.25 (``_sparse``: about a third nonzero
after the first hidden layer, as trained nets tend to be sparser), where the kernel multiplies
only the nonzeros. Medians of interleaved repeats, one thread, both wall-clock and the
thread's CPU time (which a loaded machine disturbs less). Prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

from higoc import kernels
from higoc.algos.cql import CQLNets, make_cql_nets
from higoc.algos.goal_models import GoalModel, make_goal_model
from higoc.algos.nets import Normalizer
from higoc.config import PRESETS, GoalModelSettings, PlannerSettings, PolicySettings
from higoc.kernels import planner_fp32
from higoc.planning.agents import goal_value_fn
from higoc.planning.planner import SubgoalPlanner

ACT_DIM, GOAL_PERIOD = 2, 4
OBS = {"driving": 35, "maze": 6}  # roundabout: 5 vehicles x 7 features; pointmaze: x, y, vx, vy, goal
WAYS = ("reference", "torch", "kernel")


def _models(kind: str, preset: str, sparse: bool) -> tuple[CQLNets, GoalModel]:
    p = PRESETS[(preset, kind)]
    torch.manual_seed(0)
    norm = Normalizer(OBS[kind])
    nets = make_cql_nets(OBS[kind], ACT_DIM, PolicySettings(**p["policy"]), True, GOAL_PERIOD, norm).eval()
    gm = make_goal_model(OBS[kind], "cvae", GoalModelSettings(**p["goal_model_train"]), norm).eval()
    kernels.install(nets, gm)
    if sparse:
        with torch.no_grad():
            for mlp in (gm.decoder, nets.actor.trunk):
                for layer in list(mlp.children())[:-1]:
                    if isinstance(layer, torch.nn.Linear):
                        layer.bias.sub_(0.25)
            nets.critic.b0.sub_(0.25)
            for b in nets.critic.biases:
                b.sub_(0.25)
    return nets, gm


def _planner(nets: CQLNets, gm: GoalModel, planner: PlannerSettings, horizon: int, way: str) -> SubgoalPlanner:
    value = goal_value_fn(nets, gm, GOAL_PERIOD)
    before = planner_fp32.use_kernel(way == "kernel")
    try:
        kernel = None if way == "reference" else kernels.plan_kernel(gm, value, 0.1)
        p = SubgoalPlanner(
            gm,
            value,
            horizon,
            planner.population,
            planner.elites,
            planner.iterations,
            planner.init_std,
            prior_weight=0.1,
            seed=0,
            compute_dtype="float32",
            kernel=kernel,
        )
        if kernel is not None:  # fold now, under this way's setting
            kernel.weights(torch.float32, planner.population, horizon)  # type: ignore[attr-defined]
    finally:
        planner_fp32.use_kernel(before)
    return p


def _trained(policy: str, goal_model: str, dataset: str) -> tuple[CQLNets, GoalModel, torch.Tensor]:
    """A trained HiGoC run's networks (its policy and goal model artifacts) and 32 states of the
    data it trained on, spread over the dataset, to plan from."""
    from higoc.data.datasets import load_dataset
    from higoc.pipeline.stages import load_goal_model, load_policy

    pol = load_policy(Path(policy))
    if pol.cql is None:
        raise SystemExit(f"--trained: {policy} holds no CQL networks (algo {pol.algo!r}); a HiGoC policy has them")
    ds = load_dataset(Path(dataset))
    rows = torch.linspace(0, ds.num_transitions - 1, 32).long()
    return pol.cql.eval(), load_goal_model(Path(goal_model)).eval(), torch.as_tensor(ds.observations)[rows]


def _density(nets: CQLNets, gm: GoalModel, states: torch.Tensor) -> float:
    """The share of nonzero relu outputs of the actor's first hidden layer over the data's states
    and goals the CVAE decodes from them: what the kernel's sparse product skips the rest of."""
    with torch.inference_mode():
        z = torch.randn(states.shape[0], gm.latent_dim, generator=torch.Generator().manual_seed(0))
        goals = gm.decode(states, z)
        left = torch.full((states.shape[0],), float(nets.spec.goal_period))
        first = next(m for m in nets.actor.trunk.children() if isinstance(m, torch.nn.Linear))
        return float((first(nets.features(states, goals, left)) > 0).float().mean())


def measure(
    kind: str,
    preset: str,
    horizons: list[int],
    repeats: int,
    sparse: bool,
    trained: tuple[CQLNets, GoalModel, torch.Tensor] | None = None,
    tag: str | None = None,
) -> dict[str, float]:
    if trained is None:
        nets, gm = _models(kind, preset, sparse)
        states = torch.randn(1, OBS[kind], generator=torch.Generator().manual_seed(1))
    else:
        nets, gm, states = trained
    settings = PlannerSettings(**PRESETS[(preset, kind)]["planner"])
    out: dict[str, float] = {}
    tag = tag or f"{kind}{'_sparse' if sparse else ''}"
    for h in horizons:
        planners = {way: _planner(nets, gm, settings, h, way) for way in WAYS}
        kernel = planners["kernel"].kernel
        assert kernel is not None and kernel.weights(torch.float32, settings.population, h).values_fp32 is not None  # type: ignore[attr-defined]
        wall: dict[str, list[float]] = {w: [] for w in WAYS}
        cpu: dict[str, list[float]] = {w: [] for w in WAYS}
        with torch.inference_mode():
            for p in planners.values():
                p.plan(states[0])
                p.plan(states[0])
            for i in range(repeats):
                s0 = states[i % states.shape[0]]
                for way, p in planners.items():
                    t0, c0 = time.perf_counter(), time.thread_time()
                    p.plan(s0)
                    wall[way].append(time.perf_counter() - t0)
                    cpu[way].append(time.thread_time() - c0)
        for way in WAYS:
            out[f"{tag}_h{h}_{way}_ms"] = round(1000 * sorted(wall[way])[len(wall[way]) // 2], 2)
            out[f"{tag}_h{h}_{way}_cpu_ms"] = round(1000 * sorted(cpu[way])[len(cpu[way]) // 2], 2)
        print(
            f"{tag} H={h}: "
            + ", ".join(f"{w} {out[f'{tag}_h{h}_{w}_ms']} ms (cpu {out[f'{tag}_h{h}_{w}_cpu_ms']})" for w in WAYS),
            file=sys.stderr,
        )
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="smoke sizes, H = 1 and 3 (a test of the script)")
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument(
        "--trained",
        nargs=3,
        metavar=("POLICY", "GOAL_MODEL", "DATASET"),
        help="a trained HiGoC run's policy and goal model artifacts and its dataset: plan with its "
        "networks from the data's states (--kind says which preset's planner), instead of random weights",
    )
    ap.add_argument("--kind", choices=sorted(OBS), default="maze", help="with --trained: the task's kind")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    preset = "smoke" if args.small else "standard"
    horizons = [1, 3] if args.small else [1, 3, 5, 7]
    repeats = 3 if args.small else args.repeats
    out: dict[str, Any] = {
        "cpu_kind": kernels.cpu_kind(),
        "kernel_variant": planner_fp32.variant(),
        "threads": 1,
        "preset": preset,
        "repeats": repeats,
    }
    if args.trained:
        trained = _trained(*args.trained)
        out["trained"] = list(args.trained)
        out["actor_layer1_density"] = round(_density(trained[0], trained[1], trained[2]), 3)
        print(f"trained nets: actor layer 1 density {out['actor_layer1_density']}", file=sys.stderr)
        out.update(measure(args.kind, preset, horizons, repeats, False, trained, f"trained_{args.kind}"))
        print(json.dumps(out))
        return out
    for kind in ("driving", "maze"):
        for sparse in (False, True):
            out.update(measure(kind, preset, horizons, repeats, sparse))
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
