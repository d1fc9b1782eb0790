"""The many-action critic of CQL in bf16 on AMX tiles (higoc/critic_amx.c), as an autograd
Function with the signature of higoc.nets.EnsembleManyActions, which it stands in for where
``available()``: the forward Q_e(s, a) of every member over the B(3n + 1) rows and, in
backward, every parameter's gradient, in one pass over the rows that keeps each block of
activations in cache.

This module only reshapes: weights into the kernel's layouts (bf16, "vnni" pairs for AMX's
second operand, transposes), rows padded to multiples of 32, gradients back into the
parameters' shapes. The mathematics is the C file's, checked against autograd in
tests/bench/test_fast_paths.py.
"""

from __future__ import annotations

import ctypes
from typing import Any

import torch
from torch import Tensor

from higoc import native

_P, _I = ctypes.c_void_p, ctypes.c_int
_lib: ctypes.CDLL | None = None
_tried = False


def _library() -> ctypes.CDLL | None:
    global _lib, _tried
    if not _tried:
        _tried = True
        lib = native.load("critic_amx")
        if lib is not None:
            lib.higoc_critic_forward.argtypes = [_P, _I, _I, _I, _I, _I, _P, _P, _P, _P, _P, _P, _I]
            lib.higoc_critic_backward.argtypes = [_P, _I, _I, _I, _I, _I, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P,
                                                  _P, _P, _I]
            for f in (lib.higoc_critic_forward, lib.higoc_critic_backward):
                f.restype = _I
        _lib = lib
    return _lib


def available(hidden_dim: int, ensemble: int) -> bool:
    """Whether the kernel runs here for a critic of this width (a multiple of 32) and size."""
    return hidden_dim % 32 == 0 and 1 <= ensemble <= 64 and _library() is not None


def why_not() -> str | None:
    """Why the kernel is not in use on this machine (None when it is)."""
    _library()
    return native.why_not.get("critic_amx")


def _up32(n: int) -> int:
    return -(-n // 32) * 32


def _vnni(w: Tensor) -> Tensor:
    """(..., K, N) -> (..., K / 2, 2N) with out[k // 2, 2n + k % 2] = w[k, n] (K even)."""
    *lead, k, n = w.shape
    return w.reshape(*lead, k // 2, 2, n).transpose(-1, -2).reshape(*lead, k // 2, 2 * n).contiguous()


def _ptr(t: Tensor) -> int:
    return int(t.data_ptr())


class AmxManyActions(torch.autograd.Function):
    """EnsembleManyActions (same arguments, same outputs) computed by higoc/critic_amx.c.

    forward(xa1 (R, ds + da + 1) bf16 with a last column of ones (or already padded with zeros to
    (R, K0), both multiples of 32, which saves a copy), ds, w_state (E, ds, h),
    w_action (E, da, h), b0 (E, 1, h), w_out (E, h, 1), b_out (E, 1, 1), then (w (E, h, h),
    b (E, 1, h)) per further hidden layer) -> q (E, R) float32; fp32 gradients for the
    parameters.
    """

    @staticmethod
    def forward(ctx: Any, xa1: Tensor, ds: int, w_state: Tensor, w_action: Tensor, b0: Tensor, w_out: Tensor,
                b_out: Tensor, *hidden: Tensor) -> Tensor:
        lib = _library()
        assert lib is not None, "AmxManyActions used where critic_amx is not available"
        e, _, h = w_state.shape
        da = w_action.shape[1]
        k = ds + da + 1  # xa1 may carry zero columns beyond it, up to a multiple of 32
        rows = xa1.shape[0]
        k0, rp = _up32(k), _up32(rows)
        depth = len(hidden) // 2 + 1
        bf = torch.bfloat16
        with torch.no_grad():
            if xa1.shape == (rp, k0) and xa1.dtype == bf and xa1.is_contiguous():
                x = xa1
            else:
                x = torch.zeros((rp, k0), dtype=bf)
                x[:rows, :k] = xa1[:, :k]
            w0 = torch.zeros((e, k0, h), dtype=bf)
            w0[:, :k] = torch.cat([w_state, w_action, b0], 1)
            if depth > 1:
                ws = torch.stack([hidden[2 * i] for i in range(depth - 1)], 1).to(bf)  # (E, L-1, h, h)
                wt = ws.transpose(-1, -2).contiguous()
                wv, wtv = _vnni(ws), _vnni(wt)
                bs = torch.stack([hidden[2 * i + 1][:, 0] for i in range(depth - 1)], 1).float().contiguous()
            else:
                wt = wv = wtv = torch.zeros(1, dtype=bf)
                bs = torch.zeros(1)
            w0v = _vnni(w0)
            wo = w_out[:, :, 0].float().contiguous()
            bo = b_out.reshape(e).float().contiguous()
            q = torch.empty((e, rp), dtype=torch.float32)
            threads = torch.get_num_threads()
            rc = lib.higoc_critic_forward(_ptr(x), rp, k0, h, depth, e, _ptr(w0v), _ptr(wv), _ptr(bs), _ptr(wo),
                                          _ptr(bo), _ptr(q), threads)
        if rc != 0:
            raise RuntimeError(f"higoc_critic_forward returned {rc}")
        ctx.save_for_backward(x, w0, w0v, wt, wv, wtv, bs, wo)
        ctx.dims = (ds, k, rows, depth, e, h, da)
        return q[:, :rows]

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor | None, ...]:
        lib = _library()
        assert lib is not None
        x, w0, w0v, wt, wv, wtv, bs, wo = ctx.saved_tensors
        ds, k, rows, depth, e, h, da = ctx.dims
        rp, k0 = x.shape
        with torch.no_grad():
            w0t = w0.transpose(1, 2).contiguous()  # (E, h, K0)
            gq = torch.zeros((e, rp), dtype=torch.float32)
            gq[:, :rows] = grad_q
            nh = max(depth - 1, 1)
            dw0 = torch.empty((e, k0, h))
            dw = torch.empty((e, nh, h, h))
            db = torch.empty((e, nh, h))
            dwo = torch.empty((e, h))
            rc = lib.higoc_critic_backward(_ptr(x), rp, k0, h, depth, e, _ptr(w0v),
                                           _ptr(w0t), _ptr(wv), _ptr(wt), _ptr(wtv), _ptr(bs), _ptr(wo), _ptr(gq),
                                           _ptr(dw0), _ptr(dw), _ptr(db), _ptr(dwo), torch.get_num_threads())
        if rc != 0:
            raise RuntimeError(f"higoc_critic_backward returned {rc}")
        hidden: list[Tensor] = []
        for i in range(depth - 1):
            hidden += [dw[:, i], db[:, i].unsqueeze(1)]
        return (None, None, dw0[:, :ds], dw0[:, ds:ds + da], dw0[:, ds + da:k], dwo.unsqueeze(-1),
                grad_q.sum(1).float().view(e, 1, 1), *hidden)
