"""The fused fp32 SAC update (higoc/kernels/sac_fp32.c) computes what SACTrainer's PyTorch update
computes (higoc.algos.sac.SACTrainer.reference_update): from the same learner state, batch and
generator state, one update leaves every parameter, the target critics, Adam's moments and step
counts, log alpha, the generator and the metrics where the reference leaves them, at the
standard sizes and at others; it is deterministic; the path is chosen, named and refused as
higoc.kernels.sac_update_paths says.

Tolerance: fp32 with sums in another order only, so every output agrees with the reference's
to 2e-5 of the tensor's largest magnitude (measured: under 5e-7 at every size here). The state
compared is a learner a few reference updates in, so Adam's second moments are not the first
step's g^2 (where a gradient that rounds to another sign near zero would move its parameter by
2 lr whatever the precision). As for the critic kernel (tests/kernels/test_critic_fp32.py), a
pre-activation within rounding of zero could switch a unit's gradient on in one order of sums
and off in the other; at these sizes and seeds none does. ``test_the_comparison_catches_a_slip``
shows the tolerance is tight enough to see a wrong update.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from higoc import kernels
from higoc.algos.cql import CQLSpec, TrainBatch
from higoc.algos.nets import Diverged
from higoc.algos.sac import REFERENCE_PATH, SACPathError, SACTrainer, make_sac_nets
from higoc.config import SACSettings
from higoc.kernels import native, sac_fp32

HAS_AVX2 = {"avx2", "fma"} <= native.cpu_flags()
needs_kernel = pytest.mark.skipif(not HAS_AVX2, reason="the CPU lacks AVX2 and FMA")
TOLERANCE = 2e-5


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _learner(
    obs_dim: int, act_dim: int, hidden: int, layers: int, batch: int, seed: int = 0, clamp: bool = False
) -> tuple[SACTrainer, TrainBatch, Any]:
    """A learner a few reference updates in, and a batch (some transitions terminal). With
    ``clamp``, the actor's log sigma sits at and beyond both ends of its clamp [-5, 2]."""
    s = SACSettings(
        env_steps=10,
        warmup_steps=1,
        checkpoint_every=10,
        checkpoint_episodes=1,
        hidden_dim=hidden,
        hidden_layers=layers,
        batch_size=batch,
    )
    torch.manual_seed(seed)
    nets = make_sac_nets(obs_dim, act_dim, s)
    trainer = SACTrainer(nets, s, torch.Generator().manual_seed(seed))
    rng = np.random.default_rng(seed)

    def draw() -> TrainBatch:
        return TrainBatch.from_numpy(
            rng.normal(size=(batch, obs_dim)),
            rng.uniform(-1, 1, (batch, act_dim)),
            rng.normal(size=(batch, obs_dim)),
            rng.normal(size=batch),
            (rng.uniform(size=batch) < 0.2).astype(np.float32),
        )

    if clamp:
        with torch.no_grad():
            last = nets.actor.trunk[-1]
            assert isinstance(last, torch.nn.Linear)
            last.bias[act_dim] = 2.2  # above 2 for most rows
            last.bias[act_dim + 1 :] = -5.0  # around -5
    for _ in range(3):
        trainer.update(draw(), 0)
    return trainer, draw(), draw


def _state(tr: SACTrainer) -> dict[str, Tensor]:
    """Every tensor an update changes, by name."""
    out = {f"nets.{n}": p.detach().clone() for n, p in tr.nets.named_parameters()}
    for name, opt in tr.optimizers().items():
        for i, (m, v) in enumerate(zip(opt.exp_avgs, opt.exp_avg_sqs, strict=True)):
            out[f"{name}.exp_avg[{i}]"], out[f"{name}.exp_avg_sq[{i}]"] = m.clone(), v.clone()
        out[f"{name}.steps"] = torch.tensor(float(opt.steps))
    out["generator"] = tr.generator.get_state().float()
    return out


def _compare(got: dict[str, Tensor], ref: dict[str, Tensor]) -> float:
    """Assert every tensor within TOLERANCE of the reference's largest magnitude; the largest
    such relative difference."""
    assert set(got) == set(ref)
    worst = 0.0
    for k, r in ref.items():
        g = got[k]
        assert g.shape == r.shape and g.dtype == r.dtype, k
        assert bool(torch.isfinite(g).all()), k
        scale = float(r.abs().max()) if r.numel() else 0.0
        diff = float((g - r).abs().max()) if r.numel() else 0.0
        assert diff <= TOLERANCE * scale + 1e-12, f"{k}: {diff:.3g} against {TOLERANCE} x {scale:.3g}"
        worst = max(worst, diff / scale if scale else 0.0)
    return worst


