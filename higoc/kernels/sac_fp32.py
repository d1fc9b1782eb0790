"""The whole SAC update in fp32 on AVX2+FMA or AVX-512F (higoc/kernels/sac_fp32.c): what
higoc.algos.sac.SACTrainer.update computes (critic step on the clipped double-Q soft target,
actor and temperature step against the stepped critics, polyak), with the backward written out
and the elementwise ops fused, in one C call an update and no autograd. The equations are
Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications": eq. 5 (the critic's soft
TD loss, with the clipped double-Q target of Sec. 6), eq. 7 (the actor's) and eq. 18 (the
temperature's), written out with their gradients in the C file's header.

On one core of the Zen 3 kind the PyTorch update spends about 60 % of its time outside its
matmuls: autograd's graph and some 75 small elementwise ops a pass, each a call into ATen over
a (256, 2) or (256, 128) tensor (BENCHMARKS.md, "SAC behaviour run"). Here the products run
through vec_fp32.h's register tile with bias, relu and relu's mask in its epilogue, and the
tanh-Gaussian, the losses, Adam and polyak are single passes over the elements.

The noise is drawn here, with the trainer's generator, as the reference draws it (two
``torch.randn((B, 1, act_dim))``, the target's first), so both paths see the same numbers and
leave the generator in the same state. Parameters and Adam's moments are the trainer's own
tensors, stepped in place: its checkpoints are the reference's in layout. The mathematics is the
C file's, checked against the reference in tests/kernels/test_sac_fp32.py; sums run in another
order, so a run's numbers differ from the reference's at fp32 rounding and grow apart from
there, and the run records which path it took (``path``; higoc.algos.sac.REFERENCE_PATH).
"""

from __future__ import annotations

import ctypes
import re
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from higoc.errors import Diverged
from higoc.kernels import native

if TYPE_CHECKING:  # higoc.algos.sac loads the tasks: not for every user of higoc.kernels
    from higoc.algos.cql import CQLSpec, TrainBatch
    from higoc.algos.sac import SACTrainer, UpdateFn
    from higoc.config import SACSettings

SOURCE = "higoc/kernels/sac_fp32.c"
PATH_PREFIX = "float32, fused sac"
METRICS = (
    "critic/td_loss",
    "critic/q_data",
    "critic/target",
    "actor/loss",
    "actor/entropy",
    "actor/q",
    "actor/alpha",
    "actor/alpha_loss",
)
MAX_LAYERS = 16
_I, _F, _P = ctypes.c_int, ctypes.c_float, ctypes.c_void_p


class _Call(ctypes.Structure):
    """sac_call of higoc/kernels/sac_fp32.c."""

    _fields_ = (
        [(name, _I) for name in ("B", "ds", "da", "H", "L", "E")]
        + [
            (name, _F)
            for name in (
                "discount",
                "tau",
                "target_entropy",
                "adam_w1",
                "adam_beta2",
                "adam_w2",
                "adam_eps",
                "critic_step_size",
                "critic_bc2_sqrt",
                "actor_step_size",
                "actor_bc2_sqrt",
            )
        ]
        + [
            (name, _P)
            for name in (
                "obs",
                "act",
                "next_obs",
                "rew",
                "done",
                "norm_mean",
                "norm_std",
                "eps_next",
                "eps_pi",
                "critic",
                "critic_m",
                "critic_v",
                "target",
                "actor",
                "actor_m",
                "actor_v",
                "work",
                "metrics",
            )
        ]
    )


def _bind(lib: ctypes.CDLL) -> None:
    lib.higoc_sac_update.argtypes = [ctypes.POINTER(_Call)]
    lib.higoc_sac_update.restype = _I
    lib.higoc_sac_workspace.argtypes = [ctypes.POINTER(_Call)]
    lib.higoc_sac_workspace.restype = ctypes.c_long
    lib.higoc_sac_panel.restype = _I


_KERNEL = native.VectorKernel("sac_fp32", _bind)
_enabled = True


