"""The four stages a run goes through (dataset -> goal model -> policy -> evaluation), as the
workers call them one Ray task each, and `run_local` chaining them for `higoc run`.

Every artifact is written atomically (temp name + os.replace); checkpoints are plain state
dicts that load with torch.load(weights_only=True). One training path and one evaluation path
for every algo: higoc (goal model + goal-conditioned CQL + CEM), cql (flat), iris.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from higoc.agents import FlatAgent, HierarchicalAgent, IrisAgent, goal_value_fn
from higoc.atomic import write_atomic, write_json_atomic
from higoc.config import ExperimentConfig
from higoc.cql import CQLNets, CQLTrainer, TrainBatch, cql_checkpoint, cql_from_checkpoint, make_cql_nets
from higoc.goal_models import (
    GoalModel,
    fit_goal_model,
    goal_model_checkpoint,
    goal_model_from_checkpoint,
    make_goal_model,
)
from higoc.iris import MAX_GOAL_SEGMENTS, FutureGoalSampler, GCBCPolicy, GCBCSpec, fit_gcbc, gcbc_checkpoint, gcbc_from_checkpoint
from higoc.nets import Diverged, EnsembleCritic, MetricSink, Normalizer
from higoc.planner import SubgoalPlanner

if TYPE_CHECKING:
    from higoc.data import Dataset
    from higoc.evaluation import Agent
    from higoc.sampler import GoalBatch, GoalSampler, TransitionBatch

__all__ = [
    "ArtifactError", "Diverged", "MetricSink", "build_dataset", "build_goal_model", "build_policy",
    "run_evaluation", "run_local", "check_artifact", "load_agent",
]

PerturbFn = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]
CHECKPOINT_FORMAT = 1
ARTIFACT_KINDS = ("dataset", "goal_model", "policy", "evaluation")
EXTENSIONS = {"dataset": ".npz", "goal_model": ".pt", "policy": ".pt", "evaluation": ".json"}


class ArtifactError(ValueError):
    """An artifact file is missing, truncated, of another format version, or of another kind."""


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
    from higoc.data import load_dataset

    return load_dataset(path)


def _sampler(cfg: ExperimentConfig, dataset: Dataset, perturb: PerturbFn | None = None) -> GoalSampler:
    from higoc.sampler import GoalSampler
    from higoc.tasks import task_info

    info = task_info(cfg.task)
    return GoalSampler(dataset, info.distance_weights, goal_period=cfg.goal_period or 1, beta=cfg.beta or 0.0,
                       goal_noise_prob=(cfg.goal_noise_prob or 0.0) if perturb is not None else 0.0,
                       perturb=perturb)


# -- stage 1: dataset ------------------------------------------------------------------------

def build_dataset(cfg: ExperimentConfig, out_path: Path, progress: bool = False) -> dict[str, Any]:
    """Collect cfg.data.episodes of the cfg.quality behaviour policy; returns DatasetMeta as a dict."""
    from higoc.data import collect_dataset, save_dataset

    assert cfg.data is not None
    ds = collect_dataset(cfg.task, cfg.quality, cfg.data.episodes, cfg.data.seed, cfg.data.reference_episodes,
                         progress=progress)
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    save_dataset(ds, Path(out_path))
    return dict(ds.meta.to_dict())


# -- stage 2: goal model ---------------------------------------------------------------------

def build_goal_model(cfg: ExperimentConfig, dataset_path: Path, out_path: Path, on_metric: MetricSink | None = None,
                     progress: bool = False) -> None:
    """Alg. 1 first loop: the CVAE (or VAE) on (s_t, s_{t+N}) pairs of the dataset."""
    if cfg.goal_model is None or cfg.goal_period is None:
        raise ValueError(f"algo: {cfg.algo!r} has no goal model")
    assert cfg.goal_model_train is not None and cfg.policy is not None
    _seed_all(cfg.seed)
    ds = _load_dataset(dataset_path)
    sampler = _sampler(cfg, ds)
    model = make_goal_model(ds.observations.shape[1], cfg.goal_model, cfg.goal_model_train,
                            Normalizer.from_data(ds.observations))
    fit_goal_model(model, sampler.sample_goal_pairs, cfg.goal_model_train, seed=cfg.seed,
                   on_metric=on_metric or _no_metric, metrics_every=cfg.policy.metrics_every, progress=progress)
    _save_torch_atomic(goal_model_checkpoint(model) | {"format": CHECKPOINT_FORMAT}, Path(out_path))


def load_goal_model(path: Path) -> GoalModel:
    return goal_model_from_checkpoint(_load_torch(path, "goal_model"))


# -- stage 3: policy -------------------------------------------------------------------------

def _goal_batch(b: GoalBatch) -> TrainBatch:
    return TrainBatch.from_numpy(b.observations, b.actions, b.next_observations, b.rewards, b.dones,
                                 b.goals, b.steps_left)


def _flat_batch(b: TransitionBatch) -> TrainBatch:
    return TrainBatch.from_numpy(b.observations, b.actions, b.next_observations, b.rewards, b.dones)


def critic_path(compute_dtype: str, critic: EnsembleCritic, act_dim: int) -> str:
    """Which code computes the CQL critic over its sampled actions in training, recorded in the
    policy checkpoint: bf16 results from the AMX kernel and from oneDNN agree in distribution,
    not bit for bit, and a sweep on mixed machines may hold both."""
    dtype = torch.bfloat16 if compute_dtype == "bfloat16" else torch.float32
    return f"{compute_dtype}, {'higoc/amx.c' if critic.runs_amx(dtype, act_dim) else 'pytorch'}"


def build_policy(cfg: ExperimentConfig, dataset_path: Path, goal_model_path: Path | None, out_path: Path,
                 on_metric: MetricSink | None = None, progress: bool = False) -> None:
    """Alg. 1 second loop (higoc), flat CQL (cql), or flat CQL on r_env + GCBC (iris)."""
    assert cfg.policy is not None
    settings = cfg.policy
    sink = on_metric or _no_metric
    _seed_all(cfg.seed)
    ds = _load_dataset(dataset_path)
    obs_dim, act_dim = ds.observations.shape[1], ds.actions.shape[1]
    normalizer = Normalizer.from_data(ds.observations)
    rng = np.random.default_rng(cfg.seed)
    ckpt: dict[str, Any] = {"kind": "policy", "format": CHECKPOINT_FORMAT, "algo": cfg.algo,
                            "task": cfg.task, "policy_key": cfg.policy_key()}
    if cfg.algo == "higoc":
        assert cfg.goal_period is not None
        perturb = None
        if (cfg.goal_noise_prob or 0) > 0:
            if goal_model_path is None:
                raise ValueError("goal_model_path: higoc with goal_noise_prob > 0 needs the goal model")
            perturb = load_goal_model(goal_model_path).perturb
        sampler = _sampler(cfg, ds, perturb)
        nets = make_cql_nets(obs_dim, act_dim, settings, goal_conditioned=True, goal_period=cfg.goal_period,
                             normalizer=normalizer)
        CQLTrainer(nets, settings, seed=cfg.seed).fit(
            lambda _s: _goal_batch(sampler.sample(settings.batch_size, rng)), settings.steps, sink, progress,
            desc="goal-conditioned CQL")
        ckpt["cql"] = cql_checkpoint(nets)
    elif cfg.algo in ("cql", "iris"):
        sampler = _sampler(cfg, ds)
        nets = make_cql_nets(obs_dim, act_dim, settings, goal_conditioned=False, goal_period=1,
                             normalizer=normalizer)
        CQLTrainer(nets, settings, seed=cfg.seed).fit(
            lambda _s: _flat_batch(sampler.sample_transitions(settings.batch_size, rng)), settings.steps, sink,
            progress, desc="CQL" if cfg.algo == "cql" else "IRIS task value (CQL)")
        ckpt["cql"] = cql_checkpoint(nets)
        if cfg.algo == "iris":
            assert cfg.goal_period is not None
            future = FutureGoalSampler(ds.observations, ds.next_observations, ds.actions, ds.episode_starts,
                                       max_offset=MAX_GOAL_SEGMENTS * cfg.goal_period)
            gcbc = GCBCPolicy(GCBCSpec(obs_dim, act_dim, settings.hidden_dim, settings.hidden_layers), normalizer)
            fit_gcbc(gcbc, future.sample, settings.steps, settings.batch_size, settings.actor_lr, seed=cfg.seed,
                     on_metric=sink, metrics_every=settings.metrics_every, progress=progress)
            ckpt["gcbc"] = gcbc_checkpoint(gcbc)
    else:
        raise ValueError(f"algo: unknown {cfg.algo!r}")
    ckpt["critic_path"] = critic_path(settings.compute_dtype, nets.critic, act_dim)
    _save_torch_atomic(ckpt, Path(out_path))


def load_policy(path: Path) -> tuple[str, CQLNets, GCBCPolicy | None]:
    ckpt = _load_torch(path, "policy")
    gcbc = gcbc_from_checkpoint(ckpt["gcbc"]) if "gcbc" in ckpt else None
    return str(ckpt["algo"]), cql_from_checkpoint(ckpt["cql"]), gcbc


# -- stage 4: evaluation ---------------------------------------------------------------------

def load_agent(cfg: ExperimentConfig, goal_model_path: Path | None, policy_path: Path) -> Agent:
    """The evaluation agent of cfg.algo from its artifacts (deterministic actions)."""
    algo, nets, gcbc = load_policy(policy_path)
    if algo != cfg.algo:
        raise ArtifactError(f"policy artifact {policy_path}: trained for algo {algo!r}, config says {cfg.algo!r}")
    if algo == "cql":
        return FlatAgent(nets)
    if goal_model_path is None:
        raise ValueError(f"goal_model_path: algo {algo!r} needs its goal model at evaluation")
    assert cfg.planner is not None and cfg.goal_period is not None and cfg.horizon is not None
    gm = load_goal_model(goal_model_path)
    if algo == "iris":
        assert gcbc is not None
        return IrisAgent(gm, nets, gcbc, cfg.horizon, cfg.goal_period, cfg.planner.population, seed=cfg.seed)
    p = cfg.planner
    planner = SubgoalPlanner(gm, goal_value_fn(nets, gm, cfg.goal_period), cfg.horizon, p.population, p.elites,
                             p.iterations, p.init_std, cfg.prior_weight or 0.0, seed=cfg.seed,
                             compute_dtype=cfg.policy.compute_dtype if cfg.policy is not None else "float32")
    return HierarchicalAgent(nets, gm, planner, cfg.goal_period)


def run_evaluation(cfg: ExperimentConfig, dataset_path: Path, goal_model_path: Path | None, policy_path: Path,
                   on_metric: MetricSink | None = None, progress: bool = False) -> dict[str, Any]:
    """Paper 5.A.4 protocol against the dataset's reference returns; EvalResult.to_dict()."""
    from higoc.evaluation import evaluate

    assert cfg.evaluation is not None
    sink = on_metric or _no_metric
    ds = _load_dataset(dataset_path)
    agent = load_agent(cfg, goal_model_path, policy_path)
    torch.manual_seed(cfg.seed)
    res = evaluate(agent, cfg.task, cfg.evaluation.episodes, cfg.seed, ds.meta.random_return,
                   ds.meta.expert_return, progress=progress)
    metrics = dict(res.metrics())
    if isinstance(agent, HierarchicalAgent):
        metrics.update(agent.planner_metrics())
    for name, value in metrics.items():
        sink(name, res.episodes, float(value))
    return res.to_dict()


