"""Network building blocks shared by the goal models, the CQL learners, IRIS and the planner.

Plain PyTorch, the reference every fast path is tested against: an observation normaliser
(dataset statistics, kept in each checkpoint), MLPs, a tanh-Gaussian actor, and the twin
critics as one batched ensemble. The speed code (higoc.kernels) subclasses these and is
installed where a learner or planner is built (higoc.pipeline), never chosen in here.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from higoc.errors import Diverged as Diverged  # re-exported: raised by check_finite


def autocast(compute_dtype: str) -> contextlib.AbstractContextManager[Any]:
    """The matmul precision of a learner's forward passes (PolicySettings.compute_dtype): bf16
    autocast on the CPU, or nothing for float32. Master weights and optimiser state stay fp32."""
    if compute_dtype == "bfloat16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    if compute_dtype != "float32":
        raise ValueError(f"compute_dtype: must be float32 or bfloat16, got {compute_dtype!r}")
    return contextlib.nullcontext()


def check_finite(loss: Tensor, step: int) -> None:
    """Raise Diverged(step) unless ``loss`` is finite (one sync per step, cheap on CPU)."""
    if not bool(torch.isfinite(loss).all()):
        raise Diverged(step)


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


class MLP(nn.Sequential):
    """Linear/ReLU stack."""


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

    def __init__(self, state_dim: int, act_dim: int, hidden_dim: int, hidden_layers: int, ensemble: int = 2) -> None:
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
        if actions.shape[1] == 1:
            return self._forward_one(x, actions[:, 0])
        return self._forward_many_batched(x, actions)

    def _forward_many_batched(self, x: Tensor, actions: Tensor) -> Tensor:
        """forward for many actions per state through autograd: the state part of layer 1 once
        per state, broadcast over the n actions, and batched matmuls over the members."""
        e = self.ensemble
        b, n, a = actions.shape
        hs = torch.baddbmm(self.b0, x.unsqueeze(0).expand(e, b, x.shape[-1]), self.w_state)  # (E, B, h)
        ha = torch.bmm(actions.reshape(1, b * n, a).expand(e, b * n, a), self.w_action)  # (E, B*n, h)
        h = torch.relu(hs.unsqueeze(2) + ha.view(e, b, n, -1))  # (E, B, n, h)
        h = h.view(e, b * n, -1)  # (E, B*n, h)
        for w, bias in zip(self.weights, self.biases, strict=True):
            h = torch.relu(torch.baddbmm(bias, h, w))
        q = torch.baddbmm(self.b_out, h, self.w_out)  # (E, B*n, 1)
        return q.view(e, b, n).float()

    def _forward_one(self, x: Tensor, action: Tensor) -> Tensor:
        """One action per state (targets, actor loss, planning): plain 2-d matmuls per member,
        which beat the batched kernels here, bf16 above all. x (B, ds), action (B, da) -> (E, B, 1)."""
        out = []
        for m in range(self.ensemble):
            h = torch.relu(torch.addmm(self.b0[m], x, self.w_state[m]) + action @ self.w_action[m])
            for w, bias in zip(self.weights, self.biases, strict=True):
                h = torch.relu(torch.addmm(bias[m], h, w[m]))
            out.append(torch.addmm(self.b_out[m], h, self.w_out[m]))  # (B, 1)
        return torch.stack(out).float()  # (E, B, 1)


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source (Alg. 1, soft target update)."""
    tp: list[Tensor] = list(target.parameters())
    sp: list[Tensor] = list(source.parameters())
    torch._foreach_lerp_(tp, sp, tau)


