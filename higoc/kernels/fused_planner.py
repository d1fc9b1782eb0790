"""Fused inference for the CEM planner (higoc.planning.planner, paper eq. 4): the same objective as
SubgoalPlanner's reference one, in fewer, larger kernels on weights folded once per weight version.

The reference objective decodes the chain g_i = D(g_{i-1}, z_i) and scores every segment with
V(x, g) = min_e Q_e(x, pi(x, g, N), g, N) through the nets' general forward passes; on one CPU
thread that is about 90 small kernels per CEM iteration, and per-kernel overhead, not FLOPs,
decides a bf16 plan's latency. Here:

- the features [x, g - x, k/N] (k = N throughout a plan) and the map from the goal model's
  normalisation to the policy's (x_p = s * x + c per dimension) are folded into the first layers
  of the actor and the critics: W [x_p; g_p - x_p; k/N] + b
  = diag(s)(W_x - W_d) x + diag(s) W_d g + (b + W_k k/N + W_x c), once per weight version;
- every first layer reads one input buffer of rows (i = 0..H, sample p) and columns
  [a_i | g_{i-1} | g_i | z_{i+1}]: row i holds segment i (g_{i-1} -> g_i and its action a_i)
  and the next latent, so decoder step i + 1 reads [g_i, z_{i+1}] from row i. z is written in
  once per batch, each decoded goal once per step (all the segments' starts in one copy after
  the chain), pi's mean action once. The decoder reads the last two blocks, the actor the
  middle two, the critics the first three: no per-layer concatenation or cast is left, and the
  value has no feature tensor. fp32 (MKL) reads those column ranges in place; bf16 (oneDNN: 20
  us slower on a strided input at 1792 rows, no slower at K = 80 than at K = 70) reads whole
  rows against weights with zero columns;
- bf16 weights are packed into oneDNN's blocked layout once (2-4 us a call);
- in bf16 on a CPU with AMX, each MLP of a plan (the CVAE decoder at every chain step, the
  actor and each critic at every CEM iteration) is one call of higoc/kernels/amx.c's MLP forward
  (higoc.kernels.amx.PackedMLP) bound once per plan to the buffer's columns, instead of one oneDNN
  call per layer (about 18 us each before any arithmetic): H = 7 plans in about 5 ms instead
  of 10 (BENCHMARKS.md);
- in fp32 on a CPU with AVX2+FMA (or AVX-512F), the whole batch (the chain, the actor and every
  critic at every step) is one call of higoc/kernels/planner_fp32.c, which runs each block of
  48 candidates through all of it with its activations in cache (higoc.kernels.planner_fp32);
- the actor's last layer keeps only its mean rows (the value reads tanh(mean) alone);
- the best sequence's sub-goals are kept from the batch that scored it (no decode afterwards).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from higoc.algos.cql import CQLNets
from higoc.algos.goal_models import GoalModel
from higoc.algos.nets import MLP, EnsembleCritic, TanhGaussianActor
from higoc.kernels import amx, planner_fp32
from higoc.kernels.onednn import HAS_FUSED_LINEAR, FastEnsembleCritic, fused_bf16_runs, mlp_layers
from higoc.planning.cem import CEMResult, cem_maximize
from higoc.planning.planner import GoalValue, SubgoalPlanner, same_normalizer

# (weight (out, in), bias (out,), relu) in the compute dtype; a bf16 weight may be a packed
# oneDNN tensor, which only torch.ops.mkldnn._linear_pointwise reads
Layer = tuple[Tensor, Tensor, bool]

# bf16 through oneDNN only where its bf16 inner product runs (AVX-512 and up); elsewhere torch's
# own linear, which computes the same bf16 products (slowly: such a CPU should plan in fp32)
_BF16_FUSED = fused_bf16_runs()
_PACK = _BF16_FUSED and hasattr(torch.ops.mkldnn, "_reorder_linear_weight")
# Measured on one thread (fp32, us): at the planner's 1792-row layers oneDNN's fused linear+relu
# beats MKL's linear plus a separate relu (399 vs 418 at 1792x128x128); at the chain's 256-row
# layers MKL wins (26 vs 39 at 256x35x128). bf16 always goes through oneDNN.
_FP32_FUSED_MIN_ROWS = 1024
# the resolved overload, called directly and not through nets.linear_act: the planner makes
# 30 of these calls per CEM iteration, and the detour costs 0.1-0.25 ms a bf16 plan at H = 7
# (measured, 9.3 against 9.1 ms)
_LINEAR_POINTWISE = torch.ops.mkldnn._linear_pointwise.default if HAS_FUSED_LINEAR else None
_POST = {True: "relu", False: "none"}
_NO_SCALARS: list[float] = []


def _linear(x: Tensor, w: Tensor, b: Tensor, relu: bool) -> Tensor:
    """relu(x W^T + b) (or without relu), inference only; the fastest kernel for the shape."""
    if _LINEAR_POINTWISE is not None and (
        (x.dtype == torch.bfloat16 and _BF16_FUSED)
        or (x.dtype == torch.float32 and x.shape[0] >= _FP32_FUSED_MIN_ROWS and x.is_contiguous())
    ):
        return _LINEAR_POINTWISE(x, w, b, _POST[relu], _NO_SCALARS, "")
    y = nn.functional.linear(x, w, b)
    return torch.relu_(y) if relu else y


def _narrow_out(x: Tensor, w: Tensor, b: Tensor, post: str = "none") -> Tensor:
    """post(x W^T + b) for a layer of 1 or 2 outputs, post "none" or "tanh", as (out, R): in fp32
    MKL computes W x^T five times faster than x W^T at this shape (15 vs 70 us at 1792x128x2)."""
    if x.dtype == torch.float32 or _LINEAR_POINTWISE is None or not _BF16_FUSED:
        y = torch.mm(w, x.t()).add_(b.unsqueeze(1))  # (out, R)
        y = torch.tanh_(y) if post == "tanh" else y
        return y.to(x.dtype)
    # oneDNN's fused tanh costs more than a separate one on these two columns (41 vs 30 + 3 us);
    # the tanh goes before the transpose: on the strided view it is 4x slower
    y = _LINEAR_POINTWISE(x, w, b, "none", _NO_SCALARS, "")  # (R, out)
    return (torch.tanh_(y) if post == "tanh" else y).t()  # (out, R), a view


@dataclass(frozen=True)
class _Folded:
    """The planner's weights for one weight version, compute dtype and batch shape. Each first
    layer reads the columns ``*_cols`` of the input buffer [a_i | g_{i-1} | g_i | z_{i+1}]."""

    decoder: list[Layer]
    decoder_cols: slice
    decoder_amx: amx.PackedMLP | None  # the CVAE decoder for higoc/kernels/amx.c (bf16, AMX), else None
    actor: list[Layer]  # folded first layer, hidden layers, mean rows of the last
    actor_cols: slice
    critics: list[list[Layer]]  # per member: folded first layer, hidden layers, output layer
    critic_cols: slice
    values_amx: tuple[amx.PackedMLP, list[amx.PackedMLP]] | None  # actor and critics for higoc/kernels/amx.c
    # fp32 where higoc/kernels/planner_fp32.c runs: the chain and every value in one C call a batch
    values_fp32: planner_fp32.PlanValues | None = None


@dataclass(frozen=True)
class Scratch:
    """FusedObjective's buffers for one batch shape and their views, made once per plan: the
    input buffer (H + 1, P, [a_i | g_{i-1} | g_i | z_{i+1}]) and the fp32 goals (H + 1, P, obs)."""

    buf: Tensor
    goals: Tensor
    goal_steps: list[Tensor]  # goals[i], (P, obs)
    latents: Tensor  # (H, P, zd): z_1..z_H in rows 0..H-1
    goal_cols: list[Tensor]  # buf[i, :, g], (P, obs)
    all_goal_cols: Tensor  # (H, P, obs): rows 1..H
    starts: Tensor  # (H, P, obs): the g_{i-1} columns of rows 1..H
    starts_src: Tensor  # (H, P, obs): the g columns of rows 0..H-1
    decoder_in: list[Tensor]  # per step, the columns the decoder reads (one entry for the VAE)
    decoder_calls: list[amx.MLPCall] | None  # per step, the decoder on decoder_in[i]; all into one (P, obs) fp32
    actor_in: Tensor  # (H*P, read)
    actions: Tensor  # (H*P, act)
    critic_in: Tensor  # (H*P, read)
    values_calls: tuple[amx.MLPCall, list[amx.MLPCall]] | None  # actor (the mean before tanh), critics: fp32 outs
    values: Tensor  # (H, P) fp32: the segment values of higoc/kernels/planner_fp32.c


def _params_key(modules: tuple[nn.Module, ...]) -> tuple[object, ...]:
    # _version is bumped by every in-place update (optimiser steps, polyak, load_state_dict,
    # .copy_ under no_grad); the storage pointer catches a parameter or buffer replaced outright
    return tuple((t.data_ptr(), t._version) for m in modules for t in (*m.parameters(), *m.buffers()))


def _first_layer_fold(
    w_in_out: Tensor, bias: Tensor, obs_dim: int, scale: Tensor, shift: Tensor, k_over_n: Tensor
) -> tuple[Tensor, Tensor]:
    """A layer on [x_p, g_p - x_p, k/N] (in, out) -> the same layer on [x, g] (2 obs, out) and its
    bias, with x_p = scale * x + shift (the goal model's normalisation mapped to the policy's)."""
    w_x, w_d, w_k = w_in_out[:obs_dim], w_in_out[obs_dim : 2 * obs_dim], w_in_out[2 * obs_dim]
    folded = torch.cat([scale.unsqueeze(1) * (w_x - w_d), scale.unsqueeze(1) * w_d], 0)  # (2 obs, out)
    return folded, bias + k_over_n * w_k + shift @ w_x


class FusedObjective:
    """SubgoalPlanner's objective (paper eq. 4) for a GoalModel and a GoalValue, on CPU.

    ``evaluate(s0_n, z, dtype)`` returns what the reference objective returns, (P,) totals and
    the named terms, and the decoded goals, from one fused pass (see the module docstring).
    Weights are folded on first use and again whenever a parameter or buffer of the goal model
    or the nets changes.
    """

    def __init__(self, goal_model: GoalModel, value: GoalValue, prior_weight: float) -> None:
        self.goal_model = goal_model
        self.value = value
        self.prior_weight = prior_weight
        self._cache: tuple[tuple[object, ...], _Folded] | None = None
        self._scratch: tuple[object, Scratch] | None = None  # (the weights it was made for, buffers)

    @classmethod
    def for_planner(cls, goal_model: object, value: object, prior_weight: float) -> FusedObjective | None:
        """The fused objective where it computes exactly the reference one, else None: the
        planner's goal model is a GoalModel (decode_n not replaced) and its value a GoalValue
        over that goal model and CQL's networks (CQLNets: the IQL low level's V(x, g) is another
        network, which this kernel does not compute) with their own actor and critic classes,
        every weight on CPU."""
        if not (isinstance(goal_model, GoalModel) and isinstance(value, GoalValue)):
            return None
        if "decode_n" in goal_model.__dict__ or type(goal_model).decode_n is not GoalModel.decode_n:
            return None
        if value.goal_model is not goal_model or not isinstance(goal_model.decoder, MLP):
            return None
        nets = value.nets
        if not isinstance(nets, CQLNets):
            return None
        if type(nets).value_n is not CQLNets.value_n or type(nets).features_n is not CQLNets.features_n:
            return None
        if type(nets.actor) is not TanhGaussianActor or type(nets.critic) not in (EnsembleCritic, FastEnsembleCritic):
            return None
        if not isinstance(nets.actor.trunk, MLP):
            return None
        mods = (goal_model, value.nets.actor, value.nets.critic, value.nets.normalizer)
        if not all(t.device.type == "cpu" for m in mods for t in (*m.parameters(), *m.buffers())):
            return None
        return cls(goal_model, value, prior_weight)

    # -- weights ----------------------------------------------------------------------------

    def _columns(self) -> list[int]:
        """Widths of the input buffer's column blocks: a_i, g_{i-1}, g_i, z_{i+1}."""
        d = self.goal_model.spec.obs_dim
        return [self.value.nets.spec.act_dim, d, d, self.goal_model.latent_dim]

    def weights(self, dtype: torch.dtype, population: int, horizon: int) -> _Folded:
        """The folded weights for the current parameters (checking them costs ~50 us: once per
        plan, not per CEM iteration, is enough while nothing trains)."""
        nets, gm = self.value.nets, self.goal_model
        key = (
            dtype,
            population,
            horizon,
            *_params_key((gm.decoder, gm.normalizer, nets.actor, nets.critic, nets.normalizer)),
        )
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        with torch.no_grad(), torch.autocast("cpu", enabled=False):
            folded = self._fold(dtype, population, horizon)
        self._cache = (key, folded)
        return folded

    def _fold(self, dtype: torch.dtype, population: int, horizon: int) -> _Folded:
        nets, gm = self.value.nets, self.goal_model
        a_dim, d, _, zd = self._columns()
        if same_normalizer(nets.normalizer, gm.normalizer):
            scale, shift = torch.ones(d), torch.zeros(d)
        else:  # x_p = (x * std_gm + mean_gm - mean_p) / std_p
            scale = gm.normalizer.std / nets.normalizer.std
            shift = (gm.normalizer.mean - nets.normalizer.mean) / nets.normalizer.std
        # k / N as goal_features computes it, in fp32
        k_over_n = torch.tensor(float(self.value.goal_period)) / nets.spec.goal_period
        whole_rows = dtype != torch.float32  # see the module docstring

        def on_buffer(blocks: list[Tensor | None]) -> tuple[Tensor, slice]:
            """A first layer's weight blocks (out, width of block) over [a, g_prev, g, z_next] ->
            its weight over the columns it reads (all of them in bf16, zeros where unread)."""
            used = [j for j, blk in enumerate(blocks) if blk is not None]
            lo, hi = (0, len(blocks)) if whole_rows else (used[0], used[-1] + 1)
            out = next(blk for blk in blocks if blk is not None).shape[0]
            widths = self._columns()
            w = torch.cat(
                [
                    blk if blk is not None else torch.zeros(out, widths[j])
                    for j, blk in enumerate(blocks)
                    if lo <= j < hi
                ],
                1,
            )
            return w, slice(sum(widths[:lo]), sum(widths[:hi]))

        def cast(layers: list[tuple[Tensor, Tensor, bool]], rows: int) -> list[Layer]:
            out = []
            for w, b, r in layers:
                w = w.detach().to(dtype).contiguous()
                if _PACK and dtype == torch.bfloat16:
                    w = torch.ops.mkldnn._reorder_linear_weight(w, rows)
                out.append((w, b.detach().to(dtype).contiguous(), r))
            return out

        dec = mlp_layers(gm.decoder)
        w1 = dec[0][0].detach()  # (hidden, [obs +] zd) on [g_{i-1},] z
        w1, decoder_cols = on_buffer(
            [None, None, w1[:, :d], w1[:, d:]] if gm.spec.conditional else [None, None, None, w1]
        )
        dec_rows = population if gm.spec.conditional else population * horizon
        decoder = cast([(w1, dec[0][1], dec[0][2]), *dec[1:]], dec_rows)
        # the CVAE's chain is H sequential steps at P rows, where oneDNN's cost per call dominates:
        # one higoc/kernels/amx.c call a step instead of one oneDNN call a layer
        use_amx = dtype == torch.bfloat16 and amx.mlp_available()
        decoder_amx = amx.PackedMLP([(w1, dec[0][1], dec[0][2]), *dec[1:]]) if use_amx and gm.spec.conditional else None

        rows = population * horizon
        act = mlp_layers(nets.actor.trunk)
        w0, b0 = _first_layer_fold(act[0][0].detach().t(), act[0][1].detach(), d, scale, shift, k_over_n)
        w0, actor_cols = on_buffer([None, w0[:d].t(), w0[d:].t(), None])
        w_last, b_last, _ = act[-1]
        actor = cast([(w0, b0, True), *act[1:-1], (w_last[:a_dim], b_last[:a_dim], False)], rows)  # mean rows only

        actor_fp32 = [(w0, b0, True), *act[1:-1], (w_last[:a_dim], b_last[:a_dim], False)]
        c = nets.critic
        critics, critic_cols, critics_fp32 = [], slice(0), []
        for m in range(c.ensemble):
            ws, bs = _first_layer_fold(c.w_state[m].detach(), c.b0[m, 0].detach(), d, scale, shift, k_over_n)
            w_first, critic_cols = on_buffer([c.w_action[m].detach().t(), ws[:d].t(), ws[d:].t(), None])
            rest = [(w[m].t(), b[m, 0], True) for w, b in zip(c.weights, c.biases, strict=True)]
            critics_fp32.append([(w_first, bs, True), *rest, (c.w_out[m].t(), c.b_out[m, 0], False)])
            critics.append(cast(critics_fp32[-1], rows))
        # the values' MLPs at H*P rows: one higoc/kernels/amx.c call each instead of one oneDNN call a layer
        values_amx = None
        if use_amx:
            values_amx = (amx.PackedMLP(actor_fp32), [amx.PackedMLP(layers) for layers in critics_fp32])
        values_fp32 = None
        if dtype == torch.float32 and planner_fp32.supports(decoder, actor_fp32, critics_fp32, a_dim):
            values_fp32 = planner_fp32.PlanValues(
                decoder,
                decoder_cols,
                actor_fp32,
                actor_cols,
                critics_fp32,
                critic_cols,
                obs_dim=d,
                latent_dim=zd,
                act_dim=a_dim,
                conditional=gm.spec.conditional,
            )
        return _Folded(
            decoder=decoder,
            decoder_cols=decoder_cols,
            decoder_amx=decoder_amx,
            actor=actor,
            actor_cols=actor_cols,
            values_amx=values_amx,
            critics=critics,
            critic_cols=critic_cols,
            values_fp32=values_fp32,
        )

    # -- the objective ----------------------------------------------------------------------

    def scratch(self, weights: _Folded, population: int, horizon: int) -> Scratch:
        """Buffers (and their views) for evaluate calls on batches of this shape, reused by each:
        the goals that evaluate returns then live in them until its next call."""
        dtype = weights.decoder[0][1].dtype
        a_dim, d, _, zd = self._columns()
        h, p = horizon, population
        buf = torch.zeros((h + 1, p, sum(self._columns())), dtype=dtype)  # (H + 1, P, [a | g_prev | g | z_next])
        goals = torch.empty((h + 1, p, d))  # (H + 1, P, obs) fp32: g_0 = s_0, then g_1..g_H
        prev, goal = slice(a_dim, a_dim + d), slice(a_dim + d, a_dim + 2 * d)  # buf's g_{i-1} and g_i columns
        rows = buf[1:].view(h * p, -1)  # (H*P, width): segments 1..H
        if self.goal_model.spec.conditional:
            decoder_in = [buf[i, :, weights.decoder_cols] for i in range(h)]  # (P, read): [g_i, z_{i+1}]
        else:  # the VAE ignores g_{i-1}: all H goals at once
            decoder_in = [buf[:h].view(h * p, -1)[:, weights.decoder_cols]]  # (H*P, read): z_1..z_H
        decoder_calls = None
        if weights.decoder_amx is not None:
            decoder_out = torch.empty((p, d))
            decoder_calls = [weights.decoder_amx.bind(x, decoder_out) for x in decoder_in]
        actor_in, critic_in = rows[:, weights.actor_cols], rows[:, weights.critic_cols]
        values_calls = None
        if weights.values_amx is not None:
            actor_amx, critics_amx = weights.values_amx
            values_calls = (
                actor_amx.bind(actor_in, torch.empty((h * p, a_dim))),
                [m.bind(critic_in, torch.empty((h * p, 1))) for m in critics_amx],
            )
        return Scratch(
            buf=buf,
            goals=goals,
            goal_steps=list(goals.unbind(0)),
            latents=buf[:h, :, -zd:],
            goal_cols=list(buf[:, :, goal].unbind(0)),
            all_goal_cols=buf[1:, :, goal],
            starts=buf[1:, :, prev],
            starts_src=buf[:-1, :, goal],
            decoder_in=decoder_in,
            decoder_calls=decoder_calls,
            actor_in=actor_in,
            actions=rows[:, :a_dim],
            critic_in=critic_in,
            values_calls=values_calls,
            values=torch.empty((h, p)),
        )

    def _decode(self, fw: _Folded, sc: Scratch, s0_n: Tensor) -> None:
        """g_0..g_H of decode_chain into sc.goals (fp32) and buf's goal columns."""
        g = sc.goal_steps
        g[0].copy_(s0_n)
        sc.goal_cols[0].copy_(s0_n)
        if not self.goal_model.spec.conditional:
            x = sc.decoder_in[0]
            for w, b, relu in fw.decoder:
                x = _linear(x, w, b, relu)
            x = x.view(sc.all_goal_cols.shape)  # (H, P, obs)
            sc.goals[1:].copy_(x)
            sc.all_goal_cols.copy_(x)
        elif sc.decoder_calls is not None:
            for i, call in enumerate(sc.decoder_calls):
                call()  # the decoder on [g_i, z_{i+1}] into call.out, fp32
                torch.add(g[i], call.out, out=g[i + 1])
                sc.goal_cols[i + 1].copy_(g[i + 1])
        else:
            for i, x in enumerate(sc.decoder_in):
                for w, b, relu in fw.decoder:
                    x = _linear(x, w, b, relu)
                # the CVAE's residual g_{i+1} = g_i + f(g_i, z_{i+1}), in fp32 as the autocast reference keeps it
                torch.add(g[i], x, out=g[i + 1])
                sc.goal_cols[i + 1].copy_(g[i + 1])
        sc.starts.copy_(sc.starts_src)  # every segment's start: g_0..g_{H-1}

    def _values(self, fw: _Folded, sc: Scratch) -> Tensor:
        """V(g_{i-1}, g_i) for i = 1..H from the filled buffer -> (H, P) fp32."""
        if sc.values_calls is not None:
            actor_call, critic_calls = sc.values_calls
            actor_call()
            sc.actions.copy_(torch.tanh_(actor_call.out))  # pi's mean action
            q_amx: Tensor | None = None
            for call in critic_calls:
                call()
                # a copy first: the returned terms outlive the next call's writes into call.out
                q_amx = call.out.clone() if q_amx is None else torch.minimum(q_amx, call.out)
            assert q_amx is not None
            return q_amx.view(sc.latents.shape[:2])  # (H, P)
        x = sc.actor_in
        for w, b, relu in fw.actor[:-1]:
            x = _linear(x, w, b, relu)
        w, b, _ = fw.actor[-1]
        sc.actions.copy_(_narrow_out(x, w, b, "tanh").t())  # pi's mean action
        q: Tensor | None = None
        for layers in fw.critics:  # member by member: the smaller working set is faster (measured)
            x = sc.critic_in
            for w, b, relu in layers[:-1]:
                x = _linear(x, w, b, relu)
            w, b, _ = layers[-1]
            q_m = _narrow_out(x, w, b)[0]  # (H*P,)
            q = q_m if q is None else torch.minimum(q, q_m)
        assert q is not None
        return q.float().view(sc.latents.shape[:2])  # (H, P)

    def evaluate(
        self,
        s0_n: Tensor,
        z: Tensor,
        dtype: torch.dtype,
        weights: _Folded | None = None,
        scratch: Scratch | None = None,
    ) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        """The reference objective's (totals (P,), named terms) and the goals g_0..g_H
        (H + 1, P, obs) fp32, for z (P, H, zd) from s0_n (obs,). ``weights`` from
        ``self.weights(dtype, P, H)`` of the current parameters and ``scratch`` from
        ``self.scratch(weights, P, H)``, or None for fresh ones."""
        p, h, zd = z.shape
        with torch.autocast("cpu", enabled=False):
            fw = weights if weights is not None else self.weights(dtype, p, h)
            sc = scratch if scratch is not None else self.scratch(fw, p, h)
            if fw.values_fp32 is not None:  # the terms too, in the C kernel
                out = fw.values_fp32(s0_n, z, self.prior_weight, sc.values, sc.goals)  # (4, P)
                names = ("first_segment_value", "later_segment_values", "latent_prior")
                return out[3], dict(zip(names, out[:3], strict=True)), sc.goals
            sc.latents.copy_(z.transpose(0, 1))
            self._decode(fw, sc, s0_n)
            v = self._values(fw, sc)  # (H, P)
        # lambda * sum_i log N(z_i; 0, I) = -lambda/2 (|z|^2 + H zd log 2 pi), in one rsub
        z_flat = z.reshape(p, h * zd)
        prior = torch.rsub(
            torch.linalg.vecdot(z_flat, z_flat),
            -0.5 * self.prior_weight * h * zd * math.log(2 * math.pi),
            alpha=0.5 * self.prior_weight,
        )
        terms = {"first_segment_value": v[0], "later_segment_values": v[1:].sum(0), "latent_prior": prior}
        total = terms["first_segment_value"] + terms["later_segment_values"] + terms["latent_prior"]
        return total, terms, sc.goals

    # -- the planner's search ---------------------------------------------------------------

    def search(self, planner: SubgoalPlanner, s0_n: Tensor, mean: Tensor, std: Tensor) -> tuple[CEMResult, Tensor]:
        """The planner's CEM on this objective; the best sequence's sub-goals come from the batch
        that scored it, not from decoding it again. -> (result, goals (H, obs))"""
        dtype = torch.bfloat16 if planner.compute_dtype == "bfloat16" else torch.float32
        batch_goals: list[Tensor] = []  # g_0..g_H (H + 1, P, obs) of the last batch
        best: list[Tensor] = []
        weights = self.weights(dtype, planner.population, planner.horizon)  # parameters are frozen here
        if self._scratch is None or self._scratch[0] is not weights:  # kept across plans: warm in cache
            self._scratch = (weights, self.scratch(weights, planner.population, planner.horizon))
        scratch = self._scratch[1]

        def score(z: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
            total, terms, goals = self.evaluate(s0_n, z, dtype, weights, scratch)
            batch_goals[:] = [goals]
            return total, terms

        def keep(i: int) -> None:
            best[:] = [batch_goals[0][1:, i].clone()]  # (H, obs); the scratch is reused by the next batch

        res = cem_maximize(
            score, mean, std, planner.population, planner.elites, planner.iterations, planner.generator, on_best=keep
        )
        if not best:  # no finite score: res.latents is the sampling mean, decode it as the reference does
            _, _, goals = self.evaluate(s0_n, res.latents.unsqueeze(0), dtype)
            return res, goals[1:, 0]
        return res, best[0]
