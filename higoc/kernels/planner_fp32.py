"""The CEM planner's segment values in fp32 on AVX2+FMA or AVX-512F (higoc/kernels/planner_fp32.c):
the goal chain g_i = D(g_{i-1}, z_i), the actor's mean action and min_e Q_e over every candidate
and segment of a CEM batch in one C call, on the folded fp32 layers of
higoc.kernels.fused_planner (which uses it where ``available()``).

On one core of the Zen 3 kind the torch path spends a plan in about 60 MKL/oneDNN calls per CEM
iteration (the H sequential decoder steps at 256 rows, the values at 256 H rows) and the torch
ops around them; the kernel runs each block of candidates through the whole chain and all three
networks with its activations in cache, and skips the exact zeros of relu outputs where they
are most of a row (BENCHMARKS.md, "The CEM planner in fp32"). The mathematics is the reference
objective's in another order of sums: tests/kernels/test_planner_fp32.py.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from higoc.kernels import native

SOURCE = "higoc/kernels/planner_fp32.c"
_I, _P = ctypes.c_int, ctypes.c_void_p
_MAX_LAYERS = 8
_MAX_MEMBERS = 8
_MAX_DOT = 4
# rows per block: a block's two (rows, 128) activation buffers (48 KB) in L1/L2 beside the
# weights; on the Zen 3 kind (one thread, H = 7) 24, 48, 96 and 128 rows came within 3 % of
# each other (4.39, 4.34, 4.28, 4.33 ms a driving batch), inside the machine's noise
ROWS_PER_BLOCK = 48


class _MLP(ctypes.Structure):
    """mlp_t of higoc/kernels/planner_fp32.c."""

    _fields_ = [
        ("layers", _I),
        ("col", _I),
        ("k", _I * _MAX_LAYERS),
        ("n", _I * _MAX_LAYERS),
        ("dot_last", _I),
        ("head", _I),
        ("w", _P * _MAX_LAYERS),
        ("b", _P * _MAX_LAYERS),
    ]


class _Call(ctypes.Structure):
    """plan_call of higoc/kernels/planner_fp32.c."""

    _fields_ = [
        (name, _I) for name in ("P", "H", "d", "zd", "da", "hidden", "rb", "threads", "conditional", "members")
    ] + [
        ("s0", _P),
        ("z", _P),
        ("decoder", _MLP),
        ("actor", _MLP),
        ("critic", _MLP * _MAX_MEMBERS),
        ("v", _P),
        ("goals", _P),
        ("prior_weight", ctypes.c_float),
        ("prior_const", ctypes.c_float),
        ("terms", _P),
    ]


def _bind(lib: ctypes.CDLL) -> None:
    lib.higoc_plan_values.argtypes = [ctypes.POINTER(_Call)]
    lib.higoc_plan_values.restype = _I
    lib.higoc_plan_panel.restype = _I


_KERNEL = native.VectorKernel("planner_fp32", _bind)
_library = _KERNEL.library
_enabled = True


def variant() -> str | None:
    """Which build runs here: "avx2" or "avx512f" (None where none does)."""
    return _KERNEL.variant()


def why_not() -> str | None:
    """Why the kernel is not in use on this machine (None when it is)."""
    if not _enabled:
        return "turned off (use_kernel(False))"
    return _KERNEL.why_not()


def use_kernel(enabled: bool) -> bool:
    """Turn the kernel on or off for planners folded from now on (a benchmark's A/B within one
    run); returns the previous setting. HIGOC_NATIVE=0 turns it off for good."""
    global _enabled
    before, _enabled = _enabled, enabled
    return before


def panel() -> int:
    """The packed panel's width: 16 columns on AVX2, 32 on AVX-512 (0 where it does not run)."""
    lib = _library()
    return 0 if lib is None else int(lib.higoc_plan_panel())


# (weight (out, in), bias (out,), relu) fp32, as higoc.kernels.fused_planner folds them
Layer = tuple[Tensor, Tensor, bool]


def supports(decoder: list[Layer], actor: list[Layer], critics: list[list[Layer]], act_dim: int) -> bool:
    """Whether the kernel runs here for these folded layers: relu between layers and none after
    the last, every hidden width a multiple of the panel, at most 8 layers and 8 members, the
    actor's and critics' last layers at most 4 outputs over a width of whole vector pairs."""
    if not _enabled or _library() is None:
        return False
    nr = panel()
    if not critics or len(critics) > _MAX_MEMBERS or act_dim > _MAX_DOT:
        return False
    for layers, narrow in [(decoder, False), (actor, True), *((c, True) for c in critics)]:
        if not 1 < len(layers) <= _MAX_LAYERS:
            return False
        if any(relu != (j < len(layers) - 1) for j, (_, _, relu) in enumerate(layers)):
            return False
        if any(w.dtype != torch.float32 for w, _, _ in layers):
            return False
        if any(w.shape[0] % nr for w, _, _ in layers[:-1]):
            return False
        if narrow and (layers[-1][0].shape[0] > _MAX_DOT or layers[-1][0].shape[1] % nr):
            return False
    return actor[-1][0].shape[0] == act_dim and all(c[-1][0].shape[0] == 1 for c in critics)


