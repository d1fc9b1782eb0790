"""The four stages a run goes through (dataset -> goal model -> policy -> evaluation), as the
workers call them one Ray task each, and `run_local` chaining them for `higoc run`.

Every artifact is written atomically (temp name + os.replace); checkpoints are plain state
dicts that load with torch.load(weights_only=True). The stages are the same for every
algorithm: what differs (its knobs, its goal model, how it trains, which agent evaluates it)
is its entry in higoc.registry (torch-free facts) and in higoc.pipeline.learners.LEARNERS (its
training and agent functions). What a stage
is (its kinds, file extensions, the evaluation artifact's shape and check) is higoc.artifacts'.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from higoc import kernels
from higoc.algos.bc import bc_from_checkpoint
from higoc.algos.bcq import bcq_from_checkpoint
from higoc.algos.cql import CQLNets, cql_from_checkpoint
from higoc.algos.goal_models import (
    GoalModel,
    fit_goal_model,
    goal_model_checkpoint,
    goal_model_from_checkpoint,
    make_goal_model,
)
from higoc.algos.iql import iql_from_checkpoint
from higoc.algos.iris import gcbc_from_checkpoint
from higoc.algos.nets import Diverged, MetricSink, Normalizer
from higoc.artifacts import (
    NAMED_INPUTS,
    ArtifactError,
    check_kind,
    local_artifact_path,
    read_evaluation,
    write_evaluation,
)
from higoc.atomic import write_atomic
from higoc.config import ExperimentConfig
from higoc.kernels import critic_path
from higoc.pipeline.inputs import LoadedPolicy, PolicyInputs, transition_sampler
from higoc.pipeline.learners import LEARNERS
from higoc.pipeline.resume import Checkpointer, ResumeEvery, resume_path
from higoc.planning.agents import HierarchicalAgent

if TYPE_CHECKING:
    from higoc.data.datasets import Dataset
    from higoc.envs.evaluation import Agent, EpisodeObserver, EvalResult

__all__ = [
    "ArtifactError",
    "Diverged",
    "LoadedPolicy",
    "PolicyInputs",
    "MetricSink",
    "build_dataset",
    "build_goal_model",
    "build_policy",
    "run_evaluation",
    "evaluation_episodes",
    "run_local",
    "check_artifact",
    "load_agent",
    "critic_path",
]

CHECKPOINT_FORMAT = 1


def _no_metric(name: str, step: int, value: float) -> None:
    pass


def _seed_all(seed: int) -> None:
    # parameter initialisation draws from torch's default generator; sampling has its own
    torch.manual_seed(seed)


def _save_torch_atomic(obj: dict[str, Any], path: Path) -> None:
    write_atomic(path, lambda fh: torch.save(obj, fh))


def _load_torch(path: Path, kind: str) -> dict[str, Any]:
    try:
        ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise ArtifactError(f"{kind} artifact {path}: missing") from exc
    except Exception as exc:  # truncated or not a torch file
        raise ArtifactError(f"{kind} artifact {path}: unreadable ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        raise ArtifactError(f"{kind} artifact {path}: not a {kind} checkpoint")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ArtifactError(f"{kind} artifact {path}: format {ckpt.get('format')}, expected {CHECKPOINT_FORMAT}")
    return ckpt


def _load_dataset(path: Path) -> Dataset:
    from higoc.data.datasets import load_dataset

    return load_dataset(path)


# -- stage 1: dataset ------------------------------------------------------------------------


def build_dataset(
    cfg: ExperimentConfig,
    out_path: Path,
    progress: bool = False,
    behaviour_dir: Path | None = None,
    on_metric: MetricSink | None = None,
) -> dict[str, Any]:
    """Collect cfg.data.episodes of the cfg.quality behaviour policy; returns DatasetMeta as a dict.

    data.behaviour "sac": recorded from the task's SAC run, read from (or trained into, resumably)
    ``behaviour_dir`` (default: the ``behaviour`` folder beside out_path's; higoc.pipeline.behaviour);
    a run trained here reports ``sac/env_steps`` (and its checkpoints' returns) to ``on_metric``.
    data.behaviour "minari": data.minari_dataset read from the local Minari root, its files
    checked against data.minari_hash (higoc.data.minari_io); nothing is written when they differ.
    An antmaze task's data: its goal-reaching ant's run (data.sac, on ant-goal) found or trained
    the same way, commanded through the maze by waypoints (higoc.envs.antmaze_data).
    """
    from higoc.data.datasets import collect_dataset, save_dataset

    assert cfg.data is not None
    if cfg.data.behaviour == "sac":
        from higoc.pipeline.behaviour import build_sac_dataset

        ds = build_sac_dataset(cfg, Path(out_path), behaviour_dir, progress, on_metric)
    elif cfg.data.behaviour == "minari":
        from higoc.data.minari_io import minari_dataset

        ds = minari_dataset(cfg.task, cfg.quality, cfg.data)
    elif cfg.task_kind == "antmaze":  # the goal-reaching ant of data.sac on the maze's waypoints
        from higoc.pipeline.behaviour import build_antmaze_dataset

        ds = build_antmaze_dataset(cfg, Path(out_path), behaviour_dir, progress, on_metric)
    else:  # scripted, and the mazes' undirected diverse and play (config checks the task kind)
        ds = collect_dataset(
            cfg.task,
            cfg.quality,
            cfg.data.episodes,
            cfg.data.seed,
            cfg.data.reference_episodes,
            progress=progress,
            behaviour=cfg.data.behaviour,
        )
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    save_dataset(ds, Path(out_path))
    return dict(ds.meta.to_dict())


# -- stage 2: goal model ---------------------------------------------------------------------


def build_goal_model(
    cfg: ExperimentConfig,
    dataset_path: Path,
    out_path: Path,
    on_metric: MetricSink | None = None,
    progress: bool = False,
) -> None:
    """Alg. 1 first loop: the CVAE (or VAE) on (s_t, s_{t+N}) pairs of the dataset."""
    if not cfg.algorithm.has_goal_model or cfg.goal_period is None:
        raise ValueError(f"algo: {cfg.algo!r} has no goal model")
    assert cfg.goal_model is not None
    assert cfg.goal_model_train is not None and cfg.policy is not None
    _seed_all(cfg.seed)
    ds = _load_dataset(dataset_path)
    sampler = transition_sampler(cfg, ds)  # its (s_t, s_{t+N}) pairs
    model = make_goal_model(
        ds.observations.shape[1], cfg.goal_model, cfg.goal_model_train, Normalizer.from_data(ds.observations)
    )
    kernels.install(model)
    fit_goal_model(
        model,
        sampler.sample_goal_pairs,
        cfg.goal_model_train,
        seed=cfg.seed,
        on_metric=on_metric or _no_metric,
        metrics_every=cfg.policy.metrics_every,
        progress=progress,
    )
    _save_torch_atomic(goal_model_checkpoint(model) | {"format": CHECKPOINT_FORMAT}, Path(out_path))


def load_goal_model(path: Path) -> GoalModel:
    model = goal_model_from_checkpoint(_load_torch(path, "goal_model"))
    kernels.install(model)
    return model


# -- stage 3: policy -------------------------------------------------------------------------


def build_policy(
    cfg: ExperimentConfig,
    dataset_path: Path,
    goal_model_path: Path | None,
    out_path: Path,
    on_metric: MetricSink | None = None,
    progress: bool = False,
    resume: ResumeEvery | None = None,
) -> None:
    """The policy of cfg.algo, trained by its learner (higoc.pipeline.learners.LEARNERS).

    ``goal_model_path`` is read where cfg.policy_reads_goal_model: the goal perturbation
    (higoc, eta > 0) and the learning curve's planner (policy.eval_every > 0). The stage
    resumes: its training state is checkpointed beside ``out_path`` as ``resume`` says (default:
    every RESUME_EVERY_S seconds, and on SIGTERM), a stage started again continues from its
    checkpoint to the artifact an uninterrupted run writes, and the checkpoint is removed once
    the artifact is written (higoc.pipeline.resume).
    """
    assert cfg.policy is not None
    kernels.check_precision(cfg.policy.compute_dtype)
    _seed_all(cfg.seed)
    ds = _load_dataset(dataset_path)
    normalizer = Normalizer.from_data(ds.observations)
    rng = np.random.default_rng(cfg.seed)
    every = resume or ResumeEvery()
    checkpointer = Checkpointer(
        resume_path(Path(out_path)),
        cfg.policy_key(),
        every.steps,
        every.seconds,
        [rng],
        [on_metric or _no_metric],
        [Path(out_path)],
    )
    ckpt: dict[str, Any] = {
        "kind": "policy",
        "format": CHECKPOINT_FORMAT,
        "algo": cfg.algo,
        "task": cfg.task,
        "policy_key": cfg.policy_key(),
    }
    gm: GoalModel | None = None
    if cfg.policy_reads_goal_model:
        if goal_model_path is None:
            raise ValueError(f"goal_model_path: algo {cfg.algo!r} with this config needs the goal model")
        gm = load_goal_model(goal_model_path)
    inputs = PolicyInputs(cfg, ds, normalizer, rng, checkpointer.sink(0), progress, gm, checkpointer)
    with checkpointer.on_sigterm():
        ckpt.update(LEARNERS[cfg.algo].train(inputs))
    _save_torch_atomic(ckpt, Path(out_path))
    checkpointer.finish()


def load_policy(path: Path) -> LoadedPolicy:
    ckpt = _load_torch(path, "policy")
    policy = LoadedPolicy(
        algo=str(ckpt["algo"]),
        cql=cql_from_checkpoint(ckpt["cql"]) if "cql" in ckpt else None,
        gcbc=gcbc_from_checkpoint(ckpt["gcbc"]) if "gcbc" in ckpt else None,
        bc=bc_from_checkpoint(ckpt["bc"]) if "bc" in ckpt else None,
        iql=iql_from_checkpoint(ckpt["iql"]) if "iql" in ckpt else None,
        bcq=bcq_from_checkpoint(ckpt["bcq"]) if "bcq" in ckpt else None,
    )
    kernels.install(*(m for m in (policy.cql, policy.gcbc, policy.bc, policy.iql, policy.bcq) if m is not None))
    return policy


# -- stage 4: evaluation ---------------------------------------------------------------------


def load_task_critic(cfg: ExperimentConfig, path: Path | None) -> CQLNets:
    """The flat CQL networks of the policy artifact at ``path``: the task critic V_task of
    cfg's terminal value (ExperimentConfig.task_critic_config), checked by its policy key."""
    if path is None:
        raise ValueError(
            "task_critic_path: planner.terminal_value > 0 reads the task critic, the policy artifact "
            "of ExperimentConfig.task_critic_config() (algo cql)"
        )
    ckpt = _load_torch(path, "policy")
    if ckpt.get("policy_key") != cfg.task_critic_key() or ckpt.get("algo") != "cql":
        raise ArtifactError(
            f"task critic artifact {path}: policy key {ckpt.get('policy_key')!r} (algo {ckpt.get('algo')!r}) "
            f"is not the task critic's {cfg.task_critic_key()!r} (algo 'cql')"
        )
    nets = cql_from_checkpoint(ckpt["cql"])
    kernels.install(nets)
    return nets


def load_agent(
    cfg: ExperimentConfig, goal_model_path: Path | None, policy_path: Path, task_critic_path: Path | None = None
) -> Agent:
    """The evaluation agent of cfg.algo from its artifacts (deterministic actions); where
    cfg.reads_task_critic, with the task critic from ``task_critic_path`` (`load_task_critic`)."""
    pol = load_policy(policy_path)
    if pol.algo != cfg.algo:
        raise ArtifactError(f"policy artifact {policy_path}: trained for algo {pol.algo!r}, config says {cfg.algo!r}")
    if cfg.reads_task_critic:
        pol = dataclasses.replace(pol, task_critic=load_task_critic(cfg, task_critic_path))
    gm: GoalModel | None = None
    if cfg.algorithm.has_goal_model:
        if goal_model_path is None:
            raise ValueError(f"goal_model_path: algo {pol.algo!r} needs its goal model at evaluation")
        gm = load_goal_model(goal_model_path)
    try:
        agent: Agent = LEARNERS[cfg.algo].agent(cfg, pol, gm)
    except ArtifactError as exc:
        raise ArtifactError(f"policy artifact {policy_path}: {exc}") from exc
    return agent


def evaluation_episodes(
    cfg: ExperimentConfig,
    dataset_path: Path,
    goal_model_path: Path | None,
    policy_path: Path,
    episodes: int | None = None,
    observer: EpisodeObserver | None = None,
    progress: bool = False,
    task_critic_path: Path | None = None,
) -> tuple[EvalResult, Agent]:
    """The evaluation stage's episodes: the first ``episodes`` (default: all
    cfg.evaluation.episodes) of the protocol, with the agent, seeds and generators the stage
    uses, so episode i here is episode i of the stored result (higoc.viz re-runs one with an
    ``observer``). Returns the result and the agent that ran them."""
    from higoc.envs.evaluation import evaluate

    assert cfg.evaluation is not None and cfg.policy is not None
    kernels.check_precision(cfg.policy.compute_dtype)
    ds = _load_dataset(dataset_path)
    agent = load_agent(cfg, goal_model_path, policy_path, task_critic_path)
    torch.manual_seed(cfg.seed)
    res = evaluate(
        agent,
        cfg.task,
        cfg.evaluation.episodes if episodes is None else episodes,
        cfg.seed,
        ds.meta.random_return,
        ds.meta.expert_return,
        progress=progress,
        observer=observer,
    )
    return res, agent


def run_evaluation(
    cfg: ExperimentConfig,
    dataset_path: Path,
    goal_model_path: Path | None,
    policy_path: Path,
    on_metric: MetricSink | None = None,
    progress: bool = False,
    task_critic_path: Path | None = None,
) -> dict[str, Any]:
    """Paper 5.A.4 protocol against the dataset's reference returns; EvalResult.to_dict() plus
    ``precision`` and ``references`` (DatasetMeta.references: the NS's random and expert returns).
    ``task_critic_path``: the task critic's policy artifact, where cfg.reads_task_critic."""
    assert cfg.policy is not None
    sink = on_metric or _no_metric
    res, agent = evaluation_episodes(
        cfg, dataset_path, goal_model_path, policy_path, progress=progress, task_critic_path=task_critic_path
    )
    metrics = dict(res.metrics())
    if isinstance(agent, HierarchicalAgent):
        metrics.update(agent.planner_metrics())
    for name, value in metrics.items():
        sink(name, res.episodes, float(value))
    # what computed it: the config's precision, and the CPU kind that ran this evaluation; what
    # its normalized score is relative to (the dataset's reference returns; tables name them)
    return {
        **res.to_dict(),
        "precision": {"compute_dtype": cfg.policy.compute_dtype, "cpu": kernels.cpu_kind()},
        "references": _load_dataset(dataset_path).meta.references(),
    }


# -- checks and the local chain --------------------------------------------------------------


def check_artifact(kind: str, path: Path) -> None:
    """Raise ArtifactError if the artifact at ``path`` cannot be used."""
    path = Path(path)
    check_kind(kind)
    if not path.is_file():
        raise ArtifactError(f"{kind} artifact {path}: missing")
    if kind == "dataset":
        try:
            _load_dataset(path)
        except Exception as exc:
            raise ArtifactError(f"dataset artifact {path}: {exc}") from exc
    elif kind == "goal_model":
        try:
            goal_model_from_checkpoint(_load_torch(path, kind))
        except ArtifactError:
            raise
        except Exception as exc:
            raise ArtifactError(f"goal_model artifact {path}: {exc}") from exc
    elif kind == "policy":
        try:
            load_policy(path)
        except ArtifactError:
            raise
        except Exception as exc:
            raise ArtifactError(f"policy artifact {path}: {exc}") from exc
    else:
        read_evaluation(path)


def _usable(kind: str, path: Path) -> bool:
    try:
        check_artifact(kind, path)
    except ArtifactError:
        return False
    return True


def run_local(cfg: ExperimentConfig, workdir: Path, progress: bool = True) -> dict[str, Any]:
    """All stages into ``workdir`` (files named by stage key), skipping those already built; a
    policy stage that was stopped resumes from its checkpoint there. A task critic
    (planner.terminal_value > 0) is the policy artifact of ExperimentConfig.task_critic_config(),
    named by that config's policy key, so a `higoc run` of that flat CQL config in the same
    workdir shares it.

    Metrics go to workdir/metrics.jsonl. Returns the evaluation result plus the stage keys,
    which stages were built and each stage's wall time.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    keys = cfg.stage_keys()
    paths = {k: (local_artifact_path(workdir, k, v) if v else None) for k, v in keys.items()}
    metrics_file = workdir / "metrics.jsonl"
    built: list[str] = []
    times: dict[str, float] = {}

    def sink_for(stage: str) -> MetricSink:
        def sink(name: str, step: int, value: float) -> None:
            with metrics_file.open("a", encoding="utf-8") as f:
                f.write(json.dumps({"stage": stage, "name": name, "step": step, "value": value}) + "\n")

        return sink

    def stage(name: str, build: Callable[[Path], None]) -> None:
        path = paths[name]
        assert path is not None
        if _usable(NAMED_INPUTS.get(name, name), path):
            return
        t0 = time.perf_counter()
        build(path)
        times[name] = round(time.perf_counter() - t0, 3)
        built.append(name)

    stage(
        "dataset",
        lambda p: (
            build_dataset(cfg, p, progress, workdir / "behaviour", sink_for("dataset")),
            None,
        )[1],
    )
    ds_path = paths["dataset"]
    assert ds_path is not None
    gm_path = paths["goal_model"]
    if gm_path is not None:
        stage("goal_model", lambda p: build_goal_model(cfg, ds_path, p, sink_for("goal_model"), progress))
    pol_path = paths["policy"]
    assert pol_path is not None
    if resume_path(pol_path).is_file() and metrics_file.is_file():
        # the resumed stage replays its curve up to its checkpoint: drop what the stopped one wrote
        kept = [
            line
            for line in metrics_file.read_text(encoding="utf-8").splitlines()
            if json.loads(line)["stage"] != "policy"
        ]
        write_atomic(metrics_file, lambda fh: fh.write("".join(line + "\n" for line in kept).encode("utf-8")))
    inputs = cfg.stage_inputs()
    policy_gm = gm_path if "goal_model" in inputs["policy"] else None
    stage("policy", lambda p: build_policy(cfg, ds_path, policy_gm, p, sink_for("policy"), progress))
    critic_path: Path | None = None
    if "task_critic" in inputs:
        # another config's policy stage (flat CQL on this dataset), under that stage's own name
        # and key: a `higoc run` of that config in this workdir built it, or this one builds it
        kind, key, critic_cfg = cfg.stage_artifacts()["task_critic"]
        critic_path = local_artifact_path(workdir, kind, key)
        paths["task_critic"] = critic_path
        stage("task_critic", lambda p: build_policy(critic_cfg, ds_path, None, p, sink_for("task_critic"), progress))

    def evaluate_into(p: Path) -> None:
        result = run_evaluation(
            cfg, ds_path, gm_path, pol_path, sink_for("evaluation"), progress, task_critic_path=critic_path
        )
        write_evaluation(p, result, cfg.to_dict())

    eval_path = paths["evaluation"]
    assert eval_path is not None
    stage("evaluation", evaluate_into)
    result = read_evaluation(eval_path)
    stage_keys: dict[str, str | None] = dict(keys)
    if critic_path is not None:
        stage_keys["task_critic"] = cfg.task_critic_key()
    return {**result, "stage_keys": stage_keys, "built": built, "stage_times_s": times, "workdir": str(workdir)}
