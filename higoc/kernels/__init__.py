"""Code that exists only for speed, and where it plugs in.

The AMX C kernels and their builder (amx.c, amx.py, native.py), the fp32 critic, planner and
SAC update kernels for AVX2/AVX-512 (critic_fp32.c/.py, planner_fp32.c/.py, sac_fp32.c/.py), the oneDNN fast paths of the
networks (onednn.py), the fused planner objective (fused_planner.py) and the allocator tuning
(allocator.py). Each computes what a readable reference in higoc.algos or higoc.planning
computes, and is tested against it. The science never imports this package: the pipeline
calls `install` on the networks it builds or loads, gives its planner `plan_kernel(...)` and
its SAC runs `sac_update_paths()`, once, from what the machine supports; `critic_path` names the
critic's choice for the checkpoint, and a SAC run records its update's path itself.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from higoc.algos.nets import MLP, EnsembleCritic
from higoc.algos.stacked import StackedCritic
from higoc.kernels import critic_fp32
from higoc.kernels.allocator import tune_allocator
from higoc.kernels.native import cpu_flags
from higoc.kernels.onednn import FastEnsembleCritic, FastMLP, FastStackedCritic
from higoc.kernels.sac_fp32 import SACPaths

if TYPE_CHECKING:
    from higoc.planning.planner import PlanKernel

__all__ = [
    "install",
    "plan_kernel",
    "sac_update_paths",
    "critic_path",
    "stacked_critic_path",
    "tune_allocator",
    "cpu_kind",
    "check_precision",
    "PrecisionError",
]


def install(*modules: nn.Module) -> None:
    """Give every MLP and EnsembleCritic inside ``modules`` its fast forward, in place.

    The fast classes subclass the reference ones and hold the same parameters, so state dicts,
    optimisers and deep copies are unaffected; where a fast path does not apply (autograd
    through the inputs, another device, a width the AMX kernel does not take) they run the
    reference code. Also keeps a step's multi-MB activations on the heap (tune_allocator).
    """
    tune_allocator()
    for root in modules:
        for m in root.modules():
            if type(m) is MLP:
                m.__class__ = FastMLP
            elif type(m) is EnsembleCritic:
                m.__class__ = FastEnsembleCritic
            elif type(m) is StackedCritic:
                m.__class__ = FastStackedCritic


def plan_kernel(
    goal_model: object, value: object, prior_weight: float, terminal: object | None = None
) -> PlanKernel | None:
    """The fused search of SubgoalPlanner's objective (higoc.kernels.fused_planner) where it
    computes exactly the reference objective for this goal model and value, else None. In fp32
    on a CPU with AVX2+FMA or AVX-512F it evaluates each CEM batch in one call of
    higoc/kernels/planner_fp32.c (where its shapes allow; the torch path elsewhere).

    None with a ``terminal`` value (higoc.planning.planner.TerminalValue, planner.terminal_value
    > 0): the fused search computes eq. (4)'s terms only, so the planner runs the reference
    objective."""
    if terminal is not None:
        return None
    from higoc.kernels.fused_planner import FusedObjective

    tune_allocator()  # every CEM iteration allocates (P*H, hidden) activations afresh
    return FusedObjective.for_planner(goal_model, value, prior_weight)


def sac_update_paths() -> SACPaths:
    """The fused SAC update (higoc.kernels.sac_fp32) as higoc.algos.sac.train_sac's ``paths``:
    a new run takes it where the CPU has AVX2+FMA and the sizes fit (else PyTorch's update), a
    resumed run the path its checkpoint recorded. HIGOC_NATIVE=0 or ``sac_fp32.use_kernel(False)``
    keep new runs on the reference."""
    return SACPaths()


def critic_path(compute_dtype: str, critic: EnsembleCritic, act_dim: int) -> str:
    """Which code computes the CQL critic over its sampled actions in training, recorded in the
    policy checkpoint: bf16 results from the AMX kernel and from oneDNN agree in distribution,
    not bit for bit, and a sweep on mixed machines may hold both."""
    dtype = torch.bfloat16 if compute_dtype == "bfloat16" else torch.float32
    fast = isinstance(critic, FastEnsembleCritic)
    if isinstance(critic, FastEnsembleCritic) and critic.runs_amx(dtype, act_dim):
        # the kernel's file; checkpoints written before it moved into higoc/kernels/ say
        # "bfloat16, higoc/amx.c" for the same kernel
        return f"{compute_dtype}, higoc/kernels/amx.c"
    if fast and dtype == torch.float32:
        if critic_fp32.available(critic.b0.shape[-1]):
            # the C kernel, and which build of it (the vector width): "avx2" or "avx512f"
            return f"float32, {critic_fp32.SOURCE}, {critic_fp32.variant()}"
        # EnsembleManyActionsSplit: layer 1's state part once per state; equal to the reference up
        # to the order of sums, as the path before it, whose checkpoints say "float32, pytorch"
        return "float32, pytorch, layer 1 split"
    return f"{compute_dtype}, pytorch"


def stacked_critic_path(hidden_dim: int) -> str:
    """critic_path of seeds trained together (FastStackedCritic, fp32): "float32, stacked" for
    EnsembleManyActionsSplit per member, with the C kernel's file and build where it runs."""
    if critic_fp32.available(hidden_dim):
        return f"float32, stacked, {critic_fp32.SOURCE}, {critic_fp32.variant()}"
    return "float32, stacked"


class PrecisionError(ValueError):
    """A config asks for a precision this CPU does not compute natively."""


def cpu_kind() -> str:
    """What this CPU computes natively, as the precision choice needs it: "amx" (AMX-bf16 tiles),
    "avx512-bf16" (bf16 dot products in AVX-512), "avx512f" (fp32 AVX-512 only), "avx2" or
    "other" (no /proc/cpuinfo, another architecture). Recorded with every evaluation result."""
    flags = cpu_flags()
    if {"amx_bf16", "amx_tile"} <= flags:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512-bf16"
    if "avx512f" in flags:
        return "avx512f"
    if "avx2" in flags:
        return "avx2"
    return "other"


BF16_NATIVE_KINDS = ("amx", "avx512-bf16")


def check_precision(compute_dtype: str) -> None:
    """Refuse bf16 where the CPU only emulates it: there it is 3.5x (AVX-512F) to 50x (AVX2, a
    1024^3 matmul at 0.8 against 39 GFLOP/s on one thread) slower than fp32 (BENCHMARKS.md,
    "Precision"), and a run never silently computes in another precision than its config says."""
    if compute_dtype == "bfloat16" and cpu_kind() not in BF16_NATIVE_KINDS:
        raise PrecisionError(
            f"policy.compute_dtype: bfloat16 needs a CPU that computes bf16 natively "
            f"(amx_bf16 or avx512_bf16 in /proc/cpuinfo); this one is {cpu_kind()}: use float32"
        )
