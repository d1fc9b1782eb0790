"""Network building blocks shared by the goal models, the CQL learners, IRIS and the planner.

Everything here is plain PyTorch: an observation normaliser (dataset statistics, kept in each
checkpoint), MLPs, a tanh-Gaussian actor, and the twin critics as one batched ensemble.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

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


_FUSED_LINEAR = _has_fused_linear()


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


def linear_act(x: Tensor, weight: Tensor, bias: Tensor, relu: bool) -> Tensor:
    """relu(x W^T + b) (or without relu), weight (out, in); inference only (no autograd).

    In bf16 it is one oneDNN call with the relu fused: that saves a pass over the activations,
    which costs as much as the matmul itself at bf16 on AMX. In fp32 MKL's plain linear is
    faster at the planner's small shapes (measured: 24 vs 45 us at 256x43x128).
    """
    if _FUSED_LINEAR and x.dtype == torch.bfloat16:
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    y = nn.functional.linear(x, weight, bias)
    return torch.relu_(y) if relu else y


class LinearReLU(torch.autograd.Function):
    """relu(x W^T + b) as one fused oneDNN call, weight (out, in); the backward is what autograd
    would compute for linear then relu (the relu mask from the saved output)."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        y = torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")
        ctx.save_for_backward(x, weight, y)
        return y

    @staticmethod
    def backward(ctx: Any, grad_y: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, weight, y = ctx.saved_tensors
        g = torch.ops.aten.threshold_backward(grad_y, y, 0)  # (R, out)
        grad_x = g @ weight if ctx.needs_input_grad[0] else None  # (R, in)
        grad_w = g.t() @ x if ctx.needs_input_grad[1] else None  # (out, in)
        grad_b = g.sum(0) if ctx.needs_input_grad[2] else None  # (out,)
        return grad_x, grad_w, grad_b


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
        e = self.ensemble
        b, n, a = actions.shape
        if n == 1:
            return self._forward_one(x, actions[:, 0])
        # measured (bf16 CQL step at 2x256, batch 256, n 10): on one thread the fused per-member
        # path is 8 % faster; on two, the batched kernels below are 10 % faster
        if _FUSED_LINEAR and x.device.type == "cpu" and torch.get_num_threads() == 1:
            return self._forward_many_fused(x, actions)
        hs = torch.baddbmm(self.b0, x.unsqueeze(0).expand(e, b, x.shape[-1]), self.w_state)  # (E, B, h)
        ha = torch.bmm(actions.reshape(1, b * n, a).expand(e, b * n, a), self.w_action)  # (E, B*n, h)
        h = torch.relu(hs.unsqueeze(2) + ha.view(e, b, n, -1))  # (E, B, n, h)
        h = h.view(e, b * n, -1)  # (E, B*n, h)
        for w, bias in zip(self.weights, self.biases, strict=True):
            h = torch.relu(torch.baddbmm(bias, h, w))
        q = torch.baddbmm(self.b_out, h, self.w_out)  # (E, B*n, 1)
        return q.view(e, b, n).float()

    def _forward_many_fused(self, x: Tensor, actions: Tensor) -> Tensor:
        """forward for many actions per state (CQL's sampled actions) on one CPU thread, per
        member: [x, a] (B*n, ds + da) against [W_state; W_action] and every hidden layer as one
        fused oneDNN linear+relu with a hand-written backward (LinearReLU).

        Measured against the split first layer (x's part once per state, broadcast over n): the
        K = ds + da matmul over B*n rows costs what the K = da matmul plus the broadcast add
        cost, and fusing the relu into it saves a pass over (B*n, hidden), on one thread the
        dearest thing in a bf16 step. -> (E, B, n)
        """
        e = self.ensemble
        b, n, a = actions.shape
        dtype = compute_dtype_now(x)
        with torch.autocast("cpu", enabled=False):
            xa = torch.cat([x.unsqueeze(1).expand(b, n, x.shape[-1]).to(dtype), actions.to(dtype)], dim=-1)
            xa = xa.reshape(b * n, -1)  # (B*n, ds + da)
            out = []
            for m in range(e):
                w0 = torch.cat([self.w_state[m], self.w_action[m]], 0).t().to(dtype)  # (h, ds + da)
                h = LinearReLU.apply(xa, w0, self.b0[m, 0].to(dtype))  # (B*n, h)
                for w, bias in zip(self.weights, self.biases, strict=True):
                    h = LinearReLU.apply(h, w[m].t().to(dtype), bias[m, 0].to(dtype))
                out.append(torch.addmm(self.b_out[m].to(dtype), h, self.w_out[m].to(dtype)))  # (B*n, 1)
        return torch.stack(out).view(e, b, n).float()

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
               desc: str) -> dict[str, float]:
    """Run ``update(step)`` for step 1..steps (one optimiser step each). Every
    ``metrics_every`` steps and at the last one, that step's metrics go to ``on_metric``;
    returns the last ones reported. The one loop of every learner here."""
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
    return last


def load_state(module: nn.Module, state: Mapping[str, Tensor]) -> None:
    module.load_state_dict(dict(state), strict=True)