def variant() -> str | None:
    """Which build a new run uses here: "avx2" or "avx512f" (None where none runs)."""
    return _KERNEL.variant()


def why_not() -> str | None:
    """Why the kernel is not in use on this machine (None when it is)."""
    return _KERNEL.why_not()


def use_kernel(enabled: bool) -> bool:
    """Turn the fused update on or off for new runs in this process (benchmarks' A/B within one
    run); returns the previous setting. A run resumed from a checkpoint continues on the path it
    recorded either way. HIGOC_NATIVE=0 turns the kernel off for good (a run recorded on it then
    cannot resume: higoc.algos.sac.SACPathError)."""
    global _enabled
    before, _enabled = _enabled, enabled
    return before


def path_of(build: str) -> str:
    """The update path a run records for a build ("avx2", "avx512f")."""
    return f"{PATH_PREFIX} ({build})"


def _library(build: str) -> ctypes.CDLL | None:
    """The kernel's ``build``, loaded (None where the CPU or compiler cannot run it, or
    HIGOC_NATIVE=0). ``use_kernel`` does not enter here: it keeps new runs off the kernel, while
    a run that recorded the kernel's path continues on it."""
    if build not in ("avx2", "avx512f"):
        return None
    lib = native.load(f"sac_fp32_{build}")
    if lib is not None:
        _bind(lib)
    return lib


def fits(spec: CQLSpec, hidden_layers: int, panel: int) -> bool:
    """Whether the kernel computes a learner of these sizes: flat (no goals), a hidden width
    that is a multiple of its panel (16 columns on AVX2, 32 on AVX-512), at most 16 layers."""
    return not spec.goal_conditioned and spec.hidden_dim % panel == 0 and 1 <= hidden_layers <= MAX_LAYERS


class SACPaths:
    """The fused update as higoc.algos.sac.UpdatePaths: new runs take the widest build the CPU
    runs (where their sizes fit); a resumed run gets the build its checkpoint names."""

    def choose(self, spec: CQLSpec, settings: SACSettings) -> str | None:
        if not _enabled:
            return None
        build = variant()
        lib = _library(build) if build is not None else None
        if build is None or lib is None or not fits(spec, settings.hidden_layers, int(lib.higoc_sac_panel())):
            return None
        return path_of(build)

    def bind(self, path: str, trainer: SACTrainer) -> UpdateFn | None:
        found = re.fullmatch(re.escape(PATH_PREFIX) + r" \((\w+)\)", path)
        lib = _library(found.group(1)) if found else None
        spec = trainer.nets.spec
        if lib is None or not fits(spec, trainer.settings.hidden_layers, int(lib.higoc_sac_panel())):
            return None
        return FusedSACUpdate(lib, trainer)


def _ptrs(ts: Sequence[Tensor]) -> Any:
    for t in ts:
        assert t.dtype == torch.float32 and t.is_contiguous() and t.device.type == "cpu", "fp32 contiguous CPU tensors"
    return (ctypes.c_void_p * len(ts))(*[int(t.data_ptr()) for t in ts])


