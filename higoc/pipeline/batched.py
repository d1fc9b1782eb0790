"""The policy stage for several seeds at once: the members of one study cell train as one
stacked program (higoc.algos.stacked) and each writes the artifact it would have written alone.

`build_policies(cfgs, ...)` takes configs of one batch key (`check_batch`: distinct policy
stages, whatever their seeds) and returns one outcome per member: None (its artifact is
written at its path) or the error that stopped it (a member whose loss stopped being finite
gets ``Diverged`` at that step; the others go on). Each member keeps its own initial weights,
data order, RNG streams, optimiser state, learning curve and metrics, as `build_policy` gives
them, all by its place in the batch and built from its own config: members that share a seed
(HiGoC and HiGoC-no-noise, a CVAE and a VAE goal model) start from the same weights and draw
the same streams, as they do alone, and part where their configs part. The artifact's
checkpoint holds the same entries, with ``critic_path`` naming the stacked critic. Configs with one
`ExperimentConfig.policy_batch_key` (an algorithm with a stacked learner, the registry's
``trains_stacked``, in fp32) train stacked; a config without one trains alone through
`build_policy`, so a caller never has to ask. ``STACKED_LEARNERS`` (at the end) registers the
stacked learner of each algorithm whose registry entry says ``trains_stacked``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from higoc import kernels
from higoc.algos.bc import BCPolicy, BCSpec, bc_checkpoint
from higoc.algos.cql import CQLNets, cql_checkpoint, make_cql_nets
from higoc.algos.goal_models import GoalModel
from higoc.algos.iql import iql_checkpoint, make_iql_nets
from higoc.algos.iris import MAX_GOAL_SEGMENTS, FutureGoalSampler, GCBCPolicy, GCBCSpec, gcbc_checkpoint
from higoc.algos.nets import Diverged, LoopCheckpoint, MetricSink, Normalizer, loop_checkpoint, train_loop
from higoc.algos.stacked import (
    StackedBC,
    StackedBCTrainer,
    StackedCQL,
    StackedCQLTrainer,
    StackedIQL,
    StackedIQLTrainer,
    stack_batches,
)
from higoc.config import ExperimentConfig
from higoc.pipeline import learners
from higoc.pipeline.inputs import LoadedPolicy, PolicyInputs
from higoc.pipeline.resume import Checkpointer, ResumeEvery, batch_resume_path
from higoc.pipeline.stages import (
    CHECKPOINT_FORMAT,
    _load_dataset,
    _no_metric,
    _save_torch_atomic,
    build_policy,
    load_goal_model,
)

Outcome = BaseException | None


def batch_key(cfg: ExperimentConfig) -> str | None:
    """ExperimentConfig.policy_batch_key: configs with one key train together here; None alone."""
    return cfg.policy_batch_key()


def check_batch(cfgs: Sequence[ExperimentConfig]) -> bool:
    """Whether ``cfgs`` train as one stacked program (True) or one by one (False: a single
    config, or configs without a batch key); ValueError where they may do neither.

    A batch is one batch key and distinct policy stages (one policy key each, so no artifact
    is written twice). Seeds may repeat: the stacked learners keep nothing by seed, every
    member's state is its own slice, built from its own config. The checks hold for any part
    of a batch that passes, so every batch the dispatcher cuts from one batch key's distinct
    policy keys passes too."""
    keys = {batch_key(c) for c in cfgs}
    if len(cfgs) > 1 and len(keys) > 1:
        raise ValueError(
            "cfgs: members of one batch must share a policy batch key (algo, dataset, policy settings, goal period)"
        )
    if len(cfgs) <= 1 or keys == {None}:
        return False
    if len({c.policy_key() for c in cfgs}) != len(cfgs):
        raise ValueError("cfgs: members of one batch must be distinct policy stages (one policy key each)")
    return True


def build_policies(
    cfgs: Sequence[ExperimentConfig],
    dataset_path: Path,
    goal_model_paths: Sequence[Path | None],
    out_paths: Sequence[Path],
    on_metrics: Sequence[MetricSink | None] | None = None,
    progress: bool = False,
    resume: ResumeEvery | None = None,
) -> list[Outcome]:
    """The policy stages of ``cfgs`` (one batch key), trained together; one outcome each. The
    batch resumes as `build_policy` does, from one checkpoint of the whole stack (beside the
    first member's artifact, for exactly these members: another batch of them starts afresh)."""
    n = len(cfgs)
    if not (len(goal_model_paths) == len(out_paths) == n) or (on_metrics is not None and len(on_metrics) != n):
        raise ValueError("cfgs, goal_model_paths, out_paths, on_metrics: one entry per member")
    sinks = [(s or _no_metric) for s in (on_metrics or [None] * n)]
    if not check_batch(cfgs):
        return [
            _alone(c, dataset_path, g, o, s, progress, resume)
            for c, g, o, s in zip(cfgs, goal_model_paths, out_paths, sinks, strict=True)
        ]
    cfg0 = cfgs[0]
    assert cfg0.policy is not None
    kernels.check_precision(cfg0.policy.compute_dtype)
    ds = _load_dataset(dataset_path)
    normalizer = Normalizer.from_data(ds.observations)
    every = resume or ResumeEvery()
    identity = "batch:" + ",".join(c.policy_key() for c in cfgs)
    rngs = [np.random.default_rng(c.seed) for c in cfgs]
    checkpointer = Checkpointer(
        batch_resume_path(Path(out_paths[0]), identity),
        identity,
        every.steps,
        every.seconds,
        rngs,
        sinks,
        [Path(p) for p in out_paths],
    )
    inputs = []
    for k, (cfg, gm_path) in enumerate(zip(cfgs, goal_model_paths, strict=True)):
        gm: GoalModel | None = None
        if cfg.policy_reads_goal_model:
            if gm_path is None:
                raise ValueError(f"goal_model_paths: algo {cfg.algo!r} with this config needs the goal model")
            gm = load_goal_model(gm_path)
        inputs.append(PolicyInputs(cfg, ds, normalizer, rngs[k], checkpointer.sink(k), progress, gm, checkpointer))
    train = STACKED_LEARNERS[cfg0.algo]
    with checkpointer.on_sigterm():
        results: list[dict[str, Any] | BaseException] = train(inputs)
    outcomes: list[Outcome] = []
    for cfg, out, res in zip(cfgs, out_paths, results, strict=True):
        if isinstance(res, BaseException):
            outcomes.append(res)
            continue
        ckpt = {
            "kind": "policy",
            "format": CHECKPOINT_FORMAT,
            "algo": cfg.algo,
            "task": cfg.task,
            "policy_key": cfg.policy_key(),
            **res,
        }
        _save_torch_atomic(ckpt, Path(out))
        outcomes.append(None)
    checkpointer.finish()
    return outcomes


def _alone(
    cfg: ExperimentConfig,
    dataset: Path,
    gm: Path | None,
    out: Path,
    sink: MetricSink,
    progress: bool,
    resume: ResumeEvery | None,
) -> Outcome:
    try:
        build_policy(cfg, dataset, gm, out, sink, progress, resume)
    except Exception as exc:  # one member's failure is its own
        return exc
    return None


# -- the stacked learners (STACKED_LEARNERS, for the registry's trains_stacked) ----------------------------


def _cql_members(inputs: Sequence[PolicyInputs], goal_conditioned: bool) -> list[CQLNets]:
    """Each member's networks from its own seed, as build_policy builds them alone."""
    members = []
    for inp in inputs:
        cfg = inp.cfg
        torch.manual_seed(cfg.seed)
        members.append(
            make_cql_nets(
                inp.obs_dim,
                inp.act_dim,
                inp.settings,
                goal_conditioned=goal_conditioned,
                goal_period=(cfg.goal_period or 1) if goal_conditioned else 1,
                normalizer=inp.normalizer,
            )
        )
    return members


def _loop(
    steps: int,
    update: Callable[[int], dict[str, torch.Tensor]],
    metrics_every: int,
    inputs: Sequence[PolicyInputs],
    diverged: dict[int, int],
    curves: Sequence[Callable[[int], None] | None],
    progress: bool,
    desc: str,
    checkpoint: LoopCheckpoint | None,
) -> None:
    """train_loop over the stacked update: member k's metrics to inputs[k].sink, its curve hook
    after each step, nothing more for a member once it has diverged; the loop's objects in the
    batch's ``checkpoint``."""
    holder: dict[str, dict[str, torch.Tensor]] = {}

    def one(step: int) -> dict[str, torch.Tensor]:
        holder["m"] = update(step)
        return {}

    def after(step: int) -> None:
        metrics = holder["m"]
        report = step % metrics_every == 0 or step == steps
        for k, inp in enumerate(inputs):
            if k in diverged:
                continue
            if report:
                for name, v in metrics.items():
                    inp.sink(name, step, float(v[k]))
            hook = curves[k]
            if hook is not None:
                hook(step)

    train_loop(steps, one, metrics_every, None, progress, desc, after, checkpoint)


def _cql_curves(
    inputs: Sequence[PolicyInputs],
    holder: dict[str, StackedCQL],
    make_agent: Callable[[PolicyInputs, CQLNets], Any],
    goal_conditioned: bool,
) -> list[Callable[[int], None] | None]:
    """Each member's learning curve: at its eval steps, its current weights copied into a
    single CQLNets (its template, with the fast kernels) and evaluated as build_policy does."""
    hooks: list[Callable[[int], None] | None] = []
    for k, inp in enumerate(inputs):
        if inp.settings.eval_every <= 0 or (goal_conditioned and inp.goal_model is None):
            hooks.append(None)
            continue
        with torch.random.fork_rng(devices=[]):
            template = _cql_members([inp], goal_conditioned)[0]
        kernels.install(template)
        curve = inp.curve(
            functools.partial(lambda k, inp, t: make_agent(inp, holder["nets"].member(k, t)), k, inp, template),
            [template],
        )
        hooks.append(curve)
    return hooks


def _lazy_holder() -> dict[str, StackedCQL]:
    return {}


def _cql_entries(nets: CQLNets) -> dict[str, Any]:
    # what a stacked policy checkpoint records as the code that computed its critic
    return {"cql": cql_checkpoint(nets), "critic_path": kernels.stacked_critic_path(nets.spec.hidden_dim)}


def _outcomes(
    inputs: Sequence[PolicyInputs], diverged: dict[int, int], entries: Callable[[int], dict[str, Any]]
) -> list[dict[str, Any] | BaseException]:
    return [Diverged(diverged[k]) if k in diverged else entries(k) for k in range(len(inputs))]


def train_cql_stacked(inputs: Sequence[PolicyInputs]) -> list[dict[str, Any] | BaseException]:
    """learners.train_cql for every member, stacked."""
    members = _cql_members(inputs, False)
    samplers = [inp.transitions() for inp in inputs]
    holder = _lazy_holder()
    curves = _cql_curves(
        inputs, holder, lambda inp, nets: learners.cql_agent(inp.cfg, LoadedPolicy("cql", cql=nets), None), False
    )
    stacked, trainer = _fit_stacked_cql_into(
        inputs,
        members,
        lambda k: learners._flat_batch(
            samplers[k].sample_transitions(inputs[k].settings.batch_size, inputs[k].rng), inputs[k].settings
        ),
        curves,
        holder,
    )
    return _outcomes(inputs, trainer.diverged, lambda k: _cql_entries(stacked.member(k, members[k])))


def _fit_stacked_cql_into(
    inputs: Sequence[PolicyInputs],
    members: list[CQLNets],
    batch_of: Callable[[int], Any],
    curves: Sequence[Callable[[int], None] | None],
    holder: dict[str, StackedCQL],
) -> tuple[StackedCQL, StackedCQLTrainer]:
    s = inputs[0].settings
    stacked = StackedCQL(members)
    kernels.install(stacked)  # the fp32 many-action critic by hand (higoc.kernels.onednn.FastStackedCritic)
    holder["nets"] = stacked
    trainer = StackedCQLTrainer(stacked, s, [inp.cfg.seed for inp in inputs])
    _fit_stacked(stacked, trainer, inputs, batch_of, curves, "stacked CQL")
    return stacked, trainer


def _fit_stacked(
    stacked: torch.nn.Module,
    trainer: StackedCQLTrainer | StackedIQLTrainer,
    inputs: Sequence[PolicyInputs],
    batch_of: Callable[[int], Any],
    curves: Sequence[Callable[[int], None] | None],
    desc: str,
) -> None:
    """The members' TrainBatches stacked into each of the trainer's updates, in train mode."""
    s = inputs[0].settings
    stacked.train()
    _loop(
        s.steps,
        lambda step: trainer.update(stack_batches([batch_of(k) for k in range(len(inputs))]), step),
        s.metrics_every,
        inputs,
        trainer.diverged,
        curves,
        inputs[0].progress,
        desc,
        loop_checkpoint(inputs[0].checkpoints, trainer),
    )
    stacked.eval()


def train_higoc_stacked(inputs: Sequence[PolicyInputs]) -> list[dict[str, Any] | BaseException]:
    """learners.train_higoc for every member, stacked: each member's goals perturbed through its
    own goal model (eta > 0), its relabelled batches from its own sampler and generator."""
    samplers = []
    for inp in inputs:
        cfg = inp.cfg
        assert cfg.goal_noise_prob is not None
        perturb = None
        if cfg.goal_noise_prob > 0:
            assert inp.goal_model is not None and cfg.perturb_scale is not None
            perturb = functools.partial(inp.goal_model.perturb, scale=cfg.perturb_scale)
        samplers.append(inp.goal_sampler(perturb))
    members = _cql_members(inputs, True)
    holder = _lazy_holder()
    curves = _cql_curves(
        inputs,
        holder,
        lambda inp, nets: learners.higoc_agent(inp.cfg, LoadedPolicy("higoc", cql=nets), inp.goal_model),
        True,
    )

    def batch_of(k: int) -> Any:
        inp, smp = inputs[k], samplers[k]
        return learners._goal_batch(smp.sample(inp.settings.batch_size, inp.rng), inp.settings, smp.beta)

    stacked, trainer = _fit_stacked_cql_into(inputs, members, batch_of, curves, holder)
    return _outcomes(inputs, trainer.diverged, lambda k: _cql_entries(stacked.member(k, members[k])))


def _fit_stacked_imitation(
    inputs: Sequence[PolicyInputs],
    policies: Sequence[BCPolicy | GCBCPolicy],
    sample: Callable[[int, np.random.Generator], tuple[np.ndarray, ...]],
    curves: Sequence[Callable[[int], None] | None],
    holder: dict[str, Any],
    desc: str,
) -> tuple[StackedBC, StackedBCTrainer]:
    """fit_bc / fit_gcbc for every member: member k's batches from sample(k, its rng), its rng
    seeded from its seed as fit_imitation seeds it."""
    s = inputs[0].settings
    stacked = StackedBC(policies)
    holder["nets"] = stacked
    trainer = StackedBCTrainer(stacked, s.actor_lr, s.compute_dtype)
    rngs = [np.random.default_rng(inp.cfg.seed) for inp in inputs]
    goal_conditioned = stacked.goal_conditioned

    def update(step: int) -> dict[str, torch.Tensor]:
        draws = [sample(k, rngs[k]) for k in range(len(inputs))]
        obs = torch.as_tensor(np.stack([d[0] for d in draws]))
        act = torch.as_tensor(np.stack([d[1] for d in draws]))
        goals = torch.as_tensor(np.stack([d[2] for d in draws])) if goal_conditioned else None
        return trainer.update(obs, act, step, goals)

    stacked.train()
    _loop(
        s.steps,
        update,
        s.metrics_every,
        inputs,
        trainer.diverged,
        curves,
        inputs[0].progress,
        desc,
        loop_checkpoint(inputs[0].checkpoints, trainer, rngs),
    )
    stacked.eval()
    return stacked, trainer


def _member_curves(
    inputs: Sequence[PolicyInputs],
    holder: dict[str, Any],
    templates: Sequence[torch.nn.Module],
    make_agent: Callable[[PolicyInputs, Any], Any],
) -> list[Callable[[int], None] | None]:
    """Each member's learning curve: at its eval steps its weights are copied from the stack in
    holder["nets"] into its template (a single learner's networks, fast kernels installed) and
    evaluated as build_policy evaluates them."""
    hooks: list[Callable[[int], None] | None] = []
    for k, inp in enumerate(inputs):
        if inp.settings.eval_every <= 0:
            hooks.append(None)
            continue
        t = templates[k]
        kernels.install(t)
        hooks.append(
            inp.curve(functools.partial(lambda k, inp, t: make_agent(inp, holder["nets"].member(k, t)), k, inp, t), [t])
        )
    return hooks


def _train_imitation_stacked(
    inputs: Sequence[PolicyInputs],
    data_of: Callable[[PolicyInputs], tuple[Callable[[int, np.random.Generator], tuple[np.ndarray, ...]], Normalizer]],
    desc: str,
) -> list[dict[str, Any] | BaseException]:
    """A BC network for every member, stacked, on the batches and normaliser ``data_of(member's
    inputs)`` gives: (sample(batch_size, rng) -> (obs, actions), normaliser)."""
    policies, templates, samplers = [], [], []
    for inp in inputs:
        sample_of, normalizer = data_of(inp)
        spec = BCSpec(inp.obs_dim, inp.act_dim, inp.settings.hidden_dim, inp.settings.hidden_layers)
        torch.manual_seed(inp.cfg.seed)
        policies.append(BCPolicy(spec, normalizer))
        with torch.random.fork_rng(devices=[]):
            templates.append(BCPolicy(spec, Normalizer(inp.obs_dim)))
        samplers.append(sample_of)

    def sample(k: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        return samplers[k](inputs[k].settings.batch_size, rng)

    holder: dict[str, Any] = {}
    curves = _member_curves(
        inputs, holder, templates, lambda inp, pol: learners.bc_agent(inp.cfg, LoadedPolicy("bc", bc=pol), None)
    )
    stacked, trainer = _fit_stacked_imitation(inputs, policies, sample, curves, holder, desc)
    return _outcomes(inputs, trainer.diverged, lambda k: {"bc": bc_checkpoint(stacked.member(k, policies[k]))})


def train_bc_stacked(inputs: Sequence[PolicyInputs]) -> list[dict[str, Any] | BaseException]:
    """learners.train_bc for every member, stacked."""
    return _train_imitation_stacked(inputs, learners.transition_data, "stacked bc")


def train_gcbc_stacked(inputs: Sequence[PolicyInputs]) -> list[dict[str, Any] | BaseException]:
    """learners.train_gcbc for every member, stacked (its hindsight-relabelled batches)."""
    return _train_imitation_stacked(inputs, learners.hindsight_data, "stacked gcbc")


def train_iris_stacked(inputs: Sequence[PolicyInputs]) -> list[dict[str, Any] | BaseException]:
    """learners.train_iris for every member, stacked: the task values by stacked flat CQL, then
    the goal-conditioned BC policies stacked (a member whose task value diverged stops there)."""
    members = _cql_members(inputs, False)
    # alone, the GCBC is built right after the CQL networks, from torch's generator as they left it
    gcbcs, templates = [], []
    for inp in inputs:
        torch.manual_seed(inp.cfg.seed)
        _cql_members([inp], False)
        spec = GCBCSpec(inp.obs_dim, inp.act_dim, inp.settings.hidden_dim, inp.settings.hidden_layers)
        gcbcs.append(GCBCPolicy(spec, inp.normalizer))
        with torch.random.fork_rng(devices=[]):
            templates.append(GCBCPolicy(spec, Normalizer(inp.obs_dim)))
    samplers = [inp.transitions() for inp in inputs]
    value_holder = _lazy_holder()
    stacked, trainer = _fit_stacked_cql_into(
        inputs,
        members,
        lambda k: learners._flat_batch(
            samplers[k].sample_transitions(inputs[k].settings.batch_size, inputs[k].rng), inputs[k].settings
        ),
        [None] * len(inputs),
        value_holder,
    )
    values = [stacked.member(k, members[k]) for k in range(len(inputs))]
    for v in values:
        kernels.install(v)
    alive = [k for k in range(len(inputs)) if k not in trainer.diverged]
    results: dict[int, dict[str, Any] | BaseException] = {k: Diverged(s) for k, s in trainer.diverged.items()}
    if alive:
        sub = [inputs[k] for k in alive]
        futures = []
        for inp in sub:
            cfg, ds = inp.cfg, inp.dataset
            assert cfg.goal_period is not None
            futures.append(
                FutureGoalSampler(
                    ds.observations,
                    ds.next_observations,
                    ds.actions,
                    ds.episode_starts,
                    max_offset=MAX_GOAL_SEGMENTS * cfg.goal_period,
                )
            )

        def sample(j: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
            obs, act, goals = futures[j].sample(sub[j].settings.batch_size, rng)
            return obs, act, goals

        holder: dict[str, Any] = {}
        sub_values = [values[k] for k in alive]
        curves = [
            c if sub[j].goal_model is not None else None
            for j, c in enumerate(
                _member_curves(
                    sub,
                    holder,
                    [templates[k] for k in alive],
                    functools.partial(_iris_curve_agent, sub, sub_values),
                )
            )
        ]
        g_stacked, g_trainer = _fit_stacked_imitation(
            sub, [gcbcs[k] for k in alive], sample, curves, holder, "stacked gcbc"
        )
        for j, k in enumerate(alive):
            if j in g_trainer.diverged:
                results[k] = Diverged(g_trainer.diverged[j])
            else:
                results[k] = {
                    "cql": cql_checkpoint(values[k]),
                    "gcbc": gcbc_checkpoint(g_stacked.member(j, gcbcs[k])),
                    "critic_path": kernels.stacked_critic_path(values[k].spec.hidden_dim),
                }
    return [results[k] for k in range(len(inputs))]


def _iris_curve_agent(
    sub: Sequence[PolicyInputs], values: Sequence[CQLNets], inp: PolicyInputs, gcbc: GCBCPolicy
) -> Any:
    # the member by identity, not by equality: members are told apart by their place alone
    j = next(i for i, x in enumerate(sub) if x is inp)
    return learners.iris_agent(inp.cfg, LoadedPolicy("iris", cql=values[j], gcbc=gcbc), inp.goal_model)


def train_iql_stacked(inputs: Sequence[PolicyInputs]) -> list[dict[str, Any] | BaseException]:
    """learners.train_iql for every member, stacked."""
    members, templates = [], []
    for inp in inputs:
        torch.manual_seed(inp.cfg.seed)
        members.append(make_iql_nets(inp.obs_dim, inp.act_dim, inp.settings, inp.normalizer))
        with torch.random.fork_rng(devices=[]):
            templates.append(make_iql_nets(inp.obs_dim, inp.act_dim, inp.settings, Normalizer(inp.obs_dim)))
    samplers = [inp.transitions() for inp in inputs]
    s = inputs[0].settings
    stacked = StackedIQL(members)
    trainer = StackedIQLTrainer(stacked, s)
    curves = _member_curves(
        inputs,
        {"nets": stacked},
        templates,
        lambda inp, nets: learners.iql_agent(inp.cfg, LoadedPolicy("iql", iql=nets), None),
    )

    def batch_of(k: int) -> Any:
        inp = inputs[k]
        return learners._flat_batch(samplers[k].sample_transitions(inp.settings.batch_size, inp.rng), inp.settings)

    _fit_stacked(stacked, trainer, inputs, batch_of, curves, "stacked IQL")
    return _outcomes(inputs, trainer.diverged, lambda k: {"iql": iql_checkpoint(stacked.member(k, members[k]))})


# -- the table build_policies reads ----------------------------------------------------------

StackedTrainFn = Callable[[Sequence[PolicyInputs]], list[dict[str, Any] | BaseException]]

# one per algorithm whose higoc.registry entry says trains_stacked (tests/test_registry.py)
STACKED_LEARNERS: dict[str, StackedTrainFn] = {
    "higoc": train_higoc_stacked,
    "cql": train_cql_stacked,
    "iris": train_iris_stacked,
    "bc": train_bc_stacked,
    "gcbc": train_gcbc_stacked,
    "iql": train_iql_stacked,
}
