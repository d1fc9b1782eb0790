"""Our CQL against d3rlpy 2.8.1's, in one script run (issue 6, goal 1).

    .venv/bin/python -m bench.cql_compare [--small] [--threads 2] [--rounds 2]

Both sides train at d3rlpy's defaults: critic and actor 256x256 (hidden_layers=2,
hidden_dim=256), 2 critics, batch 256, n_action_samples 10, on random data with roundabout's
observation and action dims (speed does not depend on the values). d3rlpy runs in its own
virtualenv (var/d3rlpy-venv, bench/setup_d3rlpy.sh) as a subprocess; the two sides take turns,
``--rounds`` times, so that a burst of load on the shared cores hits both, and each side's best
round is its figure. A step on either side includes drawing its minibatch from the dataset
(d3rlpy: ``sample_transition_batch``; ours: the numpy draw and ``TrainBatch.from_numpy``).

Each rate is also given per CPU second (``*_steps_per_cpu_s``, ``cql_speedup_vs_d3rlpy_cpu``):
with --threads 1 that is the work per step, which load from other processes barely changes.

Ours is measured goal-conditioned (the HiGoC low level, the figure the target is set on:
critic input 2 * obs_dim + 1) and flat (d3rlpy's own input), each in float32 and bfloat16, and,
where the AMX kernel of the critic runs (higoc/kernels/amx.c), goal-conditioned bf16 once more
with it turned off (``higoc_onednn_*``), the path of machines without it.
Prints one line per figure and, last, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
D3RLPY_VENV = Path(os.environ.get("D3RLPY_VENV", ROOT / "var" / "d3rlpy-venv"))
D3RLPY_STAMP = ".installed-d3rlpy-2.8.1"
GOAL_PERIOD = 4  # N = 4, the paper's 0.4 s at 10 Hz

# d3rlpy 2.8.1 CQLConfig defaults (VectorEncoderFactory hidden_units [256, 256], n_critics 2)
HIDDEN_DIM, HIDDEN_LAYERS, BATCH_SIZE, N_ACTION_SAMPLES = 256, 2, 256, 10


def d3rlpy_python() -> Path | None:
    """The d3rlpy venv's python, or None when the venv has not been built."""
    py = D3RLPY_VENV / "bin" / "python"
    return py if py.exists() and (D3RLPY_VENV / D3RLPY_STAMP).exists() else None


def build_d3rlpy() -> Path:
    """Build var/d3rlpy-venv if absent (idempotent, about 40 s the first time)."""
    subprocess.run(["bash", str(ROOT / "bench" / "setup_d3rlpy.sh")], check=True)
    py = d3rlpy_python()
    if py is None:
        raise RuntimeError(f"bench/setup_d3rlpy.sh ran but {D3RLPY_VENV} has no d3rlpy")
    return py


def d3rlpy_steps_per_s(
    python: Path, obs_dim: int, act_dim: int, threads: int, steps: int, warmup: int, seconds: float
) -> dict[str, Any]:
    cmd = [
        str(python),
        str(ROOT / "bench" / "d3rlpy_cql.py"),
        "--obs-dim",
        str(obs_dim),
        "--act-dim",
        str(act_dim),
        "--threads",
        str(threads),
        "--steps",
        str(steps),
        "--warmup",
        str(warmup),
        "--seconds",
        str(seconds),
    ]
    # a clean environment for the other venv: nothing of ours on its path
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"d3rlpy_cql.py failed ({proc.returncode}): {proc.stderr[-2000:]}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


