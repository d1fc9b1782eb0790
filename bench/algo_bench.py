"""Algorithm speed: gradient steps/s of each learner and CEM plan latency, on synthetic batches
of the roundabout task's shapes at the standard preset's sizes (one thread unless told).

    .venv/bin/python -m bench.algo_bench [--small] [--threads 1] [--seconds 3]

CEM plans go through the planner's fused objective (higoc.kernels.fused_planner); at H = 7 the
readable reference objective is timed too (``cem_ms_h7_reference*``), in the same run.
Prints one line per figure and, last, one JSON object with all of them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import torch

from higoc import kernels
from higoc.algos.cql import CQLTrainer, TrainBatch, make_cql_nets
from higoc.algos.goal_models import make_goal_model
from higoc.algos.iris import GCBCPolicy, GCBCSpec, gcbc_loss
from higoc.algos.nets import Normalizer
from higoc.config import PRESETS, GoalModelSettings, PlannerSettings, PolicySettings
from higoc.planning.agents import goal_value_fn
from higoc.planning.planner import SubgoalPlanner

OBS_DIM, ACT_DIM, GOAL_PERIOD = 35, 2, 4  # roundabout: 5 vehicles x 7 features, N = 4


def _batch(b: int, goals: bool, gen: torch.Generator) -> TrainBatch:
    def r(*shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=gen)

    return TrainBatch(
        observations=r(b, OBS_DIM),
        actions=torch.rand((b, ACT_DIM), generator=gen) * 2 - 1,
        next_observations=r(b, OBS_DIM),
        rewards=r(b),
        dones=(torch.rand((b,), generator=gen) < 0.25).float(),
        goals=r(b, OBS_DIM) if goals else None,
        steps_left=torch.randint(1, GOAL_PERIOD + 1, (b,), generator=gen).float() if goals else None,
    )


def _rate(step: Callable[[int], None], seconds: float, warmup: int) -> float:
    for i in range(warmup):
        step(i)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step(n)
        n += 1
    return n / (time.perf_counter() - t0)


def steps_per_s(algo: str, settings: PolicySettings, seconds: float, warmup: int) -> float:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    goal_conditioned = algo == "higoc"
    nets = make_cql_nets(OBS_DIM, ACT_DIM, settings, goal_conditioned, GOAL_PERIOD, Normalizer(OBS_DIM))
    kernels.install(nets)  # as the pipeline builds it
    trainer = CQLTrainer(nets, settings, seed=0)
    batches = [_batch(settings.batch_size, goal_conditioned, gen) for _ in range(4)]
    gcbc = GCBCPolicy(GCBCSpec(OBS_DIM, ACT_DIM, settings.hidden_dim, settings.hidden_layers))
    kernels.install(gcbc)
    opt = torch.optim.Adam(gcbc.parameters(), lr=settings.actor_lr)

    def step(i: int) -> None:
        b = batches[i % len(batches)]
        trainer.update(b, i + 1)
        if algo == "iris":  # one IRIS step = a task-value CQL step + a GCBC step
            loss, _ = gcbc_loss(gcbc, b.observations, b.next_observations, b.actions)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    return _rate(step, seconds, warmup)


def plan_ms(
    horizon: int,
    policy: PolicySettings,
    gm: GoalModelSettings,
    planner: PlannerSettings,
    repeats: int,
    dtype: str,
    fused: bool = True,
) -> float:
    torch.manual_seed(0)
    norm = Normalizer(OBS_DIM)
    nets = make_cql_nets(OBS_DIM, ACT_DIM, policy, True, GOAL_PERIOD, norm).eval()
    model = make_goal_model(OBS_DIM, "cvae", gm, norm).eval()
    kernels.install(nets, model)
    value = goal_value_fn(nets, model, GOAL_PERIOD)
    p = SubgoalPlanner(
        model,
        value,
        horizon,
        planner.population,
        planner.elites,
        planner.iterations,
        planner.init_std,
        prior_weight=0.1,
        seed=0,
        compute_dtype=dtype,
        kernel=kernels.plan_kernel(model, value, 0.1) if fused else None,
    )
    assert (p.kernel is not None) == fused
    s0 = torch.randn(OBS_DIM)
    with torch.inference_mode():
        for _ in range(3):
            p.plan(s0)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            p.plan(s0)
            times.append(time.perf_counter() - t0)
    times.sort()
    return 1000.0 * times[len(times) // 2]  # median


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="tiny sizes and budgets (a smoke test of the script)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=3.0, help="measuring time per training figure")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    preset = PRESETS[("smoke" if args.small else "standard", "driving")]
    policy = PolicySettings(**preset["policy"])
    gm = GoalModelSettings(**preset["goal_model_train"])
    planner = PlannerSettings(**preset["planner"])
    seconds = 0.2 if args.small else args.seconds
    warmup = 1 if args.small else 3
    out: dict[str, Any] = {
        "threads": args.threads,
        "small": args.small,
        "batch_size": policy.batch_size,
        "hidden": f"{policy.hidden_layers}x{policy.hidden_dim}",
        "n_action_samples": policy.n_action_samples,
    }
    for algo, dtype in (
        ("cql", "float32"),
        ("cql", "bfloat16"),
        ("higoc", "float32"),
        ("higoc", "bfloat16"),
        ("iris", "float32"),
    ):
        s = policy.model_copy(update={"compute_dtype": dtype})
        key = f"{algo}_{'fp32' if dtype == 'float32' else 'bf16'}_steps_per_s"
        out[key] = round(steps_per_s(algo, s, seconds, warmup), 2)
        print(f"{key}: {out[key]}", file=sys.stderr)
    repeats = 3 if args.small else 20
    for dtype in ("float32", "bfloat16"):
        for h in (1, 3, 5, 7):
            key = f"cem_ms_h{h}" + ("" if dtype == "float32" else "_bf16")
            out[key] = round(plan_ms(h, policy, gm, planner, repeats, dtype), 3)
            print(
                f"{key}: {out[key]} (population {planner.population}, {planner.iterations} iterations)", file=sys.stderr
            )
    for dtype in ("float32", "bfloat16"):  # the reference objective, side by side
        key = "cem_ms_h7_reference" + ("" if dtype == "float32" else "_bf16")
        out[key] = round(plan_ms(7, policy, gm, planner, repeats, dtype, fused=False), 3)
        print(f"{key}: {out[key]} (the readable objective, no plan kernel)", file=sys.stderr)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
