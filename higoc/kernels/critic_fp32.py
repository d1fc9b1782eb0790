"""The many-action critic of CQL in fp32 on AVX2+FMA or AVX-512F (higoc/kernels/critic_fp32.c), as
an autograd Function with the signature of higoc.kernels.onednn.EnsembleManyActionsSplit, which
it stands in for where ``available()``: Q_e(s, a) of every member over the B * n rows and, in
backward, every parameter's gradient, the rows in blocks that keep their activations in cache.

Layer 1's state part (x W_state + b0, one row per state) is computed here with torch and its
gradient taken back to W_state and b0 with two small matmuls; the kernel does the rest. The
build is chosen once by what the CPU reports: the AVX-512F variant where it has avx512f, else
the AVX2 one. The mathematics is the C file's, checked against autograd in
tests/kernels/test_critic_fp32.py.
"""

from __future__ import annotations

import ctypes
from typing import Any

import torch
from torch import Tensor

from higoc.kernels import native

_P, _I = ctypes.c_void_p, ctypes.c_int
SOURCE = "higoc/kernels/critic_fp32.c"


class _Call(ctypes.Structure):
    """fp32_call of higoc/kernels/critic_fp32.c."""

    _fields_ = [(name, _I) for name in ("R", "B", "n", "da", "H", "L", "members", "E", "rb", "threads")] + [
        (name, _P)
        for name in (
            "S",
            "acts",
            "w_action",
            "w",
            "b",
            "w_out",
            "b_out",
            "saved",
            "q",
            "gq",
            "dS",
            "dw_action",
            "dw",
            "db",
            "dw_out",
        )
    ]


def _bind(lib: ctypes.CDLL) -> None:
    for f in (lib.higoc_fp32_critic_forward, lib.higoc_fp32_critic_backward):
        f.argtypes = [ctypes.POINTER(_Call)]
        f.restype = _I
    lib.higoc_fp32_panel.restype = _I


_KERNEL = native.VectorKernel("critic_fp32", _bind)
_library = _KERNEL.library
_enabled = True


def variant() -> str | None:
    """Which build runs here: "avx2" or "avx512f" (None where none does)."""
    return _KERNEL.variant()


def why_not() -> str | None:
    """Why the kernel is not in use on this machine (None when it is)."""
    return _KERNEL.why_not()


def use_kernel(enabled: bool) -> bool:
    """Turn the kernel on or off in this process (benchmarks' A/B within one run); returns the
    previous setting. HIGOC_NATIVE=0 turns it off for good."""
    global _enabled
    before, _enabled = _enabled, enabled
    return before


def available(hidden_dim: int) -> bool:
    """Whether the kernel runs here for a critic of this width (a multiple of its panel: 16
    columns on AVX2, 32 on AVX-512)."""
    lib = _library() if _enabled else None
    return lib is not None and hidden_dim % int(lib.higoc_fp32_panel()) == 0