class FusedSACUpdate:
    """``trainer.update`` by higoc/kernels/sac_fp32.c: the same parameters, Adam moments and
    step counts, the same draws from ``trainer.generator``, the same metrics (0-d tensors)."""

    def __init__(self, lib: ctypes.CDLL, trainer: SACTrainer) -> None:
        nets, s = trainer.nets, trainer.settings
        spec = nets.spec
        self.lib, self.trainer = lib, trainer
        self.act_dim = spec.act_dim
        critic = list(nets.critic.parameters())
        target = list(nets.target_critic.parameters())
        actor = [*nets.actor.parameters(), nets.log_alpha]
        c_opt, a_opt = trainer.critic_opt, trainer.actor_opt
        assert [p.data_ptr() for p in c_opt.params] == [p.data_ptr() for p in critic]
        assert [p.data_ptr() for p in a_opt.params] == [p.data_ptr() for p in actor]
        # the arrays of pointers: the trainer's tensors, which every step updates in place
        # (load_state_dict copies into them too)
        self._arrays = [
            _ptrs(critic),
            _ptrs(c_opt.exp_avgs),
            _ptrs(c_opt.exp_avg_sqs),
            _ptrs(target),
            _ptrs(actor),
            _ptrs(a_opt.exp_avgs),
            _ptrs(a_opt.exp_avg_sqs),
        ]
        self._keep = (critic, target, actor, nets.normalizer.mean, nets.normalizer.std)
        call = _Call(
            B=s.batch_size,
            ds=spec.obs_dim,
            da=spec.act_dim,
            H=spec.hidden_dim,
            L=s.hidden_layers,
            E=nets.critic.ensemble,
            discount=s.discount,
            tau=s.tau,
            target_entropy=trainer.target_entropy,
            adam_w1=1 - c_opt.beta1,
            adam_beta2=c_opt.beta2,
            adam_w2=1 - c_opt.beta2,
            adam_eps=c_opt.eps,
            norm_mean=int(nets.normalizer.mean.data_ptr()),
            norm_std=int(nets.normalizer.std.data_ptr()),
        )
        assert (c_opt.beta1, c_opt.beta2, c_opt.eps) == (a_opt.beta1, a_opt.beta2, a_opt.eps)
        assert nets.critic.b0.shape[-1] == spec.hidden_dim and len(nets.critic.weights) == s.hidden_layers - 1
        for name, arr in zip(
            ("critic", "critic_m", "critic_v", "target", "actor", "actor_m", "actor_v"), self._arrays, strict=True
        ):
            setattr(call, name, ctypes.addressof(arr))
        self.call = call
        self._batch = s.batch_size
        self._work = torch.empty(int(lib.higoc_sac_workspace(ctypes.byref(call))))
        self.metrics = torch.empty(len(METRICS))
        call.work, call.metrics = int(self._work.data_ptr()), int(self.metrics.data_ptr())

    def __call__(self, batch: TrainBatch, step: int) -> dict[str, Tensor]:
        tr, call = self.trainer, self.call
        b = int(batch.observations.shape[0])
        if b != call.B:
            call.B = b
            self._work = torch.empty(int(self.lib.higoc_sac_workspace(ctypes.byref(call))))
            call.work = int(self._work.data_ptr())
        # the reference's draws in its order: a' ~ pi(. | s') in the critic loss, then a ~ pi(. | s)
        eps_next = torch.randn((b, 1, self.act_dim), generator=tr.generator, dtype=torch.float32)
        eps_pi = torch.randn((b, 1, self.act_dim), generator=tr.generator, dtype=torch.float32)
        parts = (batch.observations, batch.actions, batch.next_observations, batch.rewards, batch.dones)
        ins = [t if t.is_contiguous() and t.dtype == torch.float32 else t.float().contiguous() for t in parts]
        call.obs, call.act, call.next_obs, call.rew, call.done = (int(t.data_ptr()) for t in ins)
        call.eps_next, call.eps_pi = int(eps_next.data_ptr()), int(eps_pi.data_ptr())
        call.critic_step_size, call.critic_bc2_sqrt = tr.critic_opt.next_step()
        call.actor_step_size, call.actor_bc2_sqrt = tr.actor_opt.next_step()
        rc = self.lib.higoc_sac_update(ctypes.byref(call))
        if rc != 0:
            # the optimisers that did not step do not count the step (the reference raises
            # before stepping them): 2 = the critics stepped, the actor not; else neither
            tr.actor_opt.steps -= 1
            if rc != 2:
                tr.critic_opt.steps -= 1
            if rc in (1, 2):
                raise Diverged(step)
            raise RuntimeError(f"higoc_sac_update returned {rc} (sizes it does not take)")
        return dict(zip(METRICS, self.metrics.clone().unbind(0), strict=True))