def state_dict_cpu(module: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


MetricSink = Callable[[str, int, float], None]  # (name, step, value)


class LoopCheckpoint(Protocol):
    """How a training loop resumes and checkpoints (higoc.pipeline.resume.Phase): ``resume(steps)``
    restores the loop's objects and returns the steps already done (0: from the start; ``steps``:
    finished before the checkpoint) with the last metrics reported; ``after(step, steps, last)``
    follows every step and may save, or save and stop the stage (SIGTERM)."""

    def resume(self, steps: int) -> tuple[int, dict[str, float]]: ...

    def after(self, step: int, steps: int, last: dict[str, float]) -> None: ...


class Checkpoints(Protocol):
    """A stage's checkpointer as its learners see it: one ``phase`` per training loop, given the
    objects that loop mutates (trainers, modules, optimisers, generators)."""

    def phase(self, objects: Sequence[Any]) -> LoopCheckpoint: ...


def loop_checkpoint(checkpoints: Checkpoints | None, *objects: Any) -> LoopCheckpoint | None:
    return None if checkpoints is None else checkpoints.phase(objects)


ModuleT = TypeVar("ModuleT", bound=nn.Module)


class UpdateLoop(Generic[ModuleT]):
    """``fit`` for a trainer whose ``update(batch, step)`` is one gradient step of ``nets``
    (CQLTrainer, IQLTrainer): the loop, its metrics every ``settings.metrics_every`` steps, and
    the train/eval mode around it."""

    nets: ModuleT
    settings: Any  # PolicySettings (its metrics_every)

    def update(self, batch: Any, step: int) -> dict[str, Tensor]:
        raise NotImplementedError

    def fit(
        self,
        batches: Callable[[int], Any],
        steps: int,
        on_metric: MetricSink | None = None,
        progress: bool = False,
        desc: str = "policy",
        after_step: Callable[[int], None] | None = None,
        checkpoints: Checkpoints | None = None,
    ) -> dict[str, float]:
        """Run ``steps`` updates, batches(step) giving each one's batch; metrics every
        settings.metrics_every steps (and at the end) through on_metric; after_step(step)
        after each update; the trainer's state in the stage's ``checkpoints``."""
        self.nets.train()
        last = train_loop(
            steps,
            lambda step: self.update(batches(step), step),
            self.settings.metrics_every,
            on_metric,
            progress,
            desc,
            after_step,
            loop_checkpoint(checkpoints, self),
        )
        self.nets.eval()
        return last


def train_loop(
    steps: int,
    update: Callable[[int], Mapping[str, Tensor | float]],
    metrics_every: int,
    on_metric: MetricSink | None,
    progress: bool,
    desc: str,
    after_step: Callable[[int], None] | None = None,
    checkpoint: LoopCheckpoint | None = None,
) -> dict[str, float]:
    """Run ``update(step)`` for step 1..steps (one optimiser step each). Every
    ``metrics_every`` steps and at the last one, that step's metrics go to ``on_metric``;
    ``after_step(step)`` follows every update (the pipeline's learning-curve evaluations).
    With a ``checkpoint``, the loop starts after the steps it restored and reports every step
    to it (higoc.pipeline.resume). Returns the last metrics reported. The one loop of every
    learner here."""
    done, last = (0, {}) if checkpoint is None else checkpoint.resume(steps)
    it: Iterable[int] = range(done + 1, steps + 1)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, leave=False, initial=done, total=steps)
    for step in it:
        metrics = update(step)
        if step % metrics_every == 0 or step == steps:
            last = {k: float(v) for k, v in metrics.items()}
            if on_metric is not None:
                for k, v in last.items():
                    on_metric(k, step, v)
        if after_step is not None:
            after_step(step)
        if checkpoint is not None:
            checkpoint.after(step, steps, last)
    return last


def module_from_state(build: Callable[[], ModuleT], state: Mapping[str, Tensor]) -> ModuleT:
    """``build()`` with ``state`` loaded (strict), in eval mode: every checkpoint loader's body.

    Building draws initial weights from torch's default generator, which ``state`` then
    overwrites; the generator is left as it was, or whatever a stage loads before building its
    own networks would change their initialisation (a higoc policy with eta > 0 loads the goal
    model first: docs/findings.md, the eta ablation).
    """
    with torch.random.fork_rng(devices=[]):
        module = build()
    module.load_state_dict(dict(state), strict=True)
    module.eval()
    return module