def _fused(tr: SACTrainer) -> SACTrainer:
    paths = kernels.sac_update_paths()
    path = paths.choose(tr.nets.spec, tr.settings)
    assert path == sac_fp32.path_of(str(sac_fp32.variant()))
    tr.use_path(path, paths)
    return tr


def _metrics(m: dict[str, Tensor]) -> dict[str, Tensor]:
    return {f"metric.{k}": v.reshape(1) for k, v in m.items()}


@needs_kernel
@pytest.mark.parametrize(
    "obs_dim,act_dim,hidden,layers,batch,clamp",
    [
        (35, 2, 128, 2, 256, False),  # roundabout at the standard SAC preset
        (35, 2, 128, 2, 256, True),
        (8, 3, 64, 1, 37, True),  # one hidden layer, a batch not a multiple of the tile's 6 rows
        (35, 2, 256, 3, 100, False),
        (13, 5, 32, 2, 7, False),  # wider actions, a tiny batch
    ],
)
def test_one_fused_update_equals_the_reference(
    obs_dim: int, act_dim: int, hidden: int, layers: int, batch: int, clamp: bool
) -> None:
    ref, b, _ = _learner(obs_dim, act_dim, hidden, layers, batch, clamp=clamp)
    fused = _fused(copy.deepcopy(ref))
    assert fused.update_path.startswith("float32, fused sac (") and ref.update_path == REFERENCE_PATH
    m_ref = ref.update(b, 1)
    m_fused = fused.update(b, 1)
    assert list(m_fused) == list(m_ref)
    _compare({**_state(fused), **_metrics(m_fused)}, {**_state(ref), **_metrics(m_ref)})
    # the draws were the reference's: the generator is where the reference left it, to the bit
    assert torch.equal(fused.generator.get_state(), ref.generator.get_state())
    if clamp:  # the clamp was exercised: some log sigma outside [-5, 2]
        with torch.no_grad():
            raw = ref.nets.actor.trunk(b.observations)[:, act_dim:]
        assert bool((raw > 2).any()) and bool((raw < -5).any()) and bool(((raw > -5) & (raw < 2)).any())


@needs_kernel
@pytest.mark.parametrize("slip", ["next states of the wrong rows", "Adam's bias correction of the next step"])
def test_the_comparison_catches_a_slip(slip: str) -> None:
    # the tolerance above sees a wrong update: a reference that differs by one such slip fails it
    ref, b, _ = _learner(35, 2, 128, 2, 256)
    fused = _fused(copy.deepcopy(ref))
    if slip == "next states of the wrong rows":
        b_ref = TrainBatch(b.observations, b.actions, b.next_observations.roll(1, 0), b.rewards, b.dones)
    else:
        b_ref = b
        ref.actor_opt.steps += 1  # the reference's actor steps as if one step further on
    m_ref = ref.update(b_ref, 1)
    m_fused = fused.update(b, 1)
    if slip != "next states of the wrong rows":
        ref.actor_opt.steps -= 1  # the count itself as the fused one's: only the numbers differ
    with pytest.raises(AssertionError):
        _compare({**_state(fused), **_metrics(m_fused)}, {**_state(ref), **_metrics(m_ref)})


@needs_kernel
def test_fused_updates_are_deterministic_and_stay_near_the_reference() -> None:
    # the same state, batches and generator: the same bits, whatever the thread count; and 50
    # updates along apart from the reference by rounding only (the runs do not diverge at once)
    ref, _, draw = _learner(35, 2, 128, 2, 256, seed=1)
    batches = [draw() for _ in range(50)]
    a, b = _fused(copy.deepcopy(ref)), _fused(copy.deepcopy(ref))
    for i, batch in enumerate(batches):
        torch.set_num_threads(1 + i % 2)
        a.update(batch, i)
        b.update(batch, i)
        ref.update(batch, i)
    torch.set_num_threads(1)
    sa, sb = _state(a), _state(b)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    for name in ("nets.actor.trunk.0.weight", "nets.critic.weights.0", "nets.target_critic.w_state"):
        r, g = _state(ref)[name], sa[name]
        assert float((g - r).abs().max()) < 1e-4 * float(r.abs().max()), name


