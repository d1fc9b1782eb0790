"""The many-action critic of CQL in bf16 on AMX tiles (higoc/kernels/amx.c), as an autograd
Function with the signature of higoc.algos.nets.EnsembleManyActions, which it stands in for where
``available()``: the forward Q_e(s, a) of every member over the B(3n + 1) rows and, in
backward, every parameter's gradient, in one pass over the rows that keeps each block of
activations in cache.

The rows are given as the state part of layer 0 (x W_state + b0, one row per state) and the
actions (row r: action r at state r // n); the kernel does the action part of layer 0 itself,
packs the fp32 master weights into its bf16 layouts (in the forward, for the backward to reuse)
and writes the gradients into the parameters' shapes, so that nothing of the rows' size is
built here. The mathematics is the C file's, checked
against autograd in tests/kernels/test_amx.py.
"""

from __future__ import annotations

import ctypes
from typing import Any

import torch
from torch import Tensor

from higoc.kernels import native

_P, _I = ctypes.c_void_p, ctypes.c_int


class _Call(ctypes.Structure):
    """critic_call of higoc/kernels/amx.c."""

    _fields_ = [(name, _I) for name in ("R", "n", "B", "da", "H", "L", "E", "threads")] + [
        (name, _P)
        for name in (
            "S",
            "acts",
            "w_action",
            "w",
            "b",
            "w_out",
            "b_out",
            "packed",
            "q",
            "gq",
            "dS",
            "dw_action",
            "dw",
            "db",
            "dw_out",
        )
    ]


class _MLPCall(ctypes.Structure):
    """mlp_call of higoc/kernels/amx.c."""

    _fields_ = [
        ("rows", _I),
        ("L", _I),
        ("x", _P),
        ("x_stride", _I),
        ("dims", _P),
        ("w", _P),
        ("b", _P),
        ("relu", _P),
        ("out", _P),
        ("out_stride", _I),
    ]


_lib: ctypes.CDLL | None = None
_tried = False
_enabled = True


def _library() -> ctypes.CDLL | None:
    global _lib, _tried
    if not _tried:
        _tried = True
        lib = native.load("amx")
        if lib is not None:
            for f in (lib.higoc_critic_forward, lib.higoc_critic_backward):
                f.argtypes = [ctypes.POINTER(_Call)]
                f.restype = _I
            lib.higoc_critic_packed_size.argtypes = [_I, _I]
            lib.higoc_critic_packed_size.restype = ctypes.c_long
            lib.higoc_pack_linear.argtypes = [_P, _I, _I, _P]
            lib.higoc_pack_linear.restype = _I
            lib.higoc_mlp_forward.argtypes = [ctypes.POINTER(_MLPCall)]
            lib.higoc_mlp_forward.restype = _I
        _lib = lib
    return _lib


MAX_ACTION_DIM = 16  # MAX_DA of the C file


def available(hidden_dim: int, ensemble: int, action_dim: int) -> bool:
    """Whether the kernel runs here for a critic of this width (a multiple of 32) and actions of
    this many dimensions."""
    return hidden_dim % 32 == 0 and ensemble >= 1 and action_dim <= MAX_ACTION_DIM and mlp_available()


def use_kernel(enabled: bool) -> bool:
    """Turn the kernel on or off in this process (benchmarks' A/B within one run); returns the
    previous setting. HIGOC_NATIVE=0 turns it off for good."""
    global _enabled
    before, _enabled = _enabled, enabled
    return before


def why_not() -> str | None:
    """Why the kernel is not in use on this machine (None when it is)."""
    _library()
    return native.why_not.get("amx")


def _ptr(t: Tensor) -> int:
    return int(t.data_ptr())


def _ptrs(ts: list[Tensor]) -> Any:
    """A C array of the tensors' data pointers (the caller keeps it alive across the call)."""
    return (ctypes.c_void_p * max(len(ts), 1))(*[_ptr(t) for t in ts])


