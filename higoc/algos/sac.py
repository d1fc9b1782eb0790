"""Soft actor-critic trained online on a task: the behaviour policies of the driving data, made
the way the paper made its data (Sec. IV-A: "an expert is trained using SAC with the default
reward function ... Medium datasets are collected by first training the expert using SAC,
early stopping the training, and recording the trajectories with the half-trained expert").

One SAC run (``train_sac``) is shared by a task's expert, medium and medium-replay datasets:
it keeps the deterministic policy's return measured every ``checkpoint_every`` env steps (the
curve), the actor at each of those checkpoints, and its whole replay buffer. The rules that
pick the expert and the medium checkpoint from the curve (``select_expert``,
``select_medium``) are pure functions; ``sac_dataset`` records a dataset from a run, with the
checkpoint policy's own stochastic actions, as D4RL recorded its SAC data.

The networks are the CQL learner's (higoc.algos.cql.CQLNets, goals off) and so are the actor
and temperature losses; the critic's loss here is the plain soft TD loss, without the
conservative term. ``SACTrainer.update`` is the only place that steps optimisers: by the PyTorch
update here (REFERENCE_PATH) or by a fused one a caller offers (``UpdatePaths``; higoc.pipeline
offers higoc.kernels.sac_fp32's), the run recording which (``update_path``).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from higoc.algos.cql import CQLNets, CQLSpec, TrainBatch, actor_loss
from higoc.algos.nets import (
    MetricSink,
    Normalizer,
    TanhGaussianActor,
    check_finite,
    module_from_state,
    polyak_update,
    state_dict_cpu,
)
from higoc.atomic import write_atomic
from higoc.config import SAC_RULE_FIELDS, SACSettings
from higoc.data.datasets import FORMAT_VERSION, REFERENCE_SEED_OFFSET, Dataset, DatasetMeta, Recording, record_episodes
from higoc.envs.behaviour import make_behaviour
from higoc.envs.evaluation import evaluate
from higoc.envs.tasks import make_task

# Reset seeds of a SAC run, disjoint from the evaluation's (seed * 1000 + i < 10^9), the reference
# scores' ([10^9, 1.012 * 10^9)) and collection's (from 3 * 10^9): see higoc.data.datasets.
# Checkpoint evaluations: evaluation seed CHECKPOINT_SEED_OFFSET + data seed, i.e. episode i
# resets with 1.1 * 10^9 + data seed * 1000 + i (< 1.112 * 10^9). Training episode j resets with
# TRAIN_SEED_BASE + data seed * TRAIN_EPISODES_PER_SEED + (j mod TRAIN_EPISODES_PER_SEED), in
# [1.2 * 10^9, 1.92 * 10^9): a run of more episodes than that reuses its own first starts.
CHECKPOINT_SEED_OFFSET = 1_100_000
TRAIN_SEED_BASE = 1_200_000_000
TRAIN_EPISODES_PER_SEED = 60_000

_log = logging.getLogger(__name__)
RUN_FORMAT = 1


def checkpoint_seed(seed: int) -> int:
    """The evaluation seed (higoc.envs.evaluation.episode_seed) of a run's checkpoint returns."""
    return CHECKPOINT_SEED_OFFSET + int(seed)


def train_seed(seed: int, episode: int) -> int:
    """Reset seed of training episode ``episode`` of the SAC run under data seed ``seed``."""
    return TRAIN_SEED_BASE + int(seed) * TRAIN_EPISODES_PER_SEED + int(episode) % TRAIN_EPISODES_PER_SEED


# -- losses ----------------------------------------------------------------------------------


def sac_critic_loss(
    batch: TrainBatch, nets: CQLNets, discount: float, generator: torch.Generator | None
) -> tuple[Tensor, dict[str, Tensor]]:
    """Soft policy evaluation of SAC (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
    Applications", eq. 5 with the clipped double-Q target of its Sec. 6):

        J_Q = 1/2 E_e E_(s,a,r,s')~D [(Q_e(s, a) - y)^2],
        y   = r + gamma (1 - done) (min_e Qbar_e(s', a') - alpha log pi(a' | s')),  a' ~ pi(. | s')

    ``done`` marks a terminal step (a crash, the maze goal); a time limit bootstraps.
    """
    x = nets.features(batch.observations, None, None)
    x_next = nets.features(batch.next_observations, None, None)
    alpha = nets.log_alpha.exp().detach()
    with torch.no_grad():
        a_next, logp_next = nets.actor.sample(x_next, 1, generator)  # (B, 1, act), (B, 1)
        q_next = nets.target_critic(x_next, a_next).min(0).values.squeeze(-1)  # (E, B, 1) -> (B,)
        y = batch.rewards + discount * (1.0 - batch.dones) * (q_next - alpha * logp_next.squeeze(-1))
    q = nets.critic(x, batch.actions.unsqueeze(1)).squeeze(-1)  # (E, B)
    loss = 0.5 * (q - y.unsqueeze(0)).pow(2).mean()
    return loss, {
        "critic/td_loss": loss.detach(),
        "critic/q_data": q.mean().detach(),
        "critic/target": y.mean().detach(),
    }


# -- replay buffer -----------------------------------------------------------------------------


