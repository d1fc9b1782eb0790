"""The fp32 critic kernel (higoc/kernels/critic_fp32.c) against the PyTorch path it replaces
(EnsembleManyActionsSplit), in one run on this CPU, labelled with its kind (kernels.cpu_kind()).

    .venv/bin/python -m bench.critic_kernel_bench [--small] [--seconds 6] [--sizes 2x128,3x256]

Figures: the core's fp32 FMA peak (bench.fma_peak); the critic pair's forward and backward
over CQL's 256 x 31 sampled-action rows alone (ms, GFLOP/s of its hidden-layer matmuls, share
of the peak); update steps/s of CQL, HiGoC and IRIS at each size, alone and 5 seeds stacked,
kernel and reference taking turns (bench.batched_bench's rounds, so load on the machine falls
on both alike). One thread. Prints one line per figure and, last, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import torch

from bench.batched_bench import _rates, single_step, stacked_step
from bench.fma_peak import fma_peak_gflops
from higoc import kernels
from higoc.algos.nets import EnsembleCritic
from higoc.config import PRESETS, PolicySettings
from higoc.kernels import critic_fp32
from higoc.kernels.onednn import many_actions_fp32

OBS_DIM = 35  # roundabout's observation (bench.batched_bench's batches)


def _switched(step: Callable[[int], None], kernel: bool) -> Callable[[int], None]:
    def run(i: int) -> None:
        before = critic_fp32.use_kernel(kernel)
        try:
            step(i)
        finally:
            critic_fp32.use_kernel(before)

    return run


def critic_alone(hidden_layers: int, hidden: int, batch: int, n: int, repeats: int) -> dict[str, float]:
    """Best-of-``repeats`` forward+backward ms of the twin critics over batch x n rows, kernel and
    reference in turns, and the hidden-layer matmuls' GFLOP/s."""
    torch.manual_seed(0)
    c = EnsembleCritic(OBS_DIM, 2, hidden, hidden_layers)
    x, a = torch.randn(1, batch, OBS_DIM), torch.rand(1, batch, n, 2) * 2 - 1
    gq = torch.randn(2, batch, n)
    params = [c.w_state, c.w_action, c.b0, c.w_out, c.b_out]
    params += [t for pair in zip(c.weights, c.biases, strict=True) for t in pair]
    best = {True: float("inf"), False: float("inf")}
    for _ in range(repeats):
        for kernel in (True, False):
            before = critic_fp32.use_kernel(kernel)
            t0 = time.perf_counter()
            q = many_actions_fp32(x, a, 2, params)
            torch.autograd.grad((q * gq).sum(), params)
            best[kernel] = min(best[kernel], time.perf_counter() - t0)
            critic_fp32.use_kernel(before)
    # forward and the two backward matmuls of every h x h layer, both members
    flops = 3 * 2 * 2 * batch * n * hidden * hidden * (hidden_layers - 1)
    return {
        "kernel_ms": best[True] * 1e3,
        "reference_ms": best[False] * 1e3,
        "kernel_gflops": flops / best[True] / 1e9,
        "reference_gflops": flops / best[False] / 1e9,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="tiny sizes and budgets (a smoke test of the script)")
    ap.add_argument("--seconds", type=float, default=6.0, help="measuring time per closure (over 3 rounds)")
    ap.add_argument("--sizes", default="2x128,3x256")
    ap.add_argument("--algos", default="cql,higoc,iris")
    ap.add_argument("--members", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    kernels.tune_allocator()
    kind = kernels.cpu_kind()
    preset = PRESETS[("smoke" if args.small else "standard", "driving")]
    peak = fma_peak_gflops(10 if args.small else 300)
    out: dict[str, Any] = {
        "cpu_kind": kind,
        "kernel": critic_fp32.variant(),
        "why_not": critic_fp32.why_not(),
        "fma_peak_gflops": round(peak, 1),
        "threads": 1,
    }
    print(f"CPU kind {kind}; kernel build {critic_fp32.variant()}; fp32 FMA peak {peak:.1f} GFLOP/s (one thread)")
    sizes, algos, stack = args.sizes, args.algos, args.members
    if args.small:  # a smoke test of the script: small nets, two learners, 2 stacked
        sizes, algos, stack = "2x32", "cql,iris", 2
    for size in sizes.split(","):
        layers, hidden = (int(v) for v in size.split("x"))
        s = PolicySettings(**{**preset["policy"], "hidden_layers": layers, "hidden_dim": hidden})
        if not args.small:
            alone = critic_alone(layers, hidden, s.batch_size, 3 * s.n_action_samples + 1, 20 if hidden <= 128 else 8)
            for k, v in alone.items():
                out[f"critic_{size}_{k}"] = round(v, 2)
            print(
                f"{size} critic pair fwd+bwd, {s.batch_size} x {3 * s.n_action_samples + 1} rows: kernel "
                f"{alone['kernel_ms']:.1f} ms ({alone['kernel_gflops']:.1f} GFLOP/s, "
                f"{100 * alone['kernel_gflops'] / peak:.0f} % of peak), reference {alone['reference_ms']:.1f} ms "
                f"({alone['reference_gflops']:.1f} GFLOP/s, {100 * alone['reference_gflops'] / peak:.0f} %)"
            )
        for algo in algos.split(","):
            for members in (1, stack):
                step = single_step(algo, s) if members == 1 else stacked_step(algo, s, members)
                steps = {"kernel": _switched(step, True), "reference": _switched(step, False)}
                rates = _rates(steps, 0.4 if args.small else args.seconds, 1 if args.small else 2)
                label = "alone" if members == 1 else f"stacked{members}"
                for path, rate in rates.items():
                    # per policy: a stacked step advances every member by one step
                    out[f"{algo}_{size}_{label}_{path}"] = round(rate * members, 2)
                out[f"{algo}_{size}_{label}_speedup"] = round(rates["kernel"] / rates["reference"], 3)
                print(
                    f"{algo} {size} {label}: kernel {rates['kernel'] * members:.2f} steps/s, reference "
                    f"{rates['reference'] * members:.2f} ({rates['kernel'] / rates['reference']:.2f}x)"
                )
    out["fma_peak_gflops_after"] = round(fma_peak_gflops(10 if args.small else 300), 1)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