def rows_per_block(hidden_dim: int) -> int:
    """A block's rows: its three (rows, hidden) buffers about 100 KB in L2, beside the weights."""
    return max(48, min(192, 12288 // hidden_dim))


def _ptr(t: Tensor) -> int:
    return int(t.data_ptr())


def _ptrs(ts: list[Tensor]) -> Any:
    """A C array of the tensors' data pointers (the caller keeps it alive across the call)."""
    return (ctypes.c_void_p * max(len(ts), 1))(*[_ptr(t) for t in ts])


class Fp32ManyActions(torch.autograd.Function):
    """Q_e([x, a]) for every member over many (state, action) rows, by higoc/kernels/critic_fp32.c.

    forward(x (G, B, ds) fp32, actions (G, B * n, da) fp32, E, w_state (G*E, ds, h), w_action
    (G*E, da, h), b0 (G*E, 1, h), w_out (G*E, h, 1), b_out (G*E, 1, 1), then (w (G*E, h, h),
    b (G*E, 1, h)) per further hidden layer) -> q (G*E, B * n) fp32, members in G groups of E
    sharing states and actions. The parameters get their gradients; x and the actions none.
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
        lib = _library()
        assert lib is not None, "Fp32ManyActions used where critic_fp32 is not available"
        g, b, ds = x.shape
        members, h = w_state.shape[0], w_state.shape[-1]
        rows = actions.shape[1]
        if rows % b:
            raise ValueError(f"actions: {rows} rows is not a whole number of actions for each of {b} states")
        params = (w_action, w_out, b_out, *hidden)
        for t in params:
            assert t.is_contiguous() and t.dtype == torch.float32, "parameters: contiguous fp32"
        # (G*E, B, ds): each member's states
        xs = x.unsqueeze(1).expand(g, ensemble, b, ds).reshape(members, b, ds)
        S = torch.baddbmm(b0, xs, w_state).contiguous()  # (G*E, B, h)
        acts = actions.contiguous()
        depth = len(hidden) // 2 + 1
        saved = torch.empty((max(depth - 1, 1), members, rows, h))
        q = torch.empty((members, rows))
        call, keep = _call(S, acts, ensemble, params, saved)
        call.q = _ptr(q)
        rc = lib.higoc_fp32_critic_forward(ctypes.byref(call))
        del keep
        if rc != 0:
            raise RuntimeError(f"higoc_fp32_critic_forward returned {rc} (rows {rows}, states {b}, width {h})")
        ctx.ensemble = ensemble
        ctx.saved = saved  # the activations: not an input, so not version-checked
        ctx.save_for_backward(xs, S, acts, *params)
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor | None, ...]:
        lib = _library()
        assert lib is not None
        xs, S, acts, *params = ctx.saved_tensors
        w_action, hidden = params[0], params[3:]
        members, b, h = S.shape
        da, depth = w_action.shape[1], len(hidden) // 2 + 1
        gq = grad_q.float().contiguous()
        dS, dwa, dwo = torch.empty((members, b, h)), torch.empty((members, da, h)), torch.empty((members, h, 1))
        dw = [torch.empty((members, h, h)) for _ in range(depth - 1)]
        db = [torch.empty((members, 1, h)) for _ in range(depth - 1)]
        call, keep = _call(S, acts, ctx.ensemble, params, ctx.saved)
        dw_ptrs, db_ptrs = _ptrs(dw), _ptrs(db)
        call.gq, call.dS, call.dw_action, call.dw_out = _ptr(gq), _ptr(dS), _ptr(dwa), _ptr(dwo)
        call.dw, call.db = ctypes.addressof(dw_ptrs), ctypes.addressof(db_ptrs)
        rc = lib.higoc_fp32_critic_backward(ctypes.byref(call))
        del keep, dw_ptrs, db_ptrs, ctx.saved
        if rc != 0:
            raise RuntimeError(f"higoc_fp32_critic_backward returned {rc}")
        d_state = torch.bmm(xs.transpose(1, 2), dS)  # (G*E, ds, h)
        grads: list[Tensor] = [d_state, dwa, dS.sum(1, keepdim=True), dwo, gq.sum(1).view(members, 1, 1)]
        for w_grad, b_grad in zip(dw, db, strict=True):
            grads += [w_grad, b_grad]
        return (None, None, None, *grads)


def _call(
    S: Tensor, acts: Tensor, ensemble: int, params: tuple[Tensor, ...] | list[Tensor], saved: Tensor
) -> tuple[_Call, Any]:
    """fp32_call for the state parts S (G*E, B, h), the actions (G, R, da), the parameters
    (w_action, w_out, b_out, then w, b per further hidden layer) and the saved activations,
    with the pointer arrays it refers to, to keep alive."""
    w_action, w_out, b_out, *hidden = params
    members, b, h = S.shape
    rows = acts.shape[1]
    w_ptrs, b_ptrs = _ptrs(list(hidden[0::2])), _ptrs(list(hidden[1::2]))
    call = _Call(
        R=rows,
        B=b,
        n=rows // b,
        da=w_action.shape[1],
        H=h,
        L=len(hidden) // 2 + 1,
        members=members,
        E=ensemble,
        rb=rows_per_block(h),
        threads=torch.get_num_threads(),
        S=_ptr(S),
        acts=_ptr(acts),
        w_action=_ptr(w_action),
        w=ctypes.addressof(w_ptrs),
        b=ctypes.addressof(b_ptrs),
        w_out=_ptr(w_out),
        b_out=_ptr(b_out),
        saved=_ptr(saved),
    )
    return call, (w_ptrs, b_ptrs)
