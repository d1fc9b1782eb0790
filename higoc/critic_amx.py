"""The many-action critic of CQL in bf16 on AMX tiles (higoc/critic_amx.c), as an autograd
Function with the signature of higoc.nets.EnsembleManyActions, which it stands in for where
``available()``: the forward Q_e(s, a) of every member over the B(3n + 1) rows and, in
backward, every parameter's gradient, in one pass over the rows that keeps each block of
activations in cache.

The rows are given as the states and the actions (row r: action r at state r // n); the kernel
assembles them block by block, packs the fp32 master weights into its bf16 layouts itself (in
the forward, for the backward to reuse) and writes the gradients into the parameters' shapes,
so that nothing of the rows' size is built here. The mathematics is the C file's, checked
against autograd in tests/algos/test_critic_amx.py.
"""

from __future__ import annotations

import ctypes
from typing import Any

import torch
from torch import Tensor

from higoc import native

_P, _I = ctypes.c_void_p, ctypes.c_int


class _Call(ctypes.Structure):
    """critic_call of higoc/critic_amx.c."""

    _fields_ = [(name, _I) for name in ("R", "n", "ds", "da", "H", "L", "E", "threads")] + [
        (name, _P) for name in ("xs", "acts", "w_state", "w_action", "b0", "w", "b", "w_out", "b_out", "packed",
                                "q", "gq", "dw_state", "dw_action", "db0", "dw", "db", "dw_out")]


_lib: ctypes.CDLL | None = None
_tried = False


def _library() -> ctypes.CDLL | None:
    global _lib, _tried
    if not _tried:
        _tried = True
        lib = native.load("critic_amx")
        if lib is not None:
            for f in (lib.higoc_critic_forward, lib.higoc_critic_backward):
                f.argtypes = [ctypes.POINTER(_Call)]
                f.restype = _I
            lib.higoc_critic_packed_size.argtypes = [_I, _I, _I, _I]
            lib.higoc_critic_packed_size.restype = ctypes.c_long
        _lib = lib
    return _lib


def available(hidden_dim: int, ensemble: int) -> bool:
    """Whether the kernel runs here for a critic of this width (a multiple of 32)."""
    return hidden_dim % 32 == 0 and ensemble >= 1 and _library() is not None


def why_not() -> str | None:
    """Why the kernel is not in use on this machine (None when it is)."""
    _library()
    return native.why_not.get("critic_amx")


def _ptr(t: Tensor) -> int:
    return int(t.data_ptr())


def _ptrs(ts: list[Tensor]) -> Any:
    """A C array of the tensors' data pointers (the caller keeps it alive across the call)."""
    return (ctypes.c_void_p * max(len(ts), 1))(*[_ptr(t) for t in ts])


def _call(xs: Tensor, acts: Tensor, params: tuple[Tensor, ...] | list[Tensor], packed: Tensor) -> tuple[_Call, Any]:
    """critic_call for rows (xs, acts) and parameters (w_state, w_action, b0, w_out, b_out,
    then w, b per hidden layer), and the pointer arrays it refers to, to keep alive."""
    w_state, w_action, b0, w_out, b_out, *hidden = params
    e, ds, h = w_state.shape
    rows = acts.shape[0]
    w_ptrs, b_ptrs = _ptrs(list(hidden[0::2])), _ptrs(list(hidden[1::2]))
    call = _Call(R=rows, n=rows // xs.shape[0], ds=ds, da=w_action.shape[1], H=h, L=len(hidden) // 2 + 1, E=e,
                 threads=torch.get_num_threads(), xs=_ptr(xs), acts=_ptr(acts), w_state=_ptr(w_state),
                 w_action=_ptr(w_action), b0=_ptr(b0), w=ctypes.addressof(w_ptrs), b=ctypes.addressof(b_ptrs),
                 w_out=_ptr(w_out), b_out=_ptr(b_out), packed=_ptr(packed))
    return call, (w_ptrs, b_ptrs)


class AmxManyActions(torch.autograd.Function):
    """Q_e(s, a) over rows (state r // n, action r) for every member e, by higoc/critic_amx.c.

    forward(states (B, ds), actions (B * n, da), w_state (E, ds, h), w_action (E, da, h),
    b0 (E, 1, h), w_out (E, h, 1), b_out (E, 1, 1), then (w (E, h, h), b (E, 1, h)) per further
    hidden layer) -> q (E, B * n) float32. Inputs are cast to bf16, the parameters are the fp32
    masters and get fp32 gradients; states and actions get none.
    """

    @staticmethod
    def forward(ctx: Any, states: Tensor, actions: Tensor, w_state: Tensor, w_action: Tensor, b0: Tensor,
                w_out: Tensor, b_out: Tensor, *hidden: Tensor) -> Tensor:
        lib = _library()
        assert lib is not None, "AmxManyActions used where critic_amx is not available"
        e, ds, h = w_state.shape
        da = w_action.shape[1]
        rows = actions.shape[0]
        depth = len(hidden) // 2 + 1
        bf = torch.bfloat16
        xs = states.detach().to(bf).contiguous()
        acts = actions.detach().to(bf).contiguous()
        inputs = (w_state, w_action, b0, w_out, b_out, *hidden)
        for t in inputs:
            assert t.is_contiguous() and t.dtype == torch.float32, "parameters: contiguous fp32 masters"
        packed = torch.empty(e * lib.higoc_critic_packed_size(ds, da, h, depth), dtype=bf)
        q = torch.empty((e, rows), dtype=torch.float32)
        call, keep = _call(xs, acts, inputs, packed)
        call.q = _ptr(q)
        rc = lib.higoc_critic_forward(ctypes.byref(call))
        del keep
        if rc != 0:
            raise RuntimeError(f"higoc_critic_forward returned {rc} (rows {rows}, states {xs.shape[0]}, width {h})")
        # saved, not kept: autograd then refuses a backward after the parameters changed in place
        ctx.save_for_backward(xs, acts, packed, *inputs)
        ctx.dims = (rows, ds, da, h, depth, e)
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor | None, ...]:
        lib = _library()
        assert lib is not None
        xs, acts, packed, *inputs = ctx.saved_tensors
        rows, ds, da, h, depth, e = ctx.dims
        gq = grad_q.float().contiguous()
        dws, dwa, db0 = torch.empty((e, ds, h)), torch.empty((e, da, h)), torch.empty((e, 1, h))
        dwo = torch.empty((e, h, 1))
        dw = [torch.empty((e, h, h)) for _ in range(depth - 1)]
        db = [torch.empty((e, 1, h)) for _ in range(depth - 1)]
        call, keep = _call(xs, acts, inputs, packed)
        dw_ptrs, db_ptrs = _ptrs(dw), _ptrs(db)
        call.gq, call.dw_state, call.dw_action, call.db0 = _ptr(gq), _ptr(dws), _ptr(dwa), _ptr(db0)
        call.dw, call.db, call.dw_out = ctypes.addressof(dw_ptrs), ctypes.addressof(db_ptrs), _ptr(dwo)
        rc = lib.higoc_critic_backward(ctypes.byref(call))
        del keep, dw_ptrs, db_ptrs
        if rc != 0:
            raise RuntimeError(f"higoc_critic_backward returned {rc}")
        hidden: list[Tensor] = []
        for w_grad, b_grad in zip(dw, db, strict=True):
            hidden += [w_grad, b_grad]
        return (None, None, dws, dwa, db0, dwo, gq.sum(1).view(e, 1, 1), *hidden)
