"""The AMX kernel of CQL's many-action critic (higoc/kernels/amx.c) computes what autograd
computes, deterministically and on any thread count; where it cannot run, the critic says why
and keeps its PyTorch path; the builder rebuilds a changed source and reports a failed build."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import Tensor

from higoc.algos.nets import EnsembleCritic
from higoc.kernels import amx, critic_fp32, native
from higoc.kernels.amx import AmxManyActions
from higoc.kernels.onednn import EnsembleManyActions, FastEnsembleCritic

HERE_HAS_AMX = amx.why_not() is None


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _rows(x: Tensor, a: Tensor, dtype: torch.dtype) -> Tensor:
    b, n, _ = a.shape
    ones = torch.ones((b, n, 1), dtype=dtype)
    return torch.cat([x.unsqueeze(1).expand(b, n, x.shape[-1]).to(dtype), a.to(dtype), ones], -1).reshape(b * n, -1)


def _run(
    fn: type[torch.autograd.Function], c: EnsembleCritic, x: Tensor, a: Tensor, gq: Tensor, dtype: torch.dtype
) -> tuple[Tensor, list[Tensor]]:
    hidden = [t for pair in zip(c.weights, c.biases, strict=True) for t in pair]
    if fn is AmxManyActions:
        s = torch.baddbmm(c.b0, x.unsqueeze(0).expand(2, *x.shape), c.w_state)
        q = fn.apply(s, a.reshape(-1, a.shape[-1]), c.w_action, c.w_out, c.b_out, *hidden)
    else:
        q = fn.apply(_rows(x, a, dtype), x.shape[-1], c.w_state, c.w_action, c.b0, c.w_out, c.b_out, *hidden)
    grads = torch.autograd.grad((q * gq.reshape(q.shape)).sum(), list(c.parameters()))
    return q.detach(), [g.detach() for g in grads]


def _rel(g: Tensor, ref: Tensor) -> float:
    return float((g - ref).norm() / ref.norm().clamp_min(1e-6))


needs_amx = pytest.mark.skipif(not HERE_HAS_AMX, reason=f"amx cannot run here: {amx.why_not()}")


@needs_amx
@pytest.mark.parametrize(
    "hidden_layers,hidden_dim,state_dim,batch", [(1, 64, 8, 7), (2, 128, 71, 9), (3, 64, 35, 5), (2, 256, 29, 4)]
)
def test_kernel_matches_autograd(hidden_layers: int, hidden_dim: int, state_dim: int, batch: int) -> None:
    # values and every parameter's gradient against the fp32 autograd path: no further from it
    # than oneDNN's bf16 path is. Row counts (batch x 31) and column counts are not multiples
    # of 32, so the padding is exercised too.
    c = FastEnsembleCritic(state_dim, 2, hidden_dim, hidden_layers)
    x, a = torch.randn(batch, state_dim), torch.rand(batch, 31, 2) * 2 - 1
    gq = torch.randn(2, batch * 31)
    q32, g32 = _run(EnsembleManyActions, c, x, a, gq, torch.float32)
    q16, g16 = _run(EnsembleManyActions, c, x, a, gq, torch.bfloat16)
    qk, gk = _run(AmxManyActions, c, x, a, gq, torch.bfloat16)
    assert qk.shape == q32.shape and qk.dtype == torch.float32
    assert _rel(qk, q32) < 0.02 and _rel(qk, q32) <= 1.5 * _rel(q16, q32) + 1e-3
    names = [n for n, _ in c.named_parameters()]
    for name, gk_, g16_, g32_ in zip(names, gk, g16, g32, strict=True):
        assert gk_.shape == g32_.shape, name
        assert _rel(gk_, g32_) < 0.1 and _rel(gk_, g32_) <= 1.5 * _rel(g16_, g32_) + 1e-3, (
            name,
            _rel(gk_, g32_),
            _rel(g16_, g32_),
        )


@needs_amx
@pytest.mark.parametrize("slip", ["rows paired with the wrong states", "a hidden weight transposed"])
def test_the_comparison_catches_a_slip(slip: str) -> None:
    # the tolerance above can fail: the kernel fed what a slip in the row assembly or the
    # weight layout would feed it gives values and gradients far from autograd's
    c = FastEnsembleCritic(16, 2, 64, 2)
    x, a = torch.randn(6, 16), torch.rand(6, 31, 2) * 2 - 1
    gq = torch.randn(2, 6 * 31)
    q32, g32 = _run(EnsembleManyActions, c, x, a, gq, torch.float32)
    w, bias = c.weights[0], c.biases[0]
    if slip == "a hidden weight transposed":
        w = w.detach().transpose(1, 2).contiguous().requires_grad_(True)
    else:
        x = x.flip(0)
    s = torch.baddbmm(c.b0, x.unsqueeze(0).expand(2, *x.shape), c.w_state)
    q = AmxManyActions.apply(s, a.reshape(-1, 2), c.w_action, c.w_out, c.b_out, w, bias)
    grads = torch.autograd.grad((q * gq).sum(), [c.w_state, c.w_action, c.b0, c.w_out])
    assert _rel(q.detach(), q32) > 0.05
    assert max(_rel(g, r) for g, r in zip(grads, g32[:4], strict=True)) > 0.1


@needs_amx
def test_kernel_is_deterministic_and_thread_count_free() -> None:
    # each member is computed by one thread, rows in a fixed order: bitwise equal results on
    # one thread, on two, and run after run
    c = FastEnsembleCritic(35, 2, 128, 2)
    x, a = torch.randn(40, 35), torch.rand(40, 31, 2) * 2 - 1
    gq = torch.randn(2, 40 * 31)
    q1, g1 = _run(AmxManyActions, c, x, a, gq, torch.bfloat16)
    torch.set_num_threads(2)
    q2, g2 = _run(AmxManyActions, c, x, a, gq, torch.bfloat16)
    q3, g3 = _run(AmxManyActions, c, x, a, gq, torch.bfloat16)
    assert torch.equal(q1, q2) and torch.equal(q2, q3)
    for u, v, w in zip(g1, g2, g3, strict=True):
        assert torch.equal(u, v) and torch.equal(v, w)


def test_critic_dispatch_follows_what_runs_here() -> None:
    # bf16 critic over many actions: the kernel where it runs, oneDNN's path elsewhere (with the
    # reason on record); fp32 always the PyTorch path
    c = FastEnsembleCritic(8, 2, 64, 2)
    x, a = torch.randn(3, 8), torch.rand(3, 31, 2) * 2 - 1
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fn = c(x, a).grad_fn
    assert fn is not None
    name = type(fn.next_functions[0][0]).__name__
    if HERE_HAS_AMX:
        assert "AmxManyActions" in name
    else:
        assert "EnsembleManyActions" in name and amx.why_not()
    fn32 = c(x, a).grad_fn  # fp32: the fp32 kernel where it runs (tests/kernels/test_critic_fp32.py)
    name32 = type(fn32.next_functions[0][0]).__name__ if fn32 is not None else ""
    assert ("Fp32ManyActions" if critic_fp32.available(64) else "EnsembleManyActionsSplit") in name32

    def path(critic: EnsembleCritic, actions: Tensor) -> str:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            f = critic(x, actions).grad_fn
        assert f is not None
        return type(f.next_functions[0][0]).__name__

    assert "EnsembleManyActions" in path(FastEnsembleCritic(8, 2, 48, 2), a)  # a width it does not take
    wide = torch.rand(3, 31, amx.MAX_ACTION_DIM + 1)  # more action dimensions than it takes
    assert "EnsembleManyActions" in path(FastEnsembleCritic(8, wide.shape[-1], 64, 2), wide)
    before = amx.use_kernel(False)  # switched off in this process (benchmarks' A/B)
    try:
        assert "EnsembleManyActions" in path(c, a)
    finally:
        amx.use_kernel(before)
    assert ("AmxManyActions" if HERE_HAS_AMX else "EnsembleManyActions") in path(c, a)


@needs_amx
def test_packed_mlp_matches_torch_on_strided_views() -> None:
    # the planner's MLP forward (PackedMLP): weights that are transposed views (as the critic's
    # are), an input that is a column range of a wider buffer, an output with a row stride, and
    # a row count that is not a multiple of 32; within bf16 of the fp32 stack
    torch.manual_seed(3)
    w = [torch.randn(23, 64).t() * 0.2, torch.randn(64, 64).t() * 0.2, torch.randn(64, 3).t() * 0.2]
    b = [torch.randn(64) * 0.1, torch.randn(64) * 0.1, torch.randn(3) * 0.1]
    layers = [(w[0], b[0], True), (w[1], b[1], True), (w[2], b[2], False)]
    packed = amx.PackedMLP(layers)
    buf = torch.randn(37, 40).to(torch.bfloat16)
    x = buf[:, 5:28]
    out_buf = torch.full((37, 8), float("nan"))
    out = out_buf[:, 2:5]
    packed.bind(x, out)()
    h = x.float()
    for wi, bi, relu in layers:
        h = h @ wi.t() + bi
        h = torch.relu(h) if relu else h
    assert _rel(out, h) < 0.02
    assert torch.isnan(out_buf[:, :2]).all() and torch.isnan(out_buf[:, 5:]).all()  # nothing else written
    with pytest.raises(ValueError, match="x:"):
        packed.bind(buf[:, :22], out)
    with pytest.raises(ValueError, match="every layer but the last"):
        amx.PackedMLP([(w[0], b[0], False), (w[1], b[1], True)])


def test_policy_checkpoints_name_the_critic_path() -> None:
    from higoc.kernels import critic_path

    fp32 = f"float32, higoc/kernels/critic_fp32.c, {critic_fp32.variant()}"
    expected32 = fp32 if critic_fp32.available(128) else "float32, pytorch, layer 1 split"
    assert critic_path("float32", FastEnsembleCritic(8, 2, 128, 2), 2) == expected32
    expected = "bfloat16, higoc/kernels/amx.c" if HERE_HAS_AMX else "bfloat16, pytorch"
    assert critic_path("bfloat16", FastEnsembleCritic(8, 2, 128, 2), 2) == expected
    # a width the kernel does not take
    assert critic_path("bfloat16", FastEnsembleCritic(8, 2, 100, 2), 2) == "bfloat16, pytorch"


def test_kernel_source_compiles_without_warnings(tmp_path: Path) -> None:
    cc = native.shutil.which("gcc") or native.shutil.which("cc")
    if cc is None:  # then nothing can have built the kernel here
        assert not HERE_HAS_AMX
        return
    proc = native.subprocess.run(
        [cc, *native.FLAGS, "-Werror", "-o", str(tmp_path / "k.so"), str(native.HERE / "amx.c")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


def test_builder_caches_by_source_and_reports_failures(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if native.shutil.which("gcc") is None and native.shutil.which("cc") is None:
        with pytest.raises(RuntimeError, match="no C compiler"):
            native.build("amx")
        return
    monkeypatch.setenv("HIGOC_NATIVE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "HERE", tmp_path)
    (tmp_path / "k.c").write_text("int higoc_answer(void) { return 42; }\n")
    first = native.build("k")
    assert first.exists() and first.parent == tmp_path / "cache"
    assert native.build("k") == first  # unchanged source: the same object, not rebuilt
    (tmp_path / "k.c").write_text("int higoc_answer(void) { return 43; }\n")
    second = native.build("k")
    assert second != first and second.exists()
    (tmp_path / "bad.c").write_text("int broken( {\n")
    with pytest.raises(RuntimeError, match="bad.c"):
        native.build("bad")
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "cache").iterdir())  # no half-written files
    monkeypatch.setattr(native, "_loaded", {})
    assert native.load("bad") is None and "bad.c" in native.why_not["bad"]
    monkeypatch.setenv("HIGOC_NATIVE", "0")
    assert native.load("k") is None and native.why_not["k"] == "HIGOC_NATIVE=0"