class ReplayBuffer:
    """Every transition of the run, in order (capacity = the run's env steps, nothing is dropped):
    sampled uniformly for the updates, and kept whole for medium-replay (D4RL's replay buffer
    "up to the medium checkpoint").

    ``sample`` gathers into one preallocated batch (numpy ``take`` into arrays that the batch's
    tensors share): the batch it returns is overwritten by the next call, so an update consumes
    it before the next is drawn (as ``train_sac`` does)."""

    FIELDS = (
        "observations",
        "actions",
        "rewards",
        "next_observations",
        "terminals",
        "timeouts",
        "collisions",
        "successes",
    )

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, batch_size: int, crash_penalty: float) -> None:
        self.crash_penalty = float(crash_penalty)
        self.observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, act_dim), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.terminals = np.zeros(capacity, dtype=np.bool_)
        self.timeouts = np.zeros(capacity, dtype=np.bool_)
        self.collisions = np.zeros(capacity, dtype=np.bool_)
        self.successes = np.zeros(capacity, dtype=np.bool_)  # the task's success flag (for the meta)
        self._dones = np.zeros(capacity, dtype=np.float32)  # terminals as the TD target's 0/1
        self.size = 0
        self._out = (  # the batch's arrays, which its tensors share
            np.zeros((batch_size, obs_dim), dtype=np.float32),
            np.zeros((batch_size, act_dim), dtype=np.float32),
            np.zeros((batch_size, obs_dim), dtype=np.float32),
            np.zeros(batch_size, dtype=np.float32),
            np.zeros(batch_size, dtype=np.float32),
        )
        self._batch = TrainBatch(*(torch.from_numpy(a) for a in self._out))

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, step: Any) -> None:
        i = self.size
        self.observations[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_observations[i] = next_obs
        self.terminals[i] = step.terminated
        self._dones[i] = float(step.terminated)
        self.timeouts[i] = step.truncated
        self.collisions[i] = step.crashed
        self.successes[i] = step.success
        self.size = i + 1

    def sample(self, batch_size: int, rng: np.random.Generator) -> TrainBatch:
        idx = rng.integers(0, self.size, size=batch_size)
        if batch_size != self._out[0].shape[0]:
            return TrainBatch.from_numpy(
                self.observations[idx],
                self.actions[idx],
                self.next_observations[idx],
                self._td_rewards(idx, self.rewards[idx]),
                self._dones[idx],
            )
        obs, act, next_obs, rew, done = self._out
        np.take(self.observations, idx, axis=0, out=obs)
        np.take(self.actions, idx, axis=0, out=act)
        np.take(self.next_observations, idx, axis=0, out=next_obs)
        self._td_rewards(idx, np.take(self.rewards, idx, out=rew))
        np.take(self._dones, idx, out=done)
        return self._batch

    def _td_rewards(self, idx: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        """``rewards`` (the recorded ones at ``idx``) as the TD target's, in place: less
        crash_penalty where the step crashed. Derived at sampling, in float32, so a resumed run's
        buffer gives the uninterrupted run's targets."""
        if self.crash_penalty:
            rewards -= np.float32(self.crash_penalty) * self.collisions[idx]
        return rewards

    def arrays(self, size: int | None = None) -> dict[str, np.ndarray]:
        """The first ``size`` (default: all) transitions, as views."""
        n = self.size if size is None else size
        return {name: getattr(self, name)[:n] for name in self.FIELDS}

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Refill from ``arrays`` (a prefix of a run's buffer, as ``arrays`` gave it)."""
        n = int(arrays["observations"].shape[0])
        for name in self.FIELDS:
            getattr(self, name)[:n] = arrays[name]
        self._dones[:n] = self.terminals[:n]
        self.size = n


# -- the learner -------------------------------------------------------------------------------


def make_sac_nets(obs_dim: int, act_dim: int, settings: SACSettings) -> CQLNets:
    """Flat (goal-free) actor, twin critics and temperature. Observations enter unnormalised:
    an online learner has no dataset statistics, and the tasks' features are already scaled
    (driving: [-1, 1]; mazes: cells)."""
    nets = CQLNets(
        CQLSpec(obs_dim, act_dim, settings.hidden_dim, settings.hidden_layers, False, 1), Normalizer(obs_dim)
    )
    with torch.no_grad():
        nets.log_alpha.fill_(math.log(settings.initial_temperature))
    return nets


class ForeachAdam:
    """Adam over a fixed list of fp32 parameters, stepped on a list of gradients: the ops of
    torch.optim.Adam's foreach path (no weight decay, no amsgrad) on the same values, so equal to
    ``torch.optim.Adam(params, lr, foreach=True)`` to the bit (tests/algos/test_sac_resume.py),
    without the Optimizer machinery around them (hooks, grouping by device, a step count per
    tensor read back with ``.item()``), which costs a SAC update at batch 256 about as much as
    its arithmetic. Every parameter shares one step count."""

    def __init__(
        self, params: Sequence[Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ):
        self.params = list(params)
        self.lr = float(lr)
        self.beta1, self.beta2 = float(betas[0]), float(betas[1])
        self.eps = float(eps)
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = 0

    def next_step(self) -> tuple[float, float]:
        """Count one step; its scalars: the signed step size -lr / (1 - beta1^t) and
        sqrt(1 - beta2^t), as torch.optim.Adam computes them (in double; the foreach ops round
        them to the tensors' float). A fused update (higoc.kernels.sac_fp32) steps with these."""
        self.steps += 1
        step = float(self.steps)  # torch keeps it as a float tensor and reads it back
        bias_correction1 = 1 - self.beta1**step
        bias_correction2 = 1 - self.beta2**step
        return (self.lr / bias_correction1) * -1, bias_correction2**0.5

    @torch.no_grad()
    def step(self, grads: Sequence[Tensor]) -> None:
        grads = list(grads)
        step_size, bias_correction2_sqrt = self.next_step()
        torch._foreach_lerp_(self.exp_avgs, grads, 1 - self.beta1)
        torch._foreach_mul_(self.exp_avg_sqs, self.beta2)
        torch._foreach_addcmul_(self.exp_avg_sqs, grads, grads, 1 - self.beta2)
        denom = torch._foreach_sqrt(self.exp_avg_sqs)
        torch._foreach_div_(denom, bias_correction2_sqrt)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(self.params, self.exp_avgs, denom, step_size)

    def state_dict(self) -> dict[str, Any]:
        return {"steps": self.steps, "exp_avgs": list(self.exp_avgs), "exp_avg_sqs": list(self.exp_avg_sqs)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            for mine, saved in zip(
                self.exp_avgs + self.exp_avg_sqs, state["exp_avgs"] + state["exp_avg_sqs"], strict=True
            ):
                mine.copy_(saved)
        self.steps = int(state["steps"])


# The code that computes a run's updates, recorded in its checkpoints and artifact
# ("update_path"): this module's PyTorch update (SACTrainer.update), or a fused one that a caller
# offers (UpdatePaths; higoc.kernels.sac_fp32: "float32, fused sac (avx2)"). Both compute the
# same SAC step, but in another order of sums, so a run's numbers depend on which: a run
# continues on the path it started on, and a checkpoint without the field (written before
# there was a choice) was trained on this one.
REFERENCE_PATH = "float32, pytorch"

UpdateFn = Callable[[TrainBatch, int], dict[str, Tensor]]


class UpdatePaths(Protocol):
    """The fused updates a caller offers ``train_sac`` (higoc.pipeline passes
    higoc.kernels.sac_update_paths(): the science never imports the speed code)."""

    def choose(self, spec: CQLSpec, settings: SACSettings) -> str | None:
        """The path a new run of these sizes takes on this machine (None: the reference)."""
        ...

    def bind(self, path: str, trainer: SACTrainer) -> UpdateFn | None:
        """``trainer``'s update on ``path`` (None: that path cannot run here)."""
        ...


class SACPathError(RuntimeError):
    """A run recorded on an update path that this machine or caller cannot run."""


class SACTrainer:
    """Owns the optimisers of one SAC learner; ``update(batch, step)`` is one gradient step.

    The steps are those of higoc.algos.cql.ActorCriticSteps (critic, actor against the updated
    critic, temperature, polyak), with shortcuts that leave every number as it was: Adam is
    ``ForeachAdam``, the temperature's gradient is written out (``temperature_grad``) instead of
    taken by autograd, and the temperature is one more parameter of the actor's Adam (same lr;
    Adam is per element). ``use_path`` hands the update to a fused one (``UpdatePaths``), which
    steps the same parameters and optimiser states in place."""

    def __init__(self, nets: CQLNets, settings: SACSettings, generator: torch.Generator) -> None:
        self.nets = nets
        self.settings = settings
        self.generator = generator
        self._critic_params = list(nets.critic.parameters())
        self._actor_params = list(nets.actor.parameters())
        self.critic_opt = ForeachAdam(self._critic_params, settings.lr)
        self.actor_opt = ForeachAdam([*self._actor_params, nets.log_alpha], settings.lr)
        self.target_entropy = -float(nets.spec.act_dim)  # Haarnoja et al. 2018
        self.update_path = REFERENCE_PATH
        self._fused: UpdateFn | None = None

    def optimizers(self) -> dict[str, ForeachAdam]:
        return {"critic_opt": self.critic_opt, "actor_opt": self.actor_opt}

    def use_path(self, path: str, paths: UpdatePaths | None) -> None:
        """Compute every update from now on with ``path`` (REFERENCE_PATH or one of ``paths``);
        SACPathError where it cannot run here."""
        if path == REFERENCE_PATH:
            self._fused, self.update_path = None, path
            return
        fused = paths.bind(path, self) if paths is not None else None
        if fused is None:
            raise SACPathError(
                f"this run's updates are computed by {path!r}, which cannot run here "
                f"(HIGOC_NATIVE=0, another CPU or no fused paths offered); a run continues on the path it started on"
            )
        self._fused, self.update_path = fused, path

    def update(self, batch: TrainBatch, step: int) -> dict[str, Tensor]:
        """Critic step, actor and temperature step (against the updated critic), polyak."""
        if self._fused is not None:
            return self._fused(batch, step)
        return self.reference_update(batch, step)

    def reference_update(self, batch: TrainBatch, step: int) -> dict[str, Tensor]:
        """``update`` in PyTorch through autograd (REFERENCE_PATH), whatever path is in use."""
        nets, s = self.nets, self.settings
        c_loss, metrics = sac_critic_loss(batch, nets, s.discount, self.generator)
        check_finite(c_loss, step)
        self.critic_opt.step(torch.autograd.grad(c_loss, self._critic_params))

        a_loss, logp, a_metrics = actor_loss(batch, nets, self.generator)
        check_finite(a_loss, step)
        # gradients for the actor only: the critic is read, not trained, by this loss
        grads = torch.autograd.grad(a_loss, self._actor_params)
        log_alpha = nets.log_alpha.detach()
        t_metrics = {  # temperature_loss's, before the step
            "actor/alpha": log_alpha.exp(),
            "actor/alpha_loss": -(log_alpha * (logp + self.target_entropy)).mean(),
        }
        self.actor_opt.step([*grads, temperature_grad(logp, self.target_entropy)])
        polyak_update(nets.target_critic, nets.critic, s.tau)
        return {**metrics, **a_metrics, **t_metrics}


def temperature_grad(logp: Tensor, target_entropy: float) -> Tensor:
    """d/d log_alpha of temperature_loss (higoc.algos.cql): -(log pi + target_entropy) averaged,
    computed as autograd computes it (mean's backward -1/B times each term, then the sum), so
    the step is the same to the bit."""
    return (torch.tensor(-1.0) / logp.shape[0] * (logp + target_entropy)).sum()


def sample_action(actor: TanhGaussianActor, x: Tensor, generator: torch.Generator | None) -> Tensor:
    """One action of ``actor.sample(x, 1, generator)`` without its log-probability: the same
    draw and the same arithmetic, (B, act_dim)."""
    mean, log_std = actor._dist(x)
    eps = torch.randn((x.shape[0], 1, actor.act_dim), generator=generator, dtype=mean.dtype)
    u = mean.unsqueeze(1) + log_std.exp().unsqueeze(1) * eps  # (B, 1, act_dim)
    return torch.tanh(u)[:, 0]


class ActorAgent:
    """A SAC actor as an evaluation Agent: the tanh of its mean (``stochastic=False``, the
    evaluation protocol's deterministic policy) or a sample of its tanh-Gaussian (the datasets'
    behaviour, drawn from ``generator``)."""

    def __init__(self, actor: TanhGaussianActor, stochastic: bool = False, generator: torch.Generator | None = None):
        self.actor = actor
        self.stochastic = stochastic
        self.generator = generator

    def reset(self, obs: np.ndarray) -> None:
        pass

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)  # (1, obs_dim)
        if self.stochastic:
            return sample_action(self.actor, x, self.generator)[0].numpy()
        return self.actor.mean_action(x)[0].numpy()


@dataclass(frozen=True)
class CurvePoint:
    """One checkpoint of a run: the deterministic policy after ``env_steps`` env steps,
    evaluated on the run's checkpoint episodes."""

    env_steps: int
    mean_return: float
    collision_rate: float
    success_rate: float
    wall_s: float  # seconds since the run started (its resumed parts summed)


# -- resuming a run ----------------------------------------------------------------------------

# Env steps between resumable checkpoints of a run (and one on SIGTERM). When a run checkpoints
# does not change what it computes, so this is no SAC setting and enters no key. A checkpoint
# holds the replay buffer so far (73 floats a step at roundabout's 35-d observation: 300 MB at
# 1M steps), so it is written at this interval, not every episode.
RESUME_EVERY_STEPS = 10_000
RESUME_FORMAT = 1
# env steps between sac/env_steps progress metrics
PROGRESS_EVERY_STEPS = 1_000


class SACInterrupted(BaseException):
    """A run stopped by SIGTERM after saving its resumable checkpoint at ``env_steps``. A
    BaseException, so no ``except Exception`` on the way out keeps the process alive."""

    def __init__(self, env_steps: int) -> None:
        super().__init__(f"SAC run interrupted by SIGTERM; resumable from env step {env_steps}")
        self.env_steps = env_steps


@dataclass(frozen=True)
class ResumeFile:
    """Where a run keeps its resumable checkpoint and whose it is: ``key`` (the run's behaviour
    key) is written into it, and a checkpoint of another key is never read. Every ``every`` env
    steps (at the first episode end from then on) and on SIGTERM."""

    path: Path
    key: str
    every: int = RESUME_EVERY_STEPS
    # where a packed copy goes beside it (its buffer as the actions: what a study bundle carries),
    # read when ``path`` is missing; None: none is written
    packed: Path | None = None


def _clone(value: Any) -> Any:
    """A deep copy of plain data and tensors (a state_dict, an optimiser's state)."""
    if isinstance(value, Tensor):
        return value.detach().clone()
    if isinstance(value, dict):
        return {k: _clone(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clone(v) for v in value]
    if isinstance(value, tuple):
        return tuple(_clone(v) for v in value)
    return copy.deepcopy(value)


class _Run:
    """The state of a run's loop that a resumable checkpoint saves besides the learner's."""

    def __init__(self) -> None:
        self.t = 0  # env steps done
        self.episode = 0  # the training episode in progress (reset with train_seed(seed, episode))
        self.episode_starts = [0]
        self.curve: list[CurvePoint] = []
        self.actors: list[dict[str, Tensor]] = []
        self.metrics: dict[str, float] = {}  # the last update's
        self.metric_log: list[tuple[str, int, float]] = []  # every metric reported, replayed on resume
        self.random_return = 0.0
        self.wall_s = 0.0  # seconds of the run's earlier processes
        self.stopped_flat: int | None = None  # the env step where stop_when_flat ended it


def _boundary_state(
    run: _Run, nets: CQLNets, trainer: SACTrainer, generator: torch.Generator, rng: np.random.Generator, wall_s: float
) -> dict[str, Any]:
    """Everything a run needs to continue from where it stands, an episode boundary (the next
    episode resets from its seed, so no simulator state is needed), except the buffer's arrays,
    which only grow: their length is kept, and the arrays are cut to it when written."""
    return {
        "t": run.t,
        "episode": run.episode,
        "episode_starts": list(run.episode_starts),
        "curve": [asdict(p) for p in run.curve],
        "actors": list(run.actors),  # each already a copy
        "metrics": dict(run.metrics),
        "metric_log": [list(m) for m in run.metric_log],
        "random_return": run.random_return,
        "wall_s": wall_s,
        "nets": _clone(nets.state_dict()),
        "optimizers": {name: _clone(opt.state_dict()) for name, opt in trainer.optimizers().items()},
        "generator": generator.get_state(),
        "rng": copy.deepcopy(rng.bit_generator.state),
        "torch_rng": torch.get_rng_state(),
        "buffer_size": run.t,
        "update_path": trainer.update_path,
    }


def _write_resume(
    resume: ResumeFile, state: dict[str, Any], buffer: ReplayBuffer, task: str, seed: int, s: SACSettings
) -> None:
    n = int(state["buffer_size"])
    ckpt = {
        "kind": "behaviour-resume",
        "format": RESUME_FORMAT,
        "key": resume.key,
        "task": task,
        "seed": seed,
        "settings": s.model_dump(mode="json"),
        **state,
        # copies: a view of the whole buffer would be saved whole
        "buffer": {k: torch.from_numpy(v.copy()) for k, v in buffer.arrays(n).items()},
    }
    write_atomic(resume.path, lambda fh: torch.save(ckpt, fh))
    if resume.packed is not None:
        small = pack_run(ckpt)
        write_atomic(resume.packed, lambda fh: torch.save(small, fh))


def _read_resume(resume: ResumeFile, task: str, seed: int, s: SACSettings) -> dict[str, Any] | None:
    """The checkpoint of this very run at ``resume.path`` or its packed copy, the further on of
    the two (the whole one on a tie: no replay), else None."""
    best: dict[str, Any] | None = None
    for path in (resume.path, resume.packed):
        if path is None:
            continue
        try:
            ckpt: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # missing, truncated, another format
            continue
        if _resume_of(ckpt, resume, task, seed, s) and (best is None or int(ckpt["t"]) > int(best["t"])):
            best = ckpt
    return best


def _resume_of(ckpt: Any, resume: ResumeFile, task: str, seed: int, s: SACSettings) -> bool:
    """Whether ``ckpt`` is a resumable checkpoint of this very run."""
    if not isinstance(ckpt, dict) or ckpt.get("kind") != "behaviour-resume" or ckpt.get("format") != RESUME_FORMAT:
        return False
    if (ckpt.get("key"), ckpt.get("task"), ckpt.get("seed")) != (resume.key, task, seed):
        return False
    try:
        # read through the model, so a checkpoint written before a field with a default existed
        # (stop_when_flat) still resumes the run it is
        if SACSettings.model_validate(ckpt.get("settings")) != s:
            return False
    except ValueError:
        return False
    return True


def _restore(
    ckpt: dict[str, Any],
    run: _Run,
    nets: CQLNets,
    trainer: SACTrainer,
    generator: torch.Generator,
    rng: np.random.Generator,
    buffer: ReplayBuffer,
    env: Any,
    seed: int,
) -> None:
    run.t = int(ckpt["t"])
    run.episode = int(ckpt["episode"])
    run.episode_starts = [int(i) for i in ckpt["episode_starts"]]
    run.curve = [CurvePoint(**p) for p in ckpt["curve"]]
    run.actors = list(ckpt["actors"])
    run.metrics = {str(k): float(v) for k, v in ckpt["metrics"].items()}
    run.metric_log = [(str(n), int(st), float(v)) for n, st, v in ckpt["metric_log"]]
    run.random_return = float(ckpt["random_return"])
    run.wall_s = float(ckpt["wall_s"])
    nets.load_state_dict(ckpt["nets"])
    for name, opt in trainer.optimizers().items():
        opt.load_state_dict(ckpt["optimizers"][name])
    generator.set_state(ckpt["generator"])
    rng.bit_generator.state = ckpt["rng"]
    torch.set_rng_state(ckpt["torch_rng"])
    arrays = {k: v.numpy() for k, v in ckpt["buffer"].items()}
    if is_packed(ckpt):
        arrays = replay_buffer(env, seed, run.episode_starts, arrays["actions"], str(ckpt["buffer_sha256"]))
    buffer.restore(arrays)


# -- packed runs: the buffer as its actions ----------------------------------------------------
#
# A run's replay buffer is 73 floats an env step at roundabout's 35-d observation (300 MB at 1M
# steps), too large to carry between machines in a repository; its actions are 2 floats a step.
# The training env is deterministic given its reset seeds (train_seed) and the actions, so a
# packed checkpoint or run keeps only the actions and the sha256 of the whole buffer, and the
# buffer is rebuilt by stepping a fresh env through them (roundabout: 1 to 3 ms an env step),
# checked against that digest: a resumed packed run is the run an uninterrupted one writes.


class SACReplayError(ValueError):
    """A packed run whose actions do not step this machine's env to the buffer it recorded."""


def buffer_sha256(arrays: Mapping[str, np.ndarray]) -> str:
    """The digest of a buffer's arrays (``ReplayBuffer.arrays``): names, dtypes, shapes, bytes."""
    h = hashlib.sha256()
    for name in ReplayBuffer.FIELDS:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def is_packed(ckpt: Mapping[str, Any]) -> bool:
    """Whether a resumable checkpoint or a run holds its buffer as actions only (``pack_run``)."""
    return "buffer_sha256" in ckpt and "observations" not in ckpt["buffer"]


def pack_run(ckpt: dict[str, Any]) -> dict[str, Any]:
    """A resumable checkpoint (kind behaviour-resume) or a finished run (kind behaviour) with its
    buffer cut to the actions and the whole buffer's sha256; ``replay_buffer`` rebuilds it."""
    if ckpt.get("kind") not in ("behaviour", "behaviour-resume"):
        raise ValueError(f"not a SAC run or resumable checkpoint (kind {ckpt.get('kind')!r})")
    if is_packed(ckpt):
        return dict(ckpt)
    arrays = {k: v.numpy() for k, v in ckpt["buffer"].items()}
    return {**ckpt, "buffer": {"actions": ckpt["buffer"]["actions"]}, "buffer_sha256": buffer_sha256(arrays)}


def unpack_run(ckpt: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint or run ``pack_run`` packed, its buffer rebuilt by replay and checked."""
    if not is_packed(ckpt):
        return dict(ckpt)
    env = make_task(str(ckpt["task"]))
    try:
        starts = [int(i) for i in ckpt["episode_starts"]]
        arrays = replay_buffer(env, int(ckpt["seed"]), starts, ckpt["buffer"]["actions"].numpy(), ckpt["buffer_sha256"])
    finally:
        env.close()
    out = {k: v for k, v in ckpt.items() if k != "buffer_sha256"}
    out["buffer"] = {k: torch.from_numpy(v) for k, v in arrays.items()}
    return out


def replay_buffer(
    env: Any, seed: int, episode_starts: Sequence[int], actions: np.ndarray, sha256: str
) -> dict[str, np.ndarray]:
    """The buffer a run recorded, from its actions: episode e (starting at ``episode_starts[e]``)
    reset with ``train_seed(seed, e)`` and stepped through its actions; the last segment may be an
    unfinished episode (a run that ended mid-episode). Raises SACReplayError when an episode ends
    elsewhere than the run's did or the rebuilt buffer's sha256 is not ``sha256``."""
    n = int(actions.shape[0])
    bounds = [int(i) for i in episode_starts]
    if bounds[-1] != n:
        bounds.append(n)  # an unfinished last episode
    if bounds[0] != 0 or any(b <= a for a, b in zip(bounds, bounds[1:], strict=False)) or bounds[-1] != n:
        raise SACReplayError(f"episode starts {bounds[:3]}...{bounds[-3:]} do not cut {n} actions into episodes")
    info = env.info
    buffer = ReplayBuffer(n, info.obs_dim, info.act_dim, 1, crash_penalty=0.0)  # what it recorded: no TD target here
    t0 = time.perf_counter()
    _log.info("rebuilding the replay buffer of %d env steps by replaying its actions", n)
    finished = len(episode_starts) - 1  # episodes that ended; a segment after them is unfinished
    for e, (a, b) in enumerate(zip(bounds, bounds[1:], strict=False)):
        obs = env.reset(train_seed(seed, e))
        for i in range(a, b):
            step = env.step(actions[i])
            buffer.add(obs, actions[i], step.reward, step.obs, step)
            obs = step.obs
            if (step.terminated or step.truncated) != (i == b - 1 and e < finished):
                raise SACReplayError(
                    f"replaying episode {e}: the env {'ended' if step.terminated or step.truncated else 'went on'} "
                    f"at step {i}, where the recorded run {'went on' if i < b - 1 else 'ended'}; this env "
                    "steps differently from the one that recorded the run"
                )
        if e % 2000 == 0 and e:
            _log.info("replayed %d of %d env steps (%.0f s)", b, n, time.perf_counter() - t0)
    arrays = buffer.arrays()
    got = buffer_sha256(arrays)
    _log.info("replayed %d env steps in %.0f s", n, time.perf_counter() - t0)
    if got != sha256:
        raise SACReplayError(
            f"the replayed buffer's sha256 {got[:12]}... differs from the recorded run's {sha256[:12]}...: this env "
            "steps differently from the one that recorded the run"
        )
    return arrays


@contextlib.contextmanager
def _sigterm_flag(enabled: bool) -> Iterator[list[bool]]:
    """A flag that SIGTERM sets (Python runs handlers in the main thread only: elsewhere, and
    when not ``enabled``, SIGTERM keeps its handler)."""
    flag = [False]
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: Any) -> None:
        flag[0] = True

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGTERM, previous)


def train_sac(
    task: str,
    settings: SACSettings,
    seed: int,
    progress: bool = False,
    on_point: Callable[[CurvePoint], None] | None = None,
    on_metric: MetricSink | None = None,
    resume: ResumeFile | None = None,
    on_step: Callable[[int], None] | None = None,
    paths: UpdatePaths | None = None,
) -> dict[str, Any]:
    """Online SAC on ``task`` for ``settings.env_steps`` env steps; returns the run as a plain
    checkpoint dict (``run_from_dict`` reads it back).

    The first ``warmup_steps`` actions are uniform; from then on each env step is followed by
    ``updates_per_step`` gradient steps on a batch drawn uniformly from every transition so far.
    Every ``checkpoint_every`` env steps (and at step 0, the untrained actor) the actor is saved
    and its deterministic policy evaluated on ``checkpoint_episodes`` episodes (seeds
    ``checkpoint_seed(seed)``); the uniform policy's return on the same episodes is the run's
    ``random_return``. All randomness comes from ``seed``: the initial weights, the action
    noise and the batches.

    ``on_metric`` gets ``sac/env_steps`` every PROGRESS_EVERY_STEPS env steps and at the end,
    and each checkpoint's ``sac/return`` and ``sac/collision_rate`` (step: env steps);
    ``on_step(t)`` follows every env step t (a progress file's writer).

    With ``resume``, the run writes a resumable checkpoint there (``ResumeFile``) and, started
    again, continues from it (its metrics replayed into ``on_metric`` first): the returned run
    equals an uninterrupted one's except in its wall times. On SIGTERM it saves the state at
    the last episode end and raises SACInterrupted.

    The updates are computed by the path ``paths`` chooses for these sizes on this machine (a
    fused update, higoc.kernels.sac_fp32), else by SACTrainer's PyTorch update; the run records
    which (``update_path``), and a resumed run continues on the path its checkpoint names (the
    reference where it names none), or raises SACPathError where that path cannot run here.
    """
    env = make_task(task)
    eval_env = make_task(task)  # the checkpoints' episodes leave the training episode where it is
    info = env.info
    sink = on_metric or (lambda name, step, value: None)
    t0 = time.perf_counter()
    run = _Run()

    def report(name: str, step: int, value: float) -> None:
        run.metric_log.append((name, step, value))
        sink(name, step, value)

    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            nets = make_sac_nets(info.obs_dim, info.act_dim, settings)
        generator = torch.Generator().manual_seed(seed)
        rng = np.random.default_rng(seed)
        trainer = SACTrainer(nets, settings, generator)
        buffer = ReplayBuffer(
            settings.env_steps, info.obs_dim, info.act_dim, settings.batch_size, settings.crash_penalty
        )
        eval_seed = checkpoint_seed(seed)

        def elapsed() -> float:
            return run.wall_s + time.perf_counter() - t0

        def checkpoint(steps: int) -> None:
            nets.eval()
            res = evaluate(ActorAgent(nets.actor), eval_env, settings.checkpoint_episodes, eval_seed, 0, 1)
            nets.train()
            point = CurvePoint(steps, res.mean_return, res.collision_rate, res.success_rate, elapsed())
            run.curve.append(point)
            run.actors.append(state_dict_cpu(nets.actor))
            report("sac/return", steps, point.mean_return)
            report("sac/collision_rate", steps, point.collision_rate)
            if on_point is not None:
                on_point(point)

        ckpt = _read_resume(resume, task, seed, settings) if resume is not None else None
        if ckpt is not None:
            _restore(ckpt, run, nets, trainer, generator, rng, buffer, env, seed)
            for name, at, value in run.metric_log:
                sink(name, at, value)
            trainer.use_path(str(ckpt.get("update_path", REFERENCE_PATH)), paths)
            del ckpt
        else:
            trainer.use_path(
                (paths.choose(nets.spec, settings) if paths is not None else None) or REFERENCE_PATH, paths
            )
            run.random_return = evaluate(
                make_behaviour(eval_env, "random", eval_seed), eval_env, settings.checkpoint_episodes, eval_seed, 0, 1
            ).mean_return
            checkpoint(0)
        obs = env.reset(train_seed(seed, run.episode))
        # the state at the last episode end (or the start), what SIGTERM saves; written every
        # resume.every env steps
        boundary = _boundary_state(run, nets, trainer, generator, rng, elapsed()) if resume is not None else None
        written = run.t
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=settings.env_steps, initial=run.t, desc=f"sac {task}", unit="step")
        metrics: dict[str, Tensor] = {}
        with _sigterm_flag(resume is not None) as stopped:
            for t in range(run.t + 1, settings.env_steps + 1):
                if stopped[0]:
                    assert resume is not None and boundary is not None
                    if boundary["t"] != written:
                        _write_resume(resume, boundary, buffer, task, seed, settings)
                    raise SACInterrupted(int(boundary["t"]))
                if t <= settings.warmup_steps:
                    action = rng.uniform(-1.0, 1.0, size=info.act_dim).astype(np.float32)
                else:
                    with torch.inference_mode():
                        x = torch.as_tensor(obs).unsqueeze(0)  # (1, obs_dim)
                        action = sample_action(nets.actor, x, generator)[0].numpy()
                step = env.step(action)
                buffer.add(obs, action, step.reward, step.obs, step)
                obs = step.obs
                episode_end = step.terminated or step.truncated
                if episode_end:
                    run.episode_starts.append(buffer.size)
                    run.episode += 1
                    obs = env.reset(train_seed(seed, run.episode))
                if t >= settings.warmup_steps:
                    for _ in range(settings.updates_per_step):
                        metrics = trainer.update(buffer.sample(settings.batch_size, rng), t)
                run.t = t
                flat = False
                if t % settings.checkpoint_every == 0:
                    checkpoint(t)
                    if bar is not None:
                        bar.set_postfix(
                            ret=f"{run.curve[-1].mean_return:.1f}", crash=f"{run.curve[-1].collision_rate:.2f}"
                        )
                    flat = settings.stop_when_flat and curve_flattened(run, settings)
                if t % PROGRESS_EVERY_STEPS == 0 or t == settings.env_steps or flat:
                    report("sac/env_steps", t, float(t))
                if flat:
                    run.stopped_flat = t
                    break
                if bar is not None:
                    bar.update(1)
                if on_step is not None:
                    on_step(t)
                if resume is not None and episode_end and t < settings.env_steps:
                    run.metrics = {k: float(v) for k, v in metrics.items()}
                    boundary = _boundary_state(run, nets, trainer, generator, rng, elapsed())
                    if t - written >= resume.every:
                        _write_resume(resume, boundary, buffer, task, seed, settings)
                        written = t
        if metrics:
            run.metrics = {k: float(v) for k, v in metrics.items()}
        if bar is not None:
            bar.close()
    finally:
        env.close()
        eval_env.close()
    return {
        "kind": "behaviour",
        "format": RUN_FORMAT,
        "task": task,
        "seed": seed,
        "settings": settings.model_dump(mode="json"),
        "spec": asdict(nets.spec),
        "random_return": run.random_return,
        "curve": [asdict(p) for p in run.curve],
        "actors": run.actors,
        "last_metrics": dict(run.metrics),
        "episode_starts": torch.as_tensor(np.asarray(run.episode_starts, dtype=np.int64)),
        "buffer": {k: torch.from_numpy(v.copy()) for k, v in buffer.arrays().items()},
        "wall_s": elapsed(),
        # the env step where stop_when_flat ended the run (None: it ran its env_steps)
        "stopped_flat": run.stopped_flat,
        "update_path": trainer.update_path,  # the code of its updates (REFERENCE_PATH, UpdatePaths)
    }


def curve_flattened(run: _Run, settings: SACSettings) -> bool:
    """Whether the expert rule (``select_expert``) finds the run's curve so far flattened, the test
    that ends a ``stop_when_flat`` run at a checkpoint."""
    returns = [p.mean_return for p in run.curve]
    return select_expert(returns, settings.expert_window, settings.expert_tolerance, run.random_return)[1]


# -- which checkpoints: the rules (pure functions of the curve) ------------------------------


def select_expert(returns: Sequence[float], window: int, tolerance: float, random_return: float) -> tuple[int, bool]:
    """The expert checkpoint of a run, and whether its curve has flattened.

    ``returns[i]`` is checkpoint i's measured return (i = 0: the untrained actor, never chosen
    while a trained checkpoint exists). Expert = the checkpoint of highest return among the last
    ``window`` (M) checkpoints, the earliest on ties: the policy where the run's budget stopped
    it, not a lucky early one. Flattened ("converged") = at least 2M trained checkpoints, and
    the mean of the last M returns exceeds the mean of the M before by less than ``tolerance``
    (x) times the span from ``random_return`` to the best return of the curve. The expert is the
    same whether or not the curve has flattened; the flag says whether the budget sufficed.
    """
    n = len(returns)
    if n == 0:
        raise ValueError("returns: a run has at least one checkpoint")
    first = 1 if n > 1 else 0
    lo = max(first, n - window)
    expert = lo + int(np.argmax(np.asarray(returns[lo:], dtype=np.float64)))
    trained = np.asarray(returns[first:], dtype=np.float64)
    converged = False
    if trained.shape[0] >= 2 * window:
        last = trained[-window:].mean()
        previous = trained[-2 * window : -window].mean()
        span = max(float(trained.max()) - random_return, 0.0)
        converged = bool(last - previous < tolerance * span)
    return expert, converged


def select_medium(
    returns: Sequence[float], expert: int, random_return: float, expert_return: float, band: float
) -> tuple[int, bool]:
    """The medium checkpoint of a run (D4RL's "early-stopped" policy), and whether it lies in the band.

    Halfway = random_return + (expert_return - random_return) / 2. Medium = the earliest trained
    checkpoint i (1 <= i <= expert) whose return lies within ``band`` (b) times
    |expert_return - random_return| of halfway, i.e. whose normalized score is within
    50 +- 100 b. None in the band: the one of those checkpoints closest to halfway (the earliest
    on ties), reported as out of band.
    """
    if not 0 <= expert < len(returns):
        raise ValueError(f"expert: checkpoint {expert} is not on a curve of {len(returns)}")
    candidates = list(range(1, expert + 1)) or [expert]
    halfway = random_return + 0.5 * (expert_return - random_return)
    width = band * abs(expert_return - random_return)
    distance = [abs(float(returns[i]) - halfway) for i in candidates]
    for i, d in zip(candidates, distance, strict=True):
        if d <= width:
            return i, True
    return candidates[int(np.argmin(distance))], False


def select_goal_reacher(
    successes: Sequence[float], flips: Sequence[float], returns: Sequence[float], window: int
) -> int:
    """The checkpoint of a goal-reaching run (the antmaze data's ant, higoc.envs.ant) that the
    data is recorded with: among the last ``window`` (M) trained checkpoints, the one of highest
    success rate, then fewest flips, then highest return; the latest on full ties (the policy
    where the budget stopped it). Checkpoint 0, the untrained actor, only when it is all there is."""
    n = len(successes)
    if n == 0 or not len(flips) == len(returns) == n:
        raise ValueError("successes, flips, returns: one value per checkpoint, at least one")
    first = 1 if n > 1 else 0
    lo = max(first, n - window)
    return max(range(lo, n), key=lambda i: (float(successes[i]), -float(flips[i]), float(returns[i]), i))


# -- the datasets recorded from a run ---------------------------------------------------------


@dataclass(frozen=True)
class SACRun:
    """A finished run as read back from its artifact (``train_sac``'s dict)."""

    task: str
    seed: int
    settings: SACSettings
    spec: CQLSpec
    random_return: float  # the uniform policy on the checkpoints' episodes
    curve: tuple[CurvePoint, ...]
    actors: tuple[dict[str, Tensor], ...]  # the actor's state at each curve point
    buffer: dict[str, np.ndarray]  # every transition, in order (ReplayBuffer.arrays)
    episode_starts: np.ndarray  # (E + 1,) or (E,): where each training episode began
    stopped_flat: int | None = None  # the env step where stop_when_flat ended the run, if it did
    update_path: str = REFERENCE_PATH  # the code of its updates (a run of older code: the reference)

    def actor(self, index: int) -> TanhGaussianActor:
        spec = self.spec
        return module_from_state(
            lambda: TanhGaussianActor(spec.obs_dim, spec.act_dim, spec.hidden_dim, spec.hidden_layers),
            self.actors[index],
        )


def run_from_dict(ckpt: dict[str, Any]) -> SACRun:
    if ckpt.get("kind") != "behaviour" or ckpt.get("format") != RUN_FORMAT:
        raise ValueError(
            f"not a SAC run of format {RUN_FORMAT} (kind {ckpt.get('kind')!r}, format {ckpt.get('format')!r})"
        )
    return SACRun(
        task=str(ckpt["task"]),
        seed=int(ckpt["seed"]),
        settings=SACSettings.model_validate(ckpt["settings"]),
        spec=CQLSpec(**ckpt["spec"]),
        random_return=float(ckpt["random_return"]),
        curve=tuple(CurvePoint(**p) for p in ckpt["curve"]),
        actors=tuple(ckpt["actors"]),
        buffer={k: v.numpy() for k, v in ckpt["buffer"].items()},
        episode_starts=ckpt["episode_starts"].numpy(),
        stopped_flat=None if ckpt.get("stopped_flat") is None else int(ckpt["stopped_flat"]),
        update_path=str(ckpt.get("update_path", REFERENCE_PATH)),
    )


@dataclass(frozen=True)
class Checkpoints:
    """Where the rules put the expert and the medium checkpoint of a run."""

    expert: int
    medium: int
    converged: bool
    medium_in_band: bool


def choose_checkpoints(run: SACRun, rules: SACSettings) -> Checkpoints:
    """``select_expert`` then ``select_medium`` on the run's curve, with ``rules``'
    expert_window, expert_tolerance and medium_band (SAC_RULE_FIELDS)."""
    returns = [p.mean_return for p in run.curve]
    expert, converged = select_expert(returns, rules.expert_window, rules.expert_tolerance, run.random_return)
    medium, in_band = select_medium(returns, expert, run.random_return, returns[expert], rules.medium_band)
    return Checkpoints(expert, medium, converged, in_band)


def replay_prefix(run: SACRun, env_steps: int) -> Recording:
    """The run's first ``env_steps`` transitions as episodes (medium-replay, as D4RL's: the replay
    buffer up to the medium checkpoint, the warm-up's random steps included). The training
    episode in progress at that step ends there as a timeout."""
    if not 0 < env_steps <= run.buffer["observations"].shape[0]:
        raise ValueError(f"env_steps: {env_steps} is not within the run's {run.buffer['observations'].shape[0]} steps")
    arrays = {k: v[:env_steps].copy() for k, v in run.buffer.items()}
    successes = arrays.pop("successes")
    if not (arrays["terminals"][-1] or arrays["timeouts"][-1]):
        arrays["timeouts"][-1] = True
    starts = [int(s) for s in run.episode_starts if s < env_steps] + [env_steps]
    arrays["episode_starts"] = np.asarray(starts, dtype=np.int64)
    ends = arrays["episode_starts"][1:] - 1
    returns = np.add.reduceat(arrays["rewards"].astype(np.float64), arrays["episode_starts"][:-1])
    crashes = np.maximum.reduceat(arrays["collisions"], arrays["episode_starts"][:-1])
    heads = arrays["episode_starts"][:-1]
    return Recording(
        arrays,
        [float(r) for r in returns],
        [bool(c) for c in crashes],
        [bool(s) for s in successes[ends]],
        [bool(s) for s in np.maximum.reduceat(successes, heads)],
        [arrays["observations"][i] for i in heads],
    )


def sac_dataset(
    run: SACRun,
    quality: str,
    episodes: int,
    seed: int,
    reference_episodes: int,
    rules: SACSettings,
    run_key: str,
    progress: bool = False,
) -> Dataset:
    """A dataset of ``quality`` from a SAC run (paper Sec. IV-A; D4RL's way).

    expert / medium: ``episodes`` episodes of that checkpoint's stochastic policy (actions sampled
    from its tanh-Gaussian, torch generator seeded by ``seed``), reset seeds
    ``collection_seed(seed, i)``. medium-replay: ``replay_prefix`` up to the medium checkpoint
    (``episodes`` is not used; the meta counts the buffer's episodes). Reference scores on the
    reference episodes (seed REFERENCE_SEED_OFFSET + seed): random = the uniform policy,
    expert = the SAC expert checkpoint's deterministic policy, so NS = 100 is the SAC expert.
    """
    choice = choose_checkpoints(run, rules)
    env = make_task(run.task)
    try:
        if quality in ("expert", "medium"):
            index = choice.expert if quality == "expert" else choice.medium
            agent = ActorAgent(run.actor(index), stochastic=True, generator=torch.Generator().manual_seed(seed))
            rec = record_episodes(
                env, agent, episodes, seed, desc=f"record {run.task} sac {quality}" if progress else None
            )
        elif quality == "medium-replay":
            index = choice.medium
            rec = replay_prefix(run, run.curve[index].env_steps)
        else:
            raise ValueError(f"quality: a SAC run records expert, medium or medium-replay, not {quality!r}")
        ref_seed = REFERENCE_SEED_OFFSET + int(seed)
        random_res = evaluate(make_behaviour(env, "random", ref_seed), env, reference_episodes, ref_seed, 0.0, 1.0)
        expert_res = evaluate(ActorAgent(run.actor(choice.expert)), env, reference_episodes, ref_seed, 0.0, 1.0)
        observation = env.observation
    finally:
        env.close()
    point, expert_point, medium_point = run.curve[index], run.curve[choice.expert], run.curve[choice.medium]
    kind = "replay buffer up to" if quality == "medium-replay" else "stochastic policy at"
    meta = DatasetMeta(
        task=run.task,
        quality=quality,
        behaviour=f"SAC {kind} {point.env_steps} env steps",
        episodes=len(rec.returns),
        seed=seed,
        format_version=FORMAT_VERSION,
        random_return=random_res.mean_return,
        expert_return=expert_res.mean_return,
        reference_episodes=reference_episodes,
        **rec.behaviour_fields(),
        observation=observation,
        behaviour_source="sac",
        source={
            "kind": "sac",
            "run_key": run_key,
            "run_env_steps": run.settings.env_steps,
            "run_stopped_flat": run.stopped_flat,  # stop_when_flat ended the run here (None: it did not)
            "env_steps": point.env_steps,  # the checkpoint this dataset used (medium-replay: up to)
            "checkpoint_return": point.mean_return,  # its deterministic return on the run's checkpoint episodes
            "expert_env_steps": expert_point.env_steps,
            "expert_checkpoint_return": expert_point.mean_return,
            "medium_env_steps": medium_point.env_steps,
            "medium_checkpoint_return": medium_point.mean_return,
            "run_random_return": run.random_return,
            "converged": choice.converged,
            "medium_in_band": choice.medium_in_band,
            "expert_collision_rate": expert_res.collision_rate,
            "rules": {name: getattr(rules, name) for name in SAC_RULE_FIELDS},
        },
    )
    return rec.dataset(meta)