def _call(S: Tensor, acts: Tensor, params: tuple[Tensor, ...] | list[Tensor], packed: Tensor) -> tuple[_Call, Any]:
    """critic_call for the state parts S, the actions and the parameters (w_action, w_out,
    b_out, then w, b per hidden layer), and the pointer arrays it refers to, to keep alive."""
    w_action, w_out, b_out, *hidden = params
    e, b, h = S.shape
    rows = acts.shape[0]
    w_ptrs, b_ptrs = _ptrs(list(hidden[0::2])), _ptrs(list(hidden[1::2]))
    call = _Call(
        R=rows,
        n=rows // b,
        B=b,
        da=w_action.shape[1],
        H=h,
        L=len(hidden) // 2 + 1,
        E=e,
        threads=torch.get_num_threads(),
        S=_ptr(S),
        acts=_ptr(acts),
        w_action=_ptr(w_action),
        w=ctypes.addressof(w_ptrs),
        b=ctypes.addressof(b_ptrs),
        w_out=_ptr(w_out),
        b_out=_ptr(b_out),
        packed=_ptr(packed),
    )
    return call, (w_ptrs, b_ptrs)


class AmxManyActions(torch.autograd.Function):
    """Q_e(s, a) over rows (state r // n, action r) for every member e, by higoc/kernels/amx.c.

    forward(S (E, B, h) = x W_state + b0, the state part of layer 0 with its bias, fp32;
    actions (B * n, da); w_action (E, da, h), w_out (E, h, 1), b_out (E, 1, 1), then
    (w (E, h, h), b (E, 1, h)) per further hidden layer) -> q (E, B * n) float32. Layer 0 is
    S + a W_action in fp32, the later layers bf16 with fp32 accumulation. The parameters are the
    fp32 masters and get fp32 gradients, S its gradient (autograd takes it to w_state and b0),
    the actions none.
    """

    @staticmethod
    def forward(
        ctx: Any, S: Tensor, actions: Tensor, w_action: Tensor, w_out: Tensor, b_out: Tensor, *hidden: Tensor
    ) -> Tensor:
        lib = _library()
        assert lib is not None, "AmxManyActions used where amx is not available"
        e, b, h = S.shape
        rows = actions.shape[0]
        if rows % b:
            raise ValueError(f"actions: {rows} rows is not a whole number of actions for each of {b} states")
        depth = len(hidden) // 2 + 1
        inputs = (w_action, w_out, b_out, *hidden)
        S = S.detach().float().contiguous()
        acts = actions.detach().float().contiguous()
        for t in inputs:
            assert t.is_contiguous() and t.dtype == torch.float32, "parameters: contiguous fp32 masters"
        packed = torch.empty(max(e * lib.higoc_critic_packed_size(h, depth), 1), dtype=torch.bfloat16)
        q = torch.empty((e, rows), dtype=torch.float32)
        call, keep = _call(S, acts, inputs, packed)
        call.q = _ptr(q)
        rc = lib.higoc_critic_forward(ctypes.byref(call))
        del keep
        if rc != 0:
            raise RuntimeError(f"higoc_critic_forward returned {rc} (rows {rows}, states {b}, width {h})")
        # saved, not kept: autograd then refuses a backward after the parameters changed in place
        ctx.save_for_backward(S, acts, packed, *inputs)
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor | None, ...]:
        lib = _library()
        assert lib is not None
        S, acts, packed, *inputs = ctx.saved_tensors
        e, b, h = S.shape
        da, depth = inputs[0].shape[1], (len(inputs) - 3) // 2 + 1
        gq = grad_q.float().contiguous()
        dS, dwa, dwo = torch.empty((e, b, h)), torch.empty((e, da, h)), torch.empty((e, h, 1))
        dw = [torch.empty((e, h, h)) for _ in range(depth - 1)]
        db = [torch.empty((e, 1, h)) for _ in range(depth - 1)]
        call, keep = _call(S, acts, inputs, packed)
        dw_ptrs, db_ptrs = _ptrs(dw), _ptrs(db)
        call.gq, call.dS, call.dw_action = _ptr(gq), _ptr(dS), _ptr(dwa)
        call.dw, call.db, call.dw_out = ctypes.addressof(dw_ptrs), ctypes.addressof(db_ptrs), _ptr(dwo)
        rc = lib.higoc_critic_backward(ctypes.byref(call))
        del keep, dw_ptrs, db_ptrs
        if rc != 0:
            raise RuntimeError(f"higoc_critic_backward returned {rc}")
        hidden: list[Tensor] = []
        for w_grad, b_grad in zip(dw, db, strict=True):
            hidden += [w_grad, b_grad]
        return (dS, None, dwa, dwo, gq.sum(1).view(e, 1, 1), *hidden)