# -- checks and the local chain --------------------------------------------------------------

def check_artifact(kind: str, path: Path) -> None:
    """Raise ArtifactError if the artifact at ``path`` cannot be used."""
    path = Path(path)
    if kind not in ARTIFACT_KINDS:
        raise ValueError(f"kind: unknown artifact kind {kind!r}; known: {', '.join(ARTIFACT_KINDS)}")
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
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"evaluation artifact {path}: unreadable ({exc})") from exc
        if not isinstance(data, dict) or not isinstance(data.get("result"), dict):
            raise ArtifactError(f"evaluation artifact {path}: no 'result' object")
        missing = [f for f in ("normalized_score", "mean_return", "collision_rate", "success_rate", "episodes")
                   if f not in data["result"]]
        if missing:
            raise ArtifactError(f"evaluation artifact {path}: result lacks {', '.join(missing)}")


def _usable(kind: str, path: Path) -> bool:
    try:
        check_artifact(kind, path)
    except ArtifactError:
        return False
    return True


def run_local(cfg: ExperimentConfig, workdir: Path, progress: bool = True) -> dict[str, Any]:
    """All stages into ``workdir`` (files named by stage key), skipping those already built.

    Metrics go to workdir/metrics.jsonl. Returns the evaluation result plus the stage keys,
    which stages were built and each stage's wall time.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    keys = cfg.stage_keys()
    paths = {k: (workdir / f"{k}-{v}{EXTENSIONS[k]}" if v else None) for k, v in keys.items()}
    metrics_file = workdir / "metrics.jsonl"
    built: list[str] = []
    times: dict[str, float] = {}

    def sink_for(stage: str) -> MetricSink:
        def sink(name: str, step: int, value: float) -> None:
            with metrics_file.open("a", encoding="utf-8") as f:
                f.write(json.dumps({"stage": stage, "name": name, "step": step, "value": value}) + "\n")
        return sink

    def stage(kind: str, build: Callable[[Path], None]) -> None:
        path = paths[kind]
        assert path is not None
        if _usable(kind, path):
            return
        t0 = time.perf_counter()
        build(path)
        times[kind] = round(time.perf_counter() - t0, 3)
        built.append(kind)

    stage("dataset", lambda p: (build_dataset(cfg, p, progress=progress), None)[1])
    ds_path = paths["dataset"]
    assert ds_path is not None
    gm_path = paths["goal_model"]
    if gm_path is not None:
        stage("goal_model", lambda p: build_goal_model(cfg, ds_path, p, sink_for("goal_model"), progress))
    pol_path = paths["policy"]
    assert pol_path is not None
    policy_gm = gm_path if (cfg.algo == "higoc" and (cfg.goal_noise_prob or 0) > 0) else None
    stage("policy", lambda p: build_policy(cfg, ds_path, policy_gm, p, sink_for("policy"), progress))

    def evaluate_into(p: Path) -> None:
        result = run_evaluation(cfg, ds_path, gm_path, pol_path, sink_for("evaluation"), progress)
        write_json_atomic(p, {"result": result, "config": cfg.to_dict()})

    eval_path = paths["evaluation"]
    assert eval_path is not None
    stage("evaluation", evaluate_into)
    result = json.loads(eval_path.read_text(encoding="utf-8"))["result"]
    return {**result, "stage_keys": keys, "built": built, "stage_times_s": times, "workdir": str(workdir)}