def _panels(w: Tensor, nr: int) -> Tensor:
    """A layer's weight (out, in) as the kernel's panels (ceil(out / nr), in, nr), zero-padded."""
    out, k = w.shape
    n = -(-out // nr) * nr
    wt = torch.zeros((k, n))
    wt[:, :out] = w.t()
    return wt.view(k, n // nr, nr).permute(1, 0, 2).contiguous()


@dataclass
class _Bound:
    call: _Call
    keep: list[Tensor]  # the packed weights the call points at


class PlanValues:
    """The objective of a CEM batch by higoc/kernels/planner_fp32.c, for one set of folded fp32
    layers: ``decoder``, ``actor`` (its last layer the mean rows) and each of ``critics``, every
    first layer over the columns ``*_cols`` of fused_planner's row buffer [a | g_prev | g | z_next].

    The kernel's own buffer puts g_prev first, [g_prev | a | g | z_next]: the actor and the
    critics then read one column range from g_prev (the actor with zero weights on a), and at
    the first step, where g_prev (the decoder: g) is s_0 for every candidate, the kernel skips
    those columns and starts from b + s_0 W, computed once a call."""

    def __init__(
        self,
        decoder: list[Layer],
        decoder_cols: slice,
        actor: list[Layer],
        actor_cols: slice,
        critics: list[list[Layer]],
        critic_cols: slice,
        obs_dim: int,
        latent_dim: int,
        act_dim: int,
        conditional: bool,
    ) -> None:
        assert supports(decoder, actor, critics, act_dim)
        nr = panel()
        d, da, zd = obs_dim, act_dim, latent_dim
        width = da + 2 * d + zd
        # the kernel's column j holds fused_planner's column perm[j]
        perm = torch.tensor([da + j for j in range(d)] + list(range(da)) + list(range(da + d, width)))
        keep: list[Tensor] = []

        def relaid(layers: list[Layer], cols: slice) -> tuple[list[Layer], int]:
            """The first layer over the kernel's columns, from the first it reads -> (layers, col)."""
            w, b, relu = layers[0]
            full = torch.zeros((w.shape[0], width))
            full[:, cols] = w.detach().float()
            used = [j for j in range(width) if cols.start <= int(perm[j]) < cols.stop]
            lo, hi = used[0], used[-1] + 1
            return [(full[:, perm][:, lo:hi].contiguous(), b, relu), *layers[1:]], lo

        def mlp(layers: list[Layer], cols: slice, dot_last: bool, head_at: int) -> _MLP:
            layers, col = relaid(layers, cols)
            m = _MLP(layers=len(layers), col=col, dot_last=int(dot_last), head=d if col == head_at else 0)
            for j, (w, b, _) in enumerate(layers):
                w, b = w.detach().float(), b.detach().float()
                if dot_last and j == len(layers) - 1:
                    packed, bias = w.contiguous(), b.contiguous()
                    m.n[j] = w.shape[0]
                else:
                    packed = _panels(w, nr)
                    bias = torch.zeros(packed.shape[0] * nr)
                    bias[: b.shape[0]] = b
                    m.n[j] = packed.shape[0] * nr
                m.k[j] = w.shape[1]
                keep.extend([packed, bias])
                m.w[j], m.b[j] = packed.data_ptr(), bias.data_ptr()
            return m

        hidden = max(int(w.shape[0]) for layers in (decoder, actor, *critics) for w, _, _ in layers[:-1])
        call = _Call(
            d=d,
            zd=zd,
            da=da,
            hidden=hidden,
            rb=ROWS_PER_BLOCK,
            conditional=int(conditional),
            members=len(critics),
            # the decoder's first step reads g = s_0 (the CVAE; the VAE reads z alone), the values' g_prev = s_0
            decoder=mlp(decoder, decoder_cols, False, head_at=d + da),
            actor=mlp(actor, actor_cols, True, head_at=0),
        )
        for e, layers in enumerate(critics):
            call.critic[e] = mlp(layers, critic_cols, True, head_at=0)
        self._bound = _Bound(call, keep)
        self.obs_dim = obs_dim

    def __call__(self, s0_n: Tensor, z: Tensor, prior_weight: float, values: Tensor, goals: Tensor) -> Tensor:
        """The objective of plan_objective for latents z (P, H, zd) from s0_n (obs,) with the
        prior's weight lambda: (4, P) fp32, its terms first_segment_value, later_segment_values,
        latent_prior and J. Writes the segment values into ``values`` (H, P) and the goals into
        ``goals`` (H + 1, P, obs) (g_0 = s_0, then g_1..g_H), both fp32 and contiguous."""
        lib = _library()
        assert lib is not None
        p, h, zd = z.shape
        z = z.detach().float().contiguous()
        s0 = s0_n.detach().float().contiguous()
        assert values.shape == (h, p) and goals.shape == (h + 1, p, self.obs_dim)
        assert values.is_contiguous() and goals.is_contiguous()
        terms = torch.empty((4, p))
        call = self._bound.call
        call.P, call.H, call.threads = p, h, torch.get_num_threads()
        call.s0, call.z, call.v, call.goals = s0.data_ptr(), z.data_ptr(), values.data_ptr(), goals.data_ptr()
        call.terms = terms.data_ptr()
        call.prior_weight = prior_weight
        call.prior_const = -0.5 * prior_weight * h * zd * math.log(2 * math.pi)
        rc = lib.higoc_plan_values(ctypes.byref(call))
        if rc != 0:
            raise RuntimeError(f"higoc_plan_values returned {rc} (candidates {p}, segments {h})")
        return terms