def mlp_available() -> bool:
    """Whether higoc_mlp_forward runs here (PackedMLP)."""
    return _enabled and _library() is not None


def _up32(n: int) -> int:
    return -(-n // 32) * 32


class PackedMLP:
    """A Linear/ReLU stack's weights packed once for higoc_mlp_forward (bf16, AMX layout): for
    the planner, whose decoder runs the same weights 35 times a plan at 256 rows.

    layers: (weight (out, in), bias (out,), relu) per layer, fp32; every layer but the last with
    relu. ``bind(x, out)`` returns the call for those buffers, to be run many times.
    """

    def __init__(self, layers: list[tuple[Tensor, Tensor, bool]]) -> None:
        lib = _library()
        assert lib is not None, "PackedMLP used where the AMX kernels are not available"
        if any(not relu for _, _, relu in layers[:-1]):
            raise ValueError("layers: every layer but the last needs its relu")
        self.dims = [int(layers[0][0].shape[1])] + [int(w.shape[0]) for w, _, _ in layers]
        self.weights: list[Tensor] = []
        self.biases: list[Tensor] = []
        with torch.no_grad():
            for w, b, _ in layers:
                out, inp = w.shape
                packed = torch.empty(_up32(inp) * _up32(out), dtype=torch.bfloat16)
                src = w.detach().float().contiguous()  # held: a temporary's memory would be freed before the call
                if lib.higoc_pack_linear(_ptr(src), out, inp, _ptr(packed)) != 0:
                    raise MemoryError("higoc_pack_linear: out of memory")
                bias = torch.zeros(_up32(out))
                bias[:out] = b.detach().float()
                self.weights.append(packed)
                self.biases.append(bias)
        self._dims = (ctypes.c_int * len(self.dims))(*self.dims)
        self._w, self._b = _ptrs(self.weights), _ptrs(self.biases)
        self._relu = (ctypes.c_int * len(layers))(*[int(r) for _, _, r in layers])

    def bind(self, x: Tensor, out: Tensor) -> MLPCall:
        """The call computing the stack on x (rows, in) bf16 into out (rows, out) fp32, both with
        contiguous rows (any row stride): views into the caller's buffers, which it keeps."""
        if x.dtype != torch.bfloat16 or x.dim() != 2 or x.stride(1) != 1 or x.shape[1] != self.dims[0]:
            raise ValueError(f"x: (rows, {self.dims[0]}) bf16 with contiguous rows, got {tuple(x.shape)} {x.dtype}")
        if out.dtype != torch.float32 or out.shape != (x.shape[0], self.dims[-1]) or out.stride(1) != 1:
            raise ValueError(f"out: ({x.shape[0]}, {self.dims[-1]}) fp32 with contiguous rows, got {tuple(out.shape)}")
        call = _MLPCall(
            rows=x.shape[0],
            L=len(self.weights),
            x=_ptr(x),
            x_stride=x.stride(0),
            dims=ctypes.addressof(self._dims),
            w=ctypes.addressof(self._w),
            b=ctypes.addressof(self._b),
            relu=ctypes.addressof(self._relu),
            out=_ptr(out),
            out_stride=out.stride(0),
        )
        return MLPCall(self, call, (x, out))


class MLPCall:
    """One bound higoc_mlp_forward call (PackedMLP.bind); calling it runs the stack."""

    def __init__(self, packed: PackedMLP, call: _MLPCall, buffers: tuple[Tensor, Tensor]) -> None:
        self._keep = (packed, buffers)
        self.out = buffers[1]  # what each call writes
        self._call = call
        self._ref = ctypes.byref(call)
        lib = _library()
        assert lib is not None
        self._fn = lib.higoc_mlp_forward

    def __call__(self) -> None:
        rc = self._fn(self._ref)
        if rc != 0:
            raise RuntimeError(f"higoc_mlp_forward returned {rc}")
