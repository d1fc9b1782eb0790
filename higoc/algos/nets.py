"""Network building blocks shared by the goal models, the CQL learners, IRIS and the planner.

Everything here is plain PyTorch: an observation normaliser (dataset statistics, kept in each
checkpoint), MLPs, a tanh-Gaussian actor, and the twin critics as one batched ensemble.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from higoc.kernels import amx
from higoc.errors import Diverged as Diverged  # re-exported: raised by check_finite


def check_finite(loss: Tensor, step: int) -> None:
    """Raise Diverged(step) unless ``loss`` is finite (one sync per step, cheap on CPU)."""
    if not bool(torch.isfinite(loss).all()):
        raise Diverged(step)


_ALLOCATOR_TUNED = False


def tune_allocator() -> None:
    """Let glibc keep freed multi-MB blocks for reuse instead of unmapping them (process-wide).

    A CQL step allocates and frees activations of several MB each (E x B(3n+1) x hidden).
    Above glibc's mmap threshold every such block is mmapped, page-faulted on first touch and
    unmapped again when freed, on every step: measured here, a quarter of a bf16 step. Raising
    the mmap and trim thresholds keeps them on the heap (the process's RSS then stays at its
    peak instead of shrinking between steps). Idempotent; a no-op off glibc.
    """
    global _ALLOCATOR_TUNED
    if _ALLOCATOR_TUNED:
        return
    _ALLOCATOR_TUNED = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    mallopt(m_mmap_threshold, 1 << 30)
    mallopt(m_trim_threshold, 1 << 30)


class Normalizer(nn.Module):
    """(x - mean) / std with dataset statistics; goals use the same statistics as observations."""

    mean: Tensor
    std: Tensor

    def __init__(self, dim: int, mean: np.ndarray | None = None, std: np.ndarray | None = None):
        super().__init__()
        m = torch.zeros(dim) if mean is None else torch.as_tensor(mean, dtype=torch.float32)
        s = torch.ones(dim) if std is None else torch.as_tensor(std, dtype=torch.float32)
        self.register_buffer("mean", m.clone())
        # constant or near-constant dimensions (the goal coordinates of a fixed-goal maze, the
        # ego's presence flag) would divide by ~0 and blow up any deviation at evaluation
        self.register_buffer("std", s.clamp_min(1e-2).clone())

    @classmethod
    def from_data(cls, observations: np.ndarray) -> Normalizer:
        obs = np.asarray(observations, dtype=np.float64)
        return cls(obs.shape[1], obs.mean(axis=0).astype(np.float32), obs.std(axis=0).astype(np.float32))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean


def _has_fused_linear() -> bool:
    try:
        return bool(torch.backends.mkldnn.is_available()) and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    except (AttributeError, RuntimeError):
        return False


HAS_FUSED_LINEAR = _has_fused_linear()  # oneDNN's fused linear(+relu) is available


def compute_dtype_now(x: Tensor) -> torch.dtype:
    """The dtype matmuls run in here: autocast's lower precision when it is on, else x's."""
    if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        return torch.get_autocast_dtype("cpu")
    return x.dtype


def inference_weights(owner: nn.Module, dtype: torch.dtype,
                      build: Callable[[], list[tuple[Tensor, Tensor, bool]]]) -> list[tuple[Tensor, Tensor, bool]]:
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
        layers = [(w.detach().to(dtype).contiguous(), b.detach().to(dtype).contiguous(), relu)
                  for w, b, relu in build()]
    owner.__dict__["_inference_cache"] = (versions, dtype, layers)
    return layers


def linear_act(x: Tensor, weight: Tensor, bias: Tensor | None, relu: bool) -> Tensor:
    """relu(x W^T + b) (or without relu), weight (out, in); inference only (no autograd).

    In bf16 it is one oneDNN call with the relu fused: that saves a pass over the activations,
    which costs as much as the matmul itself at bf16 on AMX. In fp32 MKL's plain linear is
    faster at the planner's small shapes (measured: 24 vs 45 us at 256x43x128).
    """
    if HAS_FUSED_LINEAR and x.dtype == torch.bfloat16:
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
    def forward(ctx: Any, xa1: Tensor, ds: int, w_state: Tensor, w_action: Tensor, b0: Tensor, w_out: Tensor,
                b_out: Tensor, *hidden: Tensor) -> Tensor:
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


class MLP(nn.Sequential):
    """Linear/ReLU stack. Without autograd it runs each Linear+ReLU as one fused call on weights
    cast once to the compute dtype; with autograd it is a plain nn.Sequential."""

    def forward(self, x: Tensor) -> Tensor:
        if torch.is_grad_enabled() or x.device.type != "cpu":
            return super().forward(x)
        dtype = compute_dtype_now(x)
        h = x.to(dtype)
        for w, b, relu in inference_weights(self, dtype, self._layers):
            h = linear_act(h, w, b, relu)
        return h

    def _layers(self) -> list[tuple[Tensor, Tensor, bool]]:
        mods = list(self)
        out: list[tuple[Tensor, Tensor, bool]] = []
        for i, m in enumerate(mods):
            if isinstance(m, nn.Linear):
                assert m.bias is not None
                out.append((m.weight, m.bias, i + 1 < len(mods) and isinstance(mods[i + 1], nn.ReLU)))
            elif not isinstance(m, nn.ReLU):
                raise TypeError(f"MLP holds Linear and ReLU layers only, not {type(m).__name__}")
        return out


def mlp(in_dim: int, hidden_dim: int, hidden_layers: int, out_dim: int) -> MLP:
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(hidden_layers):
        layers += [nn.Linear(d, hidden_dim), nn.ReLU()]
        d = hidden_dim
    layers.append(nn.Linear(d, out_dim))
    return MLP(*layers)


def goal_features(obs_n: Tensor, goal_n: Tensor | None, steps_left: Tensor | None, goal_period: int) -> Tensor:
    """Network input from normalised observation, goal and steps left k (1..N).

    The goal enters as g - s (translation-friendly: "how far, which way") and k as k / N.
    Flat learners (no goals) get the observation alone.
    """
    if goal_n is None:
        return obs_n
    assert steps_left is not None
    k = (steps_left.to(obs_n.dtype) / goal_period).unsqueeze(-1)  # (..., 1)
    return torch.cat([obs_n, goal_n - obs_n, k], dim=-1)  # (..., 2 * obs_dim + 1)


def feature_dim(obs_dim: int, goal_conditioned: bool) -> int:
    return 2 * obs_dim + 1 if goal_conditioned else obs_dim


_LOG2 = math.log(2.0)


class TanhGaussianActor(nn.Module):
    """SAC-style actor: a ~ tanh(N(mu(x), sigma(x))), actions in [-1, 1]^act_dim."""

    def __init__(self, in_dim: int, act_dim: int, hidden_dim: int, hidden_layers: int) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.trunk = mlp(in_dim, hidden_dim, hidden_layers, 2 * act_dim)

    def _dist(self, x: Tensor) -> tuple[Tensor, Tensor]:
        out = self.trunk(x).float()
        mean, log_std = out.chunk(2, dim=-1)  # (B, act_dim) each
        return mean, log_std.clamp(-5.0, 2.0)

    def mean_action(self, x: Tensor) -> Tensor:
        mean, _ = self._dist(x)
        # tanh of the strided chunk takes 8x as long as of a contiguous copy (1792 x 2: 62 vs 7 us)
        return torch.tanh(mean.contiguous())

    def sample(self, x: Tensor, n: int, generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
        """n reparameterised samples per row: actions (B, n, act_dim), log-probs (B, n)."""
        mean, log_std = self._dist(x)
        std = log_std.exp()
        eps = torch.randn((x.shape[0], n, self.act_dim), generator=generator, dtype=mean.dtype)
        u = mean.unsqueeze(1) + std.unsqueeze(1) * eps  # (B, n, act_dim)
        normal_logp = -0.5 * eps.pow(2) - log_std.unsqueeze(1) - 0.5 * math.log(2 * math.pi)
        # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), stable for large |u|
        log_det = 2.0 * (_LOG2 - u - nn.functional.softplus(-2.0 * u))
        logp = (normal_logp - log_det).sum(-1)  # (B, n)
        return torch.tanh(u), logp


def _uniform_(t: Tensor, fan_in: int) -> None:
    bound = 1.0 / math.sqrt(fan_in)
    nn.init.uniform_(t, -bound, bound)


class EnsembleCritic(nn.Module):
    """E critics Q_e(x, a) as one batched network (weights carry a leading ensemble dim).

    The first layer is split into a state(+goal) part and an action part, so that when a state
    is scored against n actions (CQL's sampled actions) its part is computed once and broadcast.
    """

    def __init__(self, state_dim: int, act_dim: int, hidden_dim: int, hidden_layers: int,
                 ensemble: int = 2) -> None:
        super().__init__()
        self.ensemble = ensemble
        e, h = ensemble, hidden_dim
        fan0 = state_dim + act_dim
        self.w_state = nn.Parameter(torch.empty(e, state_dim, h))
        self.w_action = nn.Parameter(torch.empty(e, act_dim, h))
        self.b0 = nn.Parameter(torch.empty(e, 1, h))
        for t in (self.w_state, self.w_action, self.b0):
            _uniform_(t, fan0)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for _ in range(hidden_layers - 1):
            w, b = nn.Parameter(torch.empty(e, h, h)), nn.Parameter(torch.empty(e, 1, h))
            _uniform_(w, h)
            _uniform_(b, h)
            self.weights.append(w)
            self.biases.append(b)
        self.w_out = nn.Parameter(torch.empty(e, h, 1))
        self.b_out = nn.Parameter(torch.empty(e, 1, 1))
        _uniform_(self.w_out, h)
        _uniform_(self.b_out, h)

    def forward(self, x: Tensor, actions: Tensor) -> Tensor:
        """x (B, state_dim), actions (B, n, act_dim) -> Q (E, B, n)."""
        if actions.shape[1] == 1:
            return self._forward_one(x, actions[:, 0])
        if (torch.is_grad_enabled() and x.device.type == "cpu" and not x.requires_grad
                and not actions.requires_grad):
            return self._forward_many_by_hand(x, actions)
        return self._forward_many_batched(x, actions)

    def _forward_many_batched(self, x: Tensor, actions: Tensor) -> Tensor:
        """forward for many actions per state through autograd: the state part of layer 1 once
        per state, broadcast over the n actions, and batched matmuls over the members."""
        e = self.ensemble
        b, n, a = actions.shape
        hs = torch.baddbmm(self.b0, x.unsqueeze(0).expand(e, b, x.shape[-1]), self.w_state)  # (E, B, h)
        ha = torch.bmm(actions.reshape(1, b * n, a).expand(e, b * n, a), self.w_action)  # (E, B*n, h)
        h = torch.relu(hs.unsqueeze(2) + ha.view(e, b, n, -1))  # (E, B, n, h)
        h = h.view(e, b * n, -1)  # (E, B*n, h)
        for w, bias in zip(self.weights, self.biases, strict=True):
            h = torch.relu(torch.baddbmm(bias, h, w))
        q = torch.baddbmm(self.b_out, h, self.w_out)  # (E, B*n, 1)
        return q.view(e, b, n).float()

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
                q = amx.AmxManyActions.apply(s, actions.reshape(b * n, -1), self.w_action, self.w_out, self.b_out,
                                             *hidden)
            return q.view(self.ensemble, b, n)
        with torch.autocast("cpu", enabled=False):
            ones = torch.ones((b, n, 1), dtype=dtype)
            xa1 = torch.cat([x.unsqueeze(1).expand(b, n, x.shape[-1]).to(dtype), actions.to(dtype), ones], dim=-1)
            q = EnsembleManyActions.apply(xa1.reshape(b * n, -1), x.shape[-1], self.w_state, self.w_action,
                                          self.b0, self.w_out, self.b_out, *hidden)  # (E, B*n)
        return q.view(self.ensemble, b, n)

    def _forward_one(self, x: Tensor, action: Tensor) -> Tensor:
        """One action per state (targets, actor loss, planning): plain 2-d matmuls per member,
        which beat the batched kernels here, bf16 above all. x (B, ds), action (B, da) -> (E, B, 1)."""
        if not torch.is_grad_enabled() and x.device.type == "cpu":
            return self._infer_one(x, action)
        out = []
        for m in range(self.ensemble):
            h = torch.relu(torch.addmm(self.b0[m], x, self.w_state[m]) + action @ self.w_action[m])
            for w, bias in zip(self.weights, self.biases, strict=True):
                h = torch.relu(torch.addmm(bias[m], h, w[m]))
            out.append(torch.addmm(self.b_out[m], h, self.w_out[m]))  # (B, 1)
        return torch.stack(out).float()  # (E, B, 1)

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
            for w, b, relu in layers[m * depth:(m + 1) * depth]:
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


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source (Alg. 1, soft target update)."""
    tp: list[Tensor] = list(target.parameters())
    sp: list[Tensor] = list(source.parameters())
    torch._foreach_lerp_(tp, sp, tau)


def state_dict_cpu(module: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


MetricSink = Callable[[str, int, float], None]  # (name, step, value)


def train_loop(steps: int, update: Callable[[int], Mapping[str, Tensor | float]],
               metrics_every: int, on_metric: MetricSink | None, progress: bool,
               desc: str, after_step: Callable[[int], None] | None = None) -> dict[str, float]:
    """Run ``update(step)`` for step 1..steps (one optimiser step each). Every
    ``metrics_every`` steps and at the last one, that step's metrics go to ``on_metric``;
    ``after_step(step)`` follows every update (the pipeline's learning-curve evaluations).
    Returns the last metrics reported. The one loop of every learner here."""
    last: dict[str, float] = {}
    it: Iterable[int] = range(1, steps + 1)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, leave=False)
    for step in it:
        metrics = update(step)
        if step % metrics_every == 0 or step == steps:
            last = {k: float(v) for k, v in metrics.items()}
            if on_metric is not None:
                for k, v in last.items():
                    on_metric(k, step, v)
        if after_step is not None:
            after_step(step)
    return last


ModuleT = TypeVar("ModuleT", bound=nn.Module)


def module_from_state(build: Callable[[], ModuleT], state: Mapping[str, Tensor]) -> ModuleT:
    """``build()`` with ``state`` loaded (strict), in eval mode: every checkpoint loader's body.

    Building draws initial weights from torch's default generator, which ``state`` then
    overwrites; the generator is left as it was, or whatever a stage loads before building its
    own networks would change their initialisation (a higoc policy with eta > 0 loads the goal
    model first: docs/findings.md, the eta ablation).
    """
    with torch.random.fork_rng(devices=[]):
        module = build()
    module.load_state_dict(dict(state), strict=True)
    module.eval()
    return module