class SampledBatches:
    """Minibatches as training draws them: higoc.data.sampler.GoalSampler (goal relabelling, TDM
    reward) or its flat transitions, over a synthetic dataset of ~110-step episodes with
    roundabout's dims, then TrainBatch.from_numpy, as higoc.pipeline does."""

    def __init__(self, obs_dim: int, act_dim: int, goal_conditioned: bool, size: int, seed: int) -> None:
        from higoc.config import HIERARCHICAL_DEFAULTS
        from higoc.data.datasets import FORMAT_VERSION, Dataset, DatasetMeta
        from higoc.data.sampler import GoalSampler
        from higoc.envs.tasks import task_info

        rng = np.random.default_rng(seed)
        episodes = max(1, size // 110)
        size = episodes * 110
        obs = rng.standard_normal((size, obs_dim), dtype=np.float32)
        next_obs = np.roll(obs, -1, axis=0)
        timeouts = np.zeros(size, dtype=bool)
        timeouts[109::110] = True
        meta = DatasetMeta(
            task="roundabout",
            quality="expert",
            behaviour="synthetic",
            episodes=episodes,
            seed=seed,
            format_version=FORMAT_VERSION,
            random_return=0.0,
            expert_return=1.0,
            behaviour_return=0.0,
            behaviour_collision_rate=0.0,
            behaviour_success_rate=0.0,
        )
        dataset = Dataset(
            observations=obs,
            actions=rng.uniform(-1.0, 1.0, (size, act_dim)).astype(np.float32),
            rewards=rng.random(size, dtype=np.float32),
            next_observations=next_obs,
            terminals=np.zeros(size, dtype=bool),
            timeouts=timeouts,
            collisions=np.zeros(size, dtype=bool),
            episode_starts=np.arange(0, size + 1, 110, dtype=np.int64),
            meta=meta,
        )
        weights = task_info("roundabout").distance_weights
        if len(weights) != obs_dim:
            weights = tuple([1.0] * obs_dim)
        self.sampler = GoalSampler(
            dataset,
            weights,
            goal_period=GOAL_PERIOD,
            beta=1.0,
            goal_noise_prob=0.0,
            future_goal_prob=HIERARCHICAL_DEFAULTS["future_goal_prob"],
            crash_penalty=HIERARCHICAL_DEFAULTS["crash_penalty"],
        )
        self.rng = rng
        self.goal_conditioned = goal_conditioned

    def __call__(self, batch_size: int) -> Any:
        from higoc.algos.cql import TrainBatch

        if self.goal_conditioned:
            b = self.sampler.sample(batch_size, self.rng)
            return TrainBatch.from_numpy(
                b.observations, b.actions, b.next_observations, b.rewards, b.dones, b.goals, b.steps_left
            )
        t = self.sampler.sample_transitions(batch_size, self.rng)
        return TrainBatch.from_numpy(t.observations, t.actions, t.next_observations, t.rewards, t.dones)


def our_steps_per_s(
    obs_dim: int,
    act_dim: int,
    goal_conditioned: bool,
    compute_dtype: str,
    steps: int,
    warmup: int,
    seconds: float,
    seed: int = 0,
    kernel: bool = True,
) -> dict[str, Any]:
    """Our CQL's steps/s; kernel=False runs bf16's critic on oneDNN instead of higoc/kernels/amx.c."""
    from higoc.kernels import amx

    before = amx.use_kernel(kernel)
    try:
        return _our_steps_per_s(obs_dim, act_dim, goal_conditioned, compute_dtype, steps, warmup, seconds, seed)
    finally:
        amx.use_kernel(before)


def _our_steps_per_s(
    obs_dim: int,
    act_dim: int,
    goal_conditioned: bool,
    compute_dtype: str,
    steps: int,
    warmup: int,
    seconds: float,
    seed: int,
) -> dict[str, Any]:
    import torch

    from higoc import kernels
    from higoc.algos.cql import CQLTrainer, make_cql_nets
    from higoc.algos.nets import Normalizer
    from higoc.config import MAX_STEPS, PolicySettings

    torch.manual_seed(seed)
    settings = PolicySettings(
        steps=steps,
        hidden_dim=HIDDEN_DIM,
        hidden_layers=HIDDEN_LAYERS,
        batch_size=BATCH_SIZE,
        actor_lr=1e-4,
        critic_lr=3e-4,
        discount=0.99,
        tau=0.005,
        cql_alpha=5.0,
        n_action_samples=N_ACTION_SAMPLES,
        metrics_every=MAX_STEPS,
        compute_dtype=compute_dtype,  # type: ignore[arg-type]
    )
    nets = make_cql_nets(obs_dim, act_dim, settings, goal_conditioned, GOAL_PERIOD, Normalizer(obs_dim))
    kernels.install(nets)  # as the pipeline builds it
    trainer = CQLTrainer(nets, settings, seed=seed)
    batches = SampledBatches(obs_dim, act_dim, goal_conditioned, 20_000, seed)
    for i in range(warmup):
        trainer.update(batches(BATCH_SIZE), i + 1)
    start, cpu_start = time.perf_counter(), time.process_time()
    done = 0
    while done < steps:
        trainer.update(batches(BATCH_SIZE), warmup + done + 1)
        done += 1
        if seconds and done >= 3 and time.perf_counter() - start >= seconds:
            break  # a time cap keeps the whole comparison bounded on busy cores
    elapsed = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    return {
        "steps": done,
        "seconds": elapsed,
        "steps_per_s": done / elapsed,
        "cpu_seconds": cpu,
        "steps_per_cpu_s": done / cpu,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="a few steps: checks the script, measures nothing")
    ap.add_argument("--threads", type=int, default=2, help="torch threads, the same on both sides")
    ap.add_argument("--rounds", type=int, default=2, help="turns each side takes; the best counts")
    ap.add_argument(
        "--steps", type=int, default=None, help="timed steps per turn, at most (default: ours 300, d3rlpy 100)"
    )
    ap.add_argument("--seconds", type=float, default=10.0, help="time cap per turn, after at least 3 steps")
    ap.add_argument("--build-d3rlpy", action="store_true", help="build var/d3rlpy-venv if it is absent")
    args = ap.parse_args(argv)

    import torch

    from higoc.envs.tasks import task_info

    torch.set_num_threads(args.threads)
    info = task_info("roundabout")
    obs_dim, act_dim = info.obs_dim, info.act_dim
    rounds = 1 if args.small else args.rounds
    our_steps = 3 if args.small else (args.steps or 300)
    ref_steps = 3 if args.small else (args.steps or 100)
    warmup = 1 if args.small else 10

    python = d3rlpy_python()
    if python is None and args.build_d3rlpy:
        python = build_d3rlpy()
    out: dict[str, Any] = {
        "threads": args.threads,
        "small": args.small,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "goal_period": GOAL_PERIOD,
        "hidden": f"{HIDDEN_LAYERS}x{HIDDEN_DIM}",
        "n_critics": 2,
        "batch_size": BATCH_SIZE,
        "n_action_samples": N_ACTION_SAMPLES,
        "rounds": rounds,
    }
    if python is None:
        out["d3rlpy"] = f"not available: {D3RLPY_VENV} absent (bash bench/setup_d3rlpy.sh builds it)"
        print(f"d3rlpy side skipped: {out['d3rlpy']}", file=sys.stderr)

    from higoc.kernels import amx

    kernel = amx.why_not()
    out["critic_kernel"] = "higoc/kernels/amx.c (AMX)" if kernel is None else f"oneDNN (the AMX kernel: {kernel})"
    from higoc.kernels import critic_fp32

    # the fp32 rows' critic over the sampled actions (kernels.critic_path's choice in fp32)
    out["fp32_critic"] = (
        f"{critic_fp32.SOURCE} ({critic_fp32.variant()})"
        if critic_fp32.available(HIDDEN_DIM)
        else "pytorch, layer 1 split (the C kernel does not run here)"
    )
    print(f"fp32 critic: {out['fp32_critic']}; bf16 critic: {out['critic_kernel']}", file=sys.stderr)
    # (name, goal-conditioned, dtype, AMX kernel); the kernel-off variant only where it is on
    variants = [
        ("higoc", True, "bfloat16", True),
        ("higoc", True, "float32", True),
        ("cql", False, "bfloat16", True),
        ("cql", False, "float32", True),
    ]
    if kernel is None:
        variants.append(("higoc_onednn", True, "bfloat16", False))
    if args.small:
        variants = variants[:2] + variants[4:]
    from higoc.kernels import cpu_kind

    # bf16 only where the CPU computes it natively (as the policy stage allows it): emulated,
    # a 2x256 step takes seconds and measures the emulation, not the learner
    native_bf16 = cpu_kind() in ("amx", "avx512-bf16")
    out["cpu"] = cpu_kind()
    if not native_bf16:
        variants = [v for v in variants if v[2] != "bfloat16"]
        out["bf16"] = f"not measured: this CPU ({cpu_kind()}) has no native bf16"
    best: dict[str, float] = {}
    per_round: dict[str, list[float]] = {}

    def record(key: str, r: dict[str, Any]) -> None:
        for k, suffix in (("steps_per_s", "steps_per_s"), ("steps_per_cpu_s", "steps_per_cpu_s")):
            name = key + suffix
            value = float(r[k])
            per_round.setdefault(name, []).append(round(value, 2))
            best[name] = max(best.get(name, 0.0), value)
        print(
            f"{key}steps_per_s: {r['steps_per_s']:.2f} steps/s ({r['steps_per_cpu_s']:.2f} per CPU second)",
            file=sys.stderr,
        )

    for _ in range(rounds):
        if python is not None:
            ref = d3rlpy_steps_per_s(python, obs_dim, act_dim, args.threads, ref_steps, warmup, args.seconds)
            out["d3rlpy_version"] = ref["d3rlpy_version"]
            record("d3rlpy_cql_", ref)
        for algo, gc, dtype, use in variants:
            r = our_steps_per_s(obs_dim, act_dim, gc, dtype, our_steps, warmup, args.seconds, kernel=use)
            record(f"{algo}_{'bf16' if dtype == 'bfloat16' else 'fp32'}_", r)

    for key, value in best.items():
        out[key] = round(value, 2)
    out["per_round"] = per_round
    # the headline: our goal-conditioned CQL at bf16 where the CPU computes it natively, else
    # at fp32 (every preset's dtype; both are shown where both ran)
    head = "bf16" if native_bf16 else "fp32"
    out["cql_steps_per_s"] = out[f"higoc_{head}_steps_per_s"]
    out["cql_dtype"] = "bfloat16" if native_bf16 else "float32"
    if "d3rlpy_cql_steps_per_s" in out:
        ref_rate = out["d3rlpy_cql_steps_per_s"]
        out["cql_speedup_vs_d3rlpy"] = round(out["cql_steps_per_s"] / ref_rate, 2)
        out["cql_fp32_speedup_vs_d3rlpy"] = round(out["higoc_fp32_steps_per_s"] / ref_rate, 2)
        if "cql_fp32_steps_per_s" in out:
            out["flat_cql_fp32_speedup_vs_d3rlpy"] = round(out["cql_fp32_steps_per_s"] / ref_rate, 2)
        if "cql_bf16_steps_per_s" in out:
            out["flat_cql_bf16_speedup_vs_d3rlpy"] = round(out["cql_bf16_steps_per_s"] / ref_rate, 2)
        # the same ratio in steps per CPU second: with --threads 1 it shows the work per step
        # even when other processes load the cores (wall-clock rates then swing with the load)
        out["cql_speedup_vs_d3rlpy_cpu"] = round(
            out[f"higoc_{head}_steps_per_cpu_s"] / out["d3rlpy_cql_steps_per_cpu_s"], 2
        )
        if "higoc_onednn_bf16_steps_per_s" in out:
            out["cql_onednn_speedup_vs_d3rlpy"] = round(out["higoc_onednn_bf16_steps_per_s"] / ref_rate, 2)
        print(
            f"speedup vs d3rlpy (goal-conditioned, {out['cql_dtype']}): {out['cql_speedup_vs_d3rlpy']}x",
            file=sys.stderr,
        )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
