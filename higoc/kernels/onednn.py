"""oneDNN / MKL fast paths of the networks in higoc.algos.nets, and the AMX critic behind them.

`FastMLP` and `FastEnsembleCritic` subclass the reference `MLP` and `EnsembleCritic` with the
same parameters (state dicts are interchangeable) and the same results in fp32 up to the order
of floating-point sums; higoc.kernels.install swaps them in where a learner or planner is built.

- Inference (planning, acting, targets) reads weights cast once per parameter version
  (`inference_weights`), with linear+relu fused into one oneDNN call in bf16 (`linear_act`).
- CQL's critic over many sampled actions per state, with only the parameters needing
  gradients, runs forward and backward by hand (`EnsembleManyActions`), or in bf16 on a CPU
  with AMX through higoc/kernels/amx.c (`amx.AmxManyActions`), in fp32 on AVX2+FMA or AVX-512F
  through higoc/kernels/critic_fp32.c (`critic_fp32.Fp32ManyActions`).
- The weight caches key on parameters' `_version` counters: step these nets' optimisers with
  `foreach` or the default, not `fused=True`, which leaves the counters as they are.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from higoc.algos.nets import MLP, EnsembleCritic
from higoc.algos.stacked import StackedCritic
from higoc.kernels import amx, critic_fp32
from higoc.kernels.critic_fp32 import Fp32ManyActions


def _has_fused_linear() -> bool:
    try:
        return bool(torch.backends.mkldnn.is_available()) and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    except (AttributeError, RuntimeError):
        return False


HAS_FUSED_LINEAR = _has_fused_linear()  # oneDNN's fused linear(+relu) is available
_FUSED_BF16: list[bool] = []  # filled on first use: whether oneDNN runs a bf16 inner product here


def fused_bf16_runs() -> bool:
    """oneDNN's bf16 inner product needs AVX-512 (avx512_core) at least: on an AVX2-only CPU it
    raises "could not create a primitive descriptor" (seen on an AMD EPYC). Probed once with a
    tiny call, so every CPU takes the path that runs on it."""
    if not _FUSED_BF16:
        ok = HAS_FUSED_LINEAR
        if ok:
            try:
                w = torch.zeros((2, 2), dtype=torch.bfloat16)
                torch.ops.mkldnn._linear_pointwise(torch.zeros((1, 2), dtype=torch.bfloat16), w, None, "relu", [], "")
            except RuntimeError:
                ok = False
        _FUSED_BF16.append(ok)
    return _FUSED_BF16[0]


def compute_dtype_now(x: Tensor) -> torch.dtype:
    """The dtype matmuls run in here: autocast's lower precision when it is on, else x's."""
    if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        return torch.get_autocast_dtype("cpu")
    return x.dtype


def inference_weights(
    owner: nn.Module, dtype: torch.dtype, build: Callable[[], list[tuple[Tensor, Tensor, bool]]]
) -> list[tuple[Tensor, Tensor, bool]]:
    """``build()``'s (weight, bias, relu) layers cast to ``dtype``, kept on ``owner`` until a
    parameter of ``owner`` changes.

    Inference (planning, acting, targets) reads the same weights many times between updates;
    autocast would cast them (and slice out ensemble members) again on every call, and the
    Python around each layer costs as much as a small matmul. Parameters' ``_version``
    counters are bumped by every in-place update (optimiser steps, polyak, load_state_dict),
    so a stale copy is never used. Not by torch.optim's ``fused=True`` kernels, which leave
    the counters as they are: step these nets' optimisers with ``foreach`` or the default.
    """
    versions = tuple(p._version for p in owner.parameters())
    hit = owner.__dict__.get("_inference_cache")
    if hit is not None and hit[0] == versions and hit[1] == dtype:
        cached: list[tuple[Tensor, Tensor, bool]] = hit[2]
        return cached
    with torch.no_grad():
        layers = [
            (w.detach().to(dtype).contiguous(), b.detach().to(dtype).contiguous(), relu) for w, b, relu in build()
        ]
    owner.__dict__["_inference_cache"] = (versions, dtype, layers)
    return layers


def linear_act(x: Tensor, weight: Tensor, bias: Tensor | None, relu: bool) -> Tensor:
    """relu(x W^T + b) (or without relu), weight (out, in); inference only (no autograd).

    In bf16 it is one oneDNN call with the relu fused: that saves a pass over the activations,
    which costs as much as the matmul itself at bf16 on AMX. In fp32 MKL's plain linear is
    faster at the planner's small shapes (measured: 24 vs 45 us at 256x43x128).
    """
    if x.dtype == torch.bfloat16 and fused_bf16_runs():
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    y = nn.functional.linear(x, weight, bias)
    return torch.relu_(y) if relu else y


class EnsembleManyActions(torch.autograd.Function):
    """Q_e([x, a]) for every member e over many (state, action) rows, forward and backward by
    hand, for CQL's sampled actions: the rows are B * (3n + 1), the dearest tensors of a step.

    Per member: forward is one fused linear+relu oneDNN call per hidden layer (bf16; MKL's
    linear and an in-place relu in fp32) and a matrix-vector product for the output; backward
    is, per layer, the relu mask applied in one pass and two matmuls (weight gradient, input
    gradient). The rows carry a trailing column of ones, so the first layer's bias gradient
    comes out of its weight-gradient matmul. No gradient flows to the rows (CQL samples its
    actions without gradient; the state features hold no parameters).

    Measured (bf16, 2x256, batch 256, n 10, whole CQL steps): 10-13 % more steps/s than
    autograd's batched path on one thread (39.1 against 35.7), equal on two (53 against 55).
    At these sizes a step is bound by memory traffic: each (rows, hidden) activation is 4 MB
    a member, and one pass over it from DRAM costs 0.3-0.6 ms. Tried and dropped: the members
    on two threads of one intra-op thread each (faster alone, slower inside a step), and rows
    in chunks that fit L2 (oneDNN's per-call cost at small shapes outweighs the cache gain).

    forward(xa1 (R, ds + da + 1) in the compute dtype, last column 1, ds, w_state (E, ds, h),
    w_action (E, da, h), b0 (E, 1, h), w_out (E, h, 1), b_out (E, 1, 1), then (w (E, h, h),
    b (E, 1, h)) per further hidden layer) -> q (E, R) float32. The parameters are the fp32
    masters; their gradients come back fp32.
    """

    @staticmethod
    def forward(
        ctx: Any,
        xa1: Tensor,
        ds: int,
        w_state: Tensor,
        w_action: Tensor,
        b0: Tensor,
        w_out: Tensor,
        b_out: Tensor,
        *hidden: Tensor,
    ) -> Tensor:
        dtype = xa1.dtype
        depth = len(hidden) // 2

        def member(m: int) -> tuple[Tensor, list[Tensor], list[Tensor], Tensor]:
            w_first = torch.cat([w_state[m], w_action[m], b0[m]], 0).t().to(dtype).contiguous()  # (h, ds+da+1)
            ws = [hidden[2 * i][m].t().to(dtype).contiguous() for i in range(depth)]  # (out, in)
            h = linear_act(xa1, w_first, None, True)  # (R, h)
            acts = [h]
            for i, w in enumerate(ws):
                h = linear_act(h, w, hidden[2 * i + 1][m, 0].to(dtype), True)
                acts.append(h)
            w_o = w_out[m, :, 0].to(dtype)
            q = torch.mv(h, w_o) + b_out[m, 0, 0].to(dtype)  # (R,)
            return q, acts, ws, w_o

        results = [member(m) for m in range(w_state.shape[0])]
        ctx.ds = ds
        ctx.members = [(acts, ws, w_o) for _, acts, ws, w_o in results]
        ctx.save_for_backward(xa1)
        return torch.stack([q for q, _, _, _ in results]).float()  # (E, R)

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor | None, ...]:
        (xa1,) = ctx.saved_tensors
        dtype, ds = xa1.dtype, ctx.ds
        members = ctx.members

        def member(m: int) -> list[Tensor]:
            acts, ws, w_o = members[m]
            gq = grad_q[m].to(dtype)  # (R,)
            out = [torch.mv(acts[-1].t(), gq).float().unsqueeze(-1), grad_q[m].sum().view(1, 1)]  # w_out, b_out
            g = torch.ops.aten.threshold_backward(torch.outer(gq, w_o), acts[-1], 0)  # (R, h)
            hidden: list[Tensor] = []
            for i in range(len(ws) - 1, -1, -1):  # the layers after the first, last to first
                hidden = [(acts[i].t() @ g).float(), g.sum(0).float().unsqueeze(0)] + hidden  # (in, out), (1, out)
                g = torch.ops.aten.threshold_backward(g @ ws[i], acts[i], 0)  # (R, in)
            first = (xa1.t() @ g).float()  # (ds + da + 1, h): w_state, w_action, b0
            return [first[:ds], first[ds:-1], first[-1:]] + out + hidden

        grads = [member(m) for m in range(len(members))]
        del ctx.members
        stacked = [torch.stack([g[j] for g in grads]) for j in range(len(grads[0]))]
        return (None, None, *stacked)


class EnsembleManyActionsSplit(torch.autograd.Function):
    """EnsembleManyActions in fp32 with layer 1 split as the reference critic splits it
    (higoc.algos.nets.EnsembleCritic): the state part x W_state + b0 once per state (B rows),
    the action part a W_action per row, their broadcast sum through the relu. Its backward
    sums the first layer's gradient over each state's n actions before the state matmul. Layer 1
    then costs B * ds * h multiply-adds instead of B * n * (ds + da + 1) * h: with CQL's 3n + 1
    actions per state (31 at n = 10) that is a quarter of the roundabout critic's flat
    multiply-adds and a third of the goal-conditioned one's (ds = 35 and 71 against h = 128).

    Members come in G groups of E, each group with its own states and actions (one learner's
    twin critics: G = 1; G seeds trained together, higoc.algos.stacked: G members).

    forward(x (G, B, ds) fp32, actions (G, B * n, da) fp32, E, w_state (G*E, ds, h), w_action
    (G*E, da, h), b0 (G*E, 1, h), w_out (G*E, h, 1), b_out (G*E, 1, 1), then (w (G*E, h, h),
    b (G*E, 1, h)) per further hidden layer) -> q (G*E, B * n) fp32. No gradient flows to x or
    the actions.
    """

    @staticmethod
    def forward(
        ctx: Any,
        x: Tensor,
        actions: Tensor,
        ensemble: int,
        w_state: Tensor,
        w_action: Tensor,
        b0: Tensor,
        w_out: Tensor,
        b_out: Tensor,
        *hidden: Tensor,
    ) -> Tensor:
        depth = len(hidden) // 2
        b, r = x.shape[1], actions.shape[1]
        n = r // b

        def member(j: int) -> tuple[Tensor, list[Tensor]]:
            g = j // ensemble
            hs = torch.addmm(b0[j, 0], x[g], w_state[j])  # (B, h)
            h = torch.mm(actions[g], w_action[j]).view(b, n, -1)  # (B, n, h)
            h = torch.relu_(h.add_(hs.unsqueeze(1))).view(r, -1)  # (B*n, h)
            acts = [h]
            for i in range(depth):
                h = torch.relu_(torch.addmm(hidden[2 * i + 1][j, 0], h, hidden[2 * i][j]))
                acts.append(h)
            q = torch.mv(h, w_out[j, :, 0]).add_(b_out[j, 0, 0])  # (B*n,)
            return q, acts

        results = [member(j) for j in range(w_state.shape[0])]
        ctx.ensemble, ctx.n = ensemble, n
        ctx.acts = [acts for _, acts in results]
        ctx.save_for_backward(x, actions, w_action, w_out, *hidden)
        return torch.stack([q for q, _ in results])  # (G*E, B*n)

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor | None, ...]:
        x, actions, _w_action, w_out, *hidden = ctx.saved_tensors
        ensemble, n = ctx.ensemble, ctx.n
        depth = len(hidden) // 2
        b = x.shape[1]

        def member(j: int) -> list[Tensor]:
            acts = ctx.acts[j]
            g_ = j // ensemble
            gq = grad_q[j]  # (R,)
            out = [torch.mv(acts[-1].t(), gq).unsqueeze(-1), gq.sum().view(1, 1)]  # w_out, b_out
            g = torch.ops.aten.threshold_backward(torch.outer(gq, w_out[j, :, 0]), acts[-1], 0)  # (R, h)
            grads_hidden: list[Tensor] = []
            for i in range(depth - 1, -1, -1):
                w = hidden[2 * i][j]  # (in, out)
                grads_hidden = [acts[i].t() @ g, g.sum(0).unsqueeze(0)] + grads_hidden
                g = torch.ops.aten.threshold_backward(g @ w.t(), acts[i], 0)  # (R, in)
            g_state = g.view(b, n, -1).sum(1)  # (B, h): each state's n actions summed
            return [x[g_].t() @ g_state, actions[g_].t() @ g, g_state.sum(0).unsqueeze(0)] + out + grads_hidden

        grads = [member(j) for j in range(grad_q.shape[0])]
        del ctx.acts
        stacked = [torch.stack([g[k] for g in grads]) for k in range(len(grads[0]))]
        return (None, None, None, *stacked)


def many_actions_fp32(x: Tensor, actions: Tensor, ensemble: int, critic_params: list[Tensor]) -> Tensor:
    """Q over many actions per state by higoc/kernels/critic_fp32.c where it runs here for this
    width (critic_fp32.available), else by EnsembleManyActionsSplit. x (G, B, ds), actions
    (G, B, n, da), critic_params = [w_state, w_action, b0, w_out, b_out, w_1, b_1, ...] with
    G * ensemble members -> q (G * ensemble, B, n) fp32."""
    g, b, n, da = actions.shape
    fn = Fp32ManyActions if critic_fp32.available(critic_params[0].shape[-1]) else EnsembleManyActionsSplit
    with torch.autocast("cpu", enabled=False):
        q = fn.apply(
            x.float().contiguous(), actions.float().reshape(g, b * n, da).contiguous(), ensemble, *critic_params
        )
    return q.view(-1, b, n)


def mlp_layers(m: MLP) -> list[tuple[Tensor, Tensor, bool]]:
    """An MLP's (weight (out, in), bias (out,), relu) layers, in order."""
    mods = list(m)
    out: list[tuple[Tensor, Tensor, bool]] = []
    for i, mod in enumerate(mods):
        if isinstance(mod, nn.Linear):
            assert mod.bias is not None
            out.append((mod.weight, mod.bias, i + 1 < len(mods) and isinstance(mods[i + 1], nn.ReLU)))
        elif not isinstance(mod, nn.ReLU):
            raise TypeError(f"MLP holds Linear and ReLU layers only, not {type(mod).__name__}")
    return out


class FastMLP(MLP):
    """MLP that, without autograd on CPU, runs each Linear+ReLU as one fused call on weights
    cast once to the compute dtype; with autograd it is the reference nn.Sequential."""

    def forward(self, x: Tensor) -> Tensor:
        if torch.is_grad_enabled() or x.device.type != "cpu":
            return super().forward(x)
        dtype = compute_dtype_now(x)
        h = x.to(dtype)
        for w, b, relu in inference_weights(self, dtype, lambda: mlp_layers(self)):
            h = linear_act(h, w, b, relu)
        return h


class FastEnsembleCritic(EnsembleCritic):
    """EnsembleCritic with the fast paths: the reference forward wherever they do not apply."""

    def forward(self, x: Tensor, actions: Tensor) -> Tensor:
        """x (B, state_dim), actions (B, n, act_dim) -> Q (E, B, n); the path by grad mode and device:
        CQL's sampled actions (only the parameters need gradients) by hand, one action per state
        without autograd through cached inference weights, anything else the reference."""
        if actions.shape[1] == 1:
            return self._forward_one(x, actions[:, 0])
        if torch.is_grad_enabled() and x.device.type == "cpu" and not x.requires_grad and not actions.requires_grad:
            return self._forward_many_by_hand(x, actions)
        return self._forward_many_batched(x, actions)

    def _forward_one(self, x: Tensor, action: Tensor) -> Tensor:
        """One action per state: without autograd on CPU through _infer_one, else the reference."""
        if not torch.is_grad_enabled() and x.device.type == "cpu":
            return self._infer_one(x, action)
        return super()._forward_one(x, action)

    def runs_amx(self, dtype: torch.dtype, action_dim: int) -> bool:
        """Whether training in ``dtype`` scores CQL's sampled actions with higoc/kernels/amx.c here (bf16,
        a CPU with AMX, a width and action size the kernel takes) rather than with PyTorch."""
        return dtype == torch.bfloat16 and amx.available(self.b0.shape[-1], self.ensemble, action_dim)

    def _forward_many_by_hand(self, x: Tensor, actions: Tensor) -> Tensor:
        """forward for many actions per state when only the parameters need gradients (CQL's
        sampled actions): through higoc/kernels/amx.c where runs_amx, given layer 0's state part (B rows,
        fp32), else rows [x, a, 1] (B*n, ds + da + 1) through EnsembleManyActions. -> (E, B, n)"""
        b, n, _ = actions.shape
        dtype = compute_dtype_now(x)
        hidden = [t for pair in zip(self.weights, self.biases, strict=True) for t in pair]
        if self.runs_amx(dtype, actions.shape[-1]):
            with torch.autocast("cpu", enabled=False):
                s = torch.baddbmm(self.b0, x.float().unsqueeze(0).expand(self.ensemble, *x.shape), self.w_state)
                q = amx.AmxManyActions.apply(
                    s, actions.reshape(b * n, -1), self.w_action, self.w_out, self.b_out, *hidden
                )
            return q.view(self.ensemble, b, n)
        if dtype == torch.float32:
            params = [self.w_state, self.w_action, self.b0, self.w_out, self.b_out, *hidden]
            return many_actions_fp32(x.unsqueeze(0), actions.unsqueeze(0), self.ensemble, params)
        with torch.autocast("cpu", enabled=False):
            ones = torch.ones((b, n, 1), dtype=dtype)
            xa1 = torch.cat([x.unsqueeze(1).expand(b, n, x.shape[-1]).to(dtype), actions.to(dtype), ones], dim=-1)
            q = EnsembleManyActions.apply(
                xa1.reshape(b * n, -1),
                x.shape[-1],
                self.w_state,
                self.w_action,
                self.b0,
                self.w_out,
                self.b_out,
                *hidden,
            )  # (E, B*n)
        return q.view(self.ensemble, b, n)

    def _infer_one(self, x: Tensor, action: Tensor) -> Tensor:
        """_forward_one without autograd: [x, a] against [W_state; W_action], then every layer as
        a fused linear(+relu) call on per-member weights cast once per update. -> (E, B, 1)."""
        dtype = compute_dtype_now(x)
        layers = inference_weights(self, dtype, self._member_layers)
        xa = torch.cat([x, action.to(x.dtype)], dim=-1).to(dtype)  # (B, ds + da)
        depth = len(layers) // self.ensemble
        out = []
        for m in range(self.ensemble):
            h = xa
            for w, b, relu in layers[m * depth : (m + 1) * depth]:
                h = linear_act(h, w, b, relu)
            out.append(h)  # (B, 1)
        return torch.stack(out).float()  # (E, B, 1)

    def _member_layers(self) -> list[tuple[Tensor, Tensor, bool]]:
        """Per member, (weight (out, in), bias (out,), relu) for each layer, members in order."""
        out = []
        for m in range(self.ensemble):
            out.append((torch.cat([self.w_state[m], self.w_action[m]], 0).t(), self.b0[m, 0], True))
            for w, bias in zip(self.weights, self.biases, strict=True):
                out.append((w[m].t(), bias[m, 0], True))
            out.append((self.w_out[m].t(), self.b_out[m, 0], False))
        return out


class FastStackedCritic(StackedCritic):
    """StackedCritic (seeds trained together) with the fp32 many-action critic by hand: CQL's
    sampled actions of every member through EnsembleManyActionsSplit (each member's states
    and actions, its twin critics' slices of the stacked weights); the reference batched
    matmuls for one action per state, in bf16, and where the inputs need gradients."""

    def forward(self, x: Tensor, actions: Tensor) -> Tensor:
        if (
            actions.shape[2] > 1
            and torch.is_grad_enabled()
            and x.device.type == "cpu"
            and compute_dtype_now(x) == torch.float32
            and not x.requires_grad
            and not actions.requires_grad
        ):
            hidden = [t for pair in zip(self.weights, self.biases, strict=True) for t in pair]
            params = [self.w_state, self.w_action, self.b0, self.w_out, self.b_out, *hidden]
            q = many_actions_fp32(x, actions, self.e, params)  # (M*E, B, n)
            return q.view(self.m, self.e, *q.shape[1:])
        return super().forward(x, actions)