@needs_kernel
def test_over_many_updates_the_fused_path_drifts_from_the_reference_only_as_rounding_does() -> None:
    # a learner's updates are chaotic: any two codes part in the end. What the fused path must
    # not do is part faster than rounding does. The yardstick: the PyTorch update against itself
    # with every parameter nudged by 1e-7 (relative). Measured (AVX2, 2x128, batch 256, these
    # seeds): after 100 updates the fused path is 4.3e-8 (relative norm of all actor and critic
    # parameters) from the reference and the nudged copy 1.6e-5 (on other seeds and batches,
    # 3,000 updates: fused 4.7e-8 / 7.7e-8 / 1.5e-2 / 8.4e-2 at 100 / 300 / 1,000 / 3,000, nudged
    # 1.2e-7 / 2.4e-4 / 2.4e-2 / 9.5e-2); a bias in a gradient (a wrong sign, a missing term)
    # moves parameters by Adam's lr a step, far past 1e-6 within tens of updates
    def flat(tr: SACTrainer) -> Tensor:
        return torch.cat([p.detach().flatten() for p in (*tr.nets.actor.parameters(), *tr.nets.critic.parameters())])

    ref, _, draw = _learner(35, 2, 128, 2, 256, seed=2)
    fused, nudged = _fused(copy.deepcopy(ref)), copy.deepcopy(ref)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in nudged.nets.parameters():
            p.mul_(1 + 1e-7 * torch.randn(p.shape, generator=g))
    for i in range(100):
        batch = draw()
        for tr in (ref, fused, nudged):
            tr.update(batch, i)
    base = flat(ref)
    fused_off = float((flat(fused) - base).norm() / base.norm())
    rounding = float((flat(nudged) - base).norm() / base.norm())
    assert fused_off < 1e-6, fused_off
    assert fused_off < 3 * rounding, (fused_off, rounding)


@needs_kernel
def test_a_diverged_update_raises_and_steps_nothing() -> None:
    tr, b, _ = _learner(35, 2, 64, 2, 32)
    _fused(tr)
    with torch.no_grad():
        tr.nets.critic.weights[0][1, 3, 5] = float("nan")  # every q of member 1: the critic loss is NaN
    before = _state(tr)
    with pytest.raises(Diverged) as err:
        tr.update(b, 17)
    assert err.value.step == 17
    after = _state(tr)
    for k, v in before.items():
        if k != "generator":  # the noise was drawn, as the reference draws it before its loss
            assert torch.equal(v.nan_to_num(), after[k].nan_to_num()), k


@needs_kernel
def test_the_path_is_chosen_by_cpu_and_sizes_and_refused_where_it_cannot_run(monkeypatch: pytest.MonkeyPatch) -> None:
    paths = kernels.sac_update_paths()
    build = sac_fp32.variant()
    assert build == ("avx512f" if "avx512f" in native.cpu_flags() else "avx2")
    settings = SACSettings(env_steps=10, warmup_steps=1, checkpoint_every=10, checkpoint_episodes=1, hidden_dim=128)
    spec = CQLSpec(35, 2, 128, 2, False, 1)
    assert paths.choose(spec, settings) == f"float32, fused sac ({build})"
    # a width the panel does not divide, goals: the reference
    assert paths.choose(CQLSpec(35, 2, 40, 2, False, 1), settings.model_copy(update={"hidden_dim": 40})) is None
    assert paths.choose(CQLSpec(35, 2, 128, 2, True, 4), settings) is None
    # off for new runs (a benchmark's A/B) ...
    before = sac_fp32.use_kernel(False)
    try:
        assert paths.choose(spec, settings) is None
        # ... while a run recorded on the kernel still binds it
        tr, _, _ = _learner(35, 2, 128, 2, 16)
        tr.use_path(f"float32, fused sac ({build})", paths)
        assert tr.update_path == f"float32, fused sac ({build})"
    finally:
        sac_fp32.use_kernel(before)
    # a path this machine cannot run, or no paths offered: refused, never another path instead
    tr, _, _ = _learner(35, 2, 128, 2, 16)
    missing = (
        "avx2" if "avx2" not in native.cpu_flags() else ("avx512f" if "avx512f" not in native.cpu_flags() else None)
    )
    if missing is not None:
        with pytest.raises(SACPathError, match="cannot run here"):
            tr.use_path(f"float32, fused sac ({missing})", paths)
    with pytest.raises(SACPathError):
        tr.use_path("float32, fused sac (avx2)", None)
    with pytest.raises(SACPathError):
        tr.use_path("float32, something else", paths)
    assert tr.update_path == REFERENCE_PATH
