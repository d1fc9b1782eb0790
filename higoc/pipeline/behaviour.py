"""The SAC run behind data.behaviour "sac": a cached artifact of its own, shared by the expert,
medium and medium-replay datasets of one task, SAC settings and data seed; and, the same way,
the goal-reaching ant's run behind every antmaze dataset (trained on higoc.config.ANT_GOAL_TASK,
shared by every maze, behaviour and data seed of one ant: ExperimentConfig.behaviour_run).

It is no stage of the store: the dataset stage finds it by its key
(``ExperimentConfig.behaviour_key``) at ``<behaviour_dir>/<key>.pt`` and trains it when the file
is missing or unusable. ``behaviour_dir`` defaults to the ``behaviour`` folder beside the
dataset's own folder: the stage cache keeps artifacts at ``<artifacts>/<kind>/<key><ext>``, so
runs land at ``<artifacts>/behaviour/<key>.pt``; ``run_local`` passes ``<workdir>/behaviour``.
The dataset key hashes the run's key, so a dataset is never reused for another run. Two
dataset builds that need the same run at once train it once: the second waits on a lock file
beside it, then reads what the first wrote (written atomically, higoc.atomic).

A run resumes: it keeps a resumable checkpoint beside its artifact (``resume_path``:
``<key>.pt.resume.pt``, the name a study bundle carries along with unfinished stages' checkpoints)
every ``resume_every`` env steps and on SIGTERM, and a build that finds one of the same key
continues from it to the run an uninterrupted build writes (higoc.algos.sac.train_sac). The
checkpoint is removed once the run's artifact is written. While it trains, the run's progress
(env steps done of total, the rate, the time left) is in ``progress_path`` of its artifact,
rewritten every PROGRESS_EVERY_S, where the service looks for it (service.progress).

A run or its checkpoint travels between machines packed (``pack_behaviour``; higoc.algos.sac,
"packed runs"): its buffer as the actions alone, some 10 MB where the buffer is 300 MB, and
``unpack_behaviour`` lays it back where a build finds it. A packed checkpoint is placed as it is
(the run rebuilds its buffer when it resumes); a packed finished run is replayed into the whole
run first. Either way the replayed buffer is checked against the recorded one's sha256.
"""

from __future__ import annotations

import contextlib
import fcntl
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from higoc.algos.nets import MetricSink
from higoc.algos.sac import (
    RESUME_EVERY_STEPS,
    ResumeFile,
    SACInterrupted,
    SACRun,
    is_packed,
    pack_run,
    run_from_dict,
    sac_dataset,
    select_goal_reacher,
    train_sac,
    unpack_run,
)
from higoc.artifacts import packed_path, progress_path
from higoc.atomic import write_atomic, write_json_atomic
from higoc.config import SAC_RULE_FIELDS, ExperimentConfig
from higoc.data.datasets import Dataset, collect_antmaze_dataset
from higoc.envs.ant import BAR_FLIP_RATE, BAR_SUCCESS_RATE
from higoc.kernels import sac_update_paths
from higoc.pipeline.resume import StageInterrupted


def behaviour_path(cfg: ExperimentConfig, dataset_path: Path, behaviour_dir: Path | None = None) -> Path:
    """Where the SAC run of ``cfg`` lives (module docstring)."""
    key = cfg.behaviour_key()
    if key is None:
        raise ValueError(f"data.behaviour: {cfg.data.behaviour if cfg.data else None!r} has no SAC run")
    folder = Path(behaviour_dir) if behaviour_dir is not None else Path(dataset_path).parent.parent / "behaviour"
    return folder / f"{key}.pt"


def resume_path(run_path: Path) -> Path:
    """The resumable checkpoint of the run whose artifact is ``run_path``."""
    return run_path.with_name(run_path.name + ".resume.pt")


PROGRESS_EVERY_S = 10.0  # as the policy stage's progress file (higoc.pipeline.resume)


class _ProgressFile:
    """The running run's progress in the policy stage's format (one loop: the env steps)."""

    def __init__(self, path: Path, steps: int) -> None:
        self.path = path
        self.steps = steps
        self.started = time.monotonic()
        self.first: int | None = None  # the first env step this process ran
        self.written = 0.0

    def __call__(self, step: int) -> None:
        if self.first is None:
            self.first = step
        now = time.monotonic()
        if now - self.written < PROGRESS_EVERY_S and step != self.steps:
            return
        self.written = now
        done = step - self.first + 1
        rate = done / (now - self.started) if now > self.started else None
        resumed = self.first - 1
        write_json_atomic(
            self.path,
            {
                "loop": 1,
                "step": step,
                "steps": self.steps,
                "steps_per_s": rate,
                "eta_s": (self.steps - step) / rate if rate else None,
                "resumed_at": [0, resumed] if resumed > 0 else None,
                "updated": time.time(),
            },
        )

    def finish(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


def _read_run(path: Path, key: str) -> SACRun | None:
    """The run at ``path`` if it is a whole run of ``key``, else None (then it is retrained)."""
    try:
        ckpt: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(ckpt, dict) or ckpt.get("key") != key:
            return None
        return run_from_dict(ckpt)
    except Exception:  # missing, truncated, another format
        return None


def load_or_train_run(
    cfg: ExperimentConfig,
    path: Path,
    progress: bool = False,
    on_metric: MetricSink | None = None,
    resume_every: int = RESUME_EVERY_STEPS,
) -> SACRun:
    """The SAC run of ``cfg`` from ``path``, trained and written there first if it is missing
    (from its resumable checkpoint where one of the same key lies beside it; module docstring)."""
    assert cfg.data is not None and cfg.data.sac is not None
    key, run_of = cfg.behaviour_key(), cfg.behaviour_run()
    assert key is not None and run_of is not None
    task, seed = run_of
    run = _read_run(path, key)
    if run is not None:
        return run
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        run = _read_run(path, key)  # another build may have written it while we waited
        if run is not None:
            return run
        whole = _unpack_beside(path, key)  # a run that came packed (a study bundle's)
        if whole is not None:
            return run_from_dict(whole)
        resume = ResumeFile(resume_path(path), key, resume_every, packed_path(resume_path(path)))
        steps = _ProgressFile(progress_path(path), cfg.data.sac.env_steps)
        try:
            ckpt = train_sac(
                task,
                cfg.data.sac,
                seed,
                progress=progress,
                on_metric=on_metric,
                resume=resume,
                on_step=steps,
                paths=sac_update_paths(),  # the fused update where it runs; the run records its path
            )
            ckpt["key"] = key
            write_atomic(path, lambda fh: torch.save(ckpt, fh))
            small = pack_run(ckpt)
            write_atomic(packed_path(path), lambda fh: torch.save(small, fh))
            resume.path.unlink(missing_ok=True)
            packed_path(resume.path).unlink(missing_ok=True)
        except SACInterrupted as exc:  # as every stage stopped by SIGTERM (higoc run says how to resume)
            raise StageInterrupted(exc.env_steps) from exc
        finally:
            steps.finish()
    return run_from_dict(ckpt)


def _unpack_beside(path: Path, key: str) -> dict[str, Any] | None:
    """The run of ``key`` rebuilt from its packed copy beside ``path`` and written to ``path``,
    or None when there is none (or it is not this run's)."""
    try:
        ckpt: dict[str, Any] = torch.load(packed_path(path), map_location="cpu", weights_only=True)
    except Exception:  # missing, truncated, another format
        return None
    if not isinstance(ckpt, dict) or ckpt.get("kind") != "behaviour" or ckpt.get("key") != key or not is_packed(ckpt):
        return None
    whole = unpack_run(ckpt)
    write_atomic(path, lambda fh: torch.save(whole, fh))
    return whole


def build_sac_dataset(
    cfg: ExperimentConfig,
    dataset_path: Path,
    behaviour_dir: Path | None = None,
    progress: bool = False,
    on_metric: MetricSink | None = None,
) -> Dataset:
    """The cfg.quality dataset recorded from cfg's SAC run (trained first if not cached; its
    progress and checkpoint returns through ``on_metric``)."""
    assert cfg.data is not None and cfg.data.sac is not None
    path = behaviour_path(cfg, dataset_path, behaviour_dir)
    run = load_or_train_run(cfg, path, progress, on_metric)
    key = cfg.behaviour_key()
    assert key is not None
    return sac_dataset(
        run,
        cfg.quality,
        cfg.data.episodes,
        cfg.data.seed,
        cfg.data.reference_episodes,
        cfg.data.sac,
        key,
        progress=progress,
    )


def ant_policy(run: SACRun, index: int) -> Callable[[np.ndarray], np.ndarray]:
    """Checkpoint ``index`` of the ant's run as the waypoint follower's policy: the actor's
    deterministic action (tanh of its mean, the checkpoints' evaluated policy) on one 29-d
    observation (higoc.envs.ant); the follower adds D4RL's noise."""
    actor = run.actor(index)

    @torch.inference_mode()
    def act(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
        return actor.mean_action(x)[0].numpy()

    return act


def goal_reacher(run: SACRun, window: int) -> tuple[int, bool]:
    """The checkpoint of the ant's run the antmaze data is recorded with (`select_goal_reacher`
    over its curve, the last ``window`` checkpoints) and whether it meets the bar of issue 36:
    at least BAR_SUCCESS_RATE of its checkpoint episodes within 2 m of the goal, a flip rate of at
    most BAR_FLIP_RATE (higoc.envs.ant)."""
    curve = run.curve
    index = select_goal_reacher(
        [p.success_rate for p in curve], [p.collision_rate for p in curve], [p.mean_return for p in curve], window
    )
    point = curve[index]
    return index, point.success_rate >= BAR_SUCCESS_RATE and point.collision_rate <= BAR_FLIP_RATE


def build_antmaze_dataset(
    cfg: ExperimentConfig,
    dataset_path: Path,
    behaviour_dir: Path | None = None,
    progress: bool = False,
    on_metric: MetricSink | None = None,
) -> Dataset:
    """The antmaze dataset of cfg (data.behaviour diverse, play or directed), D4RL's way: the
    goal-reaching ant of data.sac (its run read from, or trained into, the behaviour folder; on
    higoc.config.ANT_GOAL_TASK) on the maze's BFS waypoints (higoc.envs.antmaze_data). The
    ant is its run's checkpoint `select_goal_reacher` picks (data.sac.expert_window); the
    header says which, its success and flip rates, and whether it met the bar (BAR_SUCCESS_RATE
    of its checkpoint episodes reached within 2 m, none flipped: higoc.envs.ant)."""
    assert cfg.data is not None and cfg.data.sac is not None
    path = behaviour_path(cfg, dataset_path, behaviour_dir)
    run = load_or_train_run(cfg, path, progress, on_metric)
    index, meets_bar = goal_reacher(run, cfg.data.sac.expert_window)
    point = run.curve[index]
    source = {
        "ant_run_key": cfg.behaviour_key(),
        "ant_task": run.task,
        "ant_run_env_steps": run.settings.env_steps,
        "ant_env_steps": point.env_steps,
        "ant_success_rate": point.success_rate,
        "ant_flip_rate": point.collision_rate,
        "ant_checkpoint_episodes": run.settings.checkpoint_episodes,
        "ant_meets_bar": meets_bar,
        "rules": {name: getattr(cfg.data.sac, name) for name in SAC_RULE_FIELDS},
    }
    return collect_antmaze_dataset(
        cfg.task,
        cfg.data.behaviour,
        ant_policy(run, index),
        cfg.data.episodes,
        cfg.data.seed,
        source=source,
        progress=progress,
    )


@dataclass(frozen=True)
class PackedFile:
    """What ``pack_behaviour`` wrote or ``unpack_behaviour`` placed."""

    path: Path
    key: str
    finished: bool  # a whole run (else a resumable checkpoint)
    env_steps: int  # env steps it holds
    placed: bool = True  # unpack: False when the store already held as much or more


def pack_behaviour(run_path: Path, out_dir: Path) -> PackedFile:
    """Write the run at ``run_path`` packed to ``out_dir`` (``packed_path``'s name), or, while it
    trains, its resumable checkpoint packed (module docstring)."""
    resume = resume_path(run_path)
    source = run_path if run_path.is_file() else resume
    if not source.is_file():
        raise FileNotFoundError(f"no SAC run at {run_path} and no resumable checkpoint at {resume}")
    ckpt: dict[str, Any] = torch.load(source, map_location="cpu", weights_only=True)
    packed = pack_run(ckpt)
    finished = packed.get("kind") == "behaviour"
    key = str(packed.get("key"))
    steps = int(packed["buffer"]["actions"].shape[0])
    out = Path(out_dir) / packed_path(source).name
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, lambda fh: torch.save(packed, fh))
    return PackedFile(out, key, finished, steps)


def unpack_behaviour(packed_file: Path, behaviour_dir: Path) -> PackedFile:
    """Lay the packed run or checkpoint at ``packed_file`` into ``behaviour_dir`` (the store's
    ``<artifacts>/behaviour``) beside where its run goes, unless the store holds the run already
    or a checkpoint at least as far along. A checkpoint goes in packed (the run rebuilds its
    buffer when it resumes); a finished run is also replayed into the whole run and checked."""
    ckpt: dict[str, Any] = torch.load(packed_file, map_location="cpu", weights_only=True)
    kind = ckpt.get("kind")
    if kind not in ("behaviour", "behaviour-resume") or not is_packed(ckpt) or not ckpt.get("key"):
        raise ValueError(f"{packed_file}: not a packed SAC run or checkpoint (higoc behaviour pack writes them)")
    key = str(ckpt["key"])
    finished = kind == "behaviour"
    steps = int(ckpt["buffer"]["actions"].shape[0])
    run_path = Path(behaviour_dir) / f"{key}.pt"
    if _read_run(run_path, key) is not None:
        return PackedFile(run_path, key, True, steps, placed=False)
    if finished:
        whole = unpack_run(ckpt)
        run_path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(packed_path(run_path), lambda fh: torch.save(ckpt, fh))
        write_atomic(run_path, lambda fh: torch.save(whole, fh))
        return PackedFile(run_path, key, True, steps)
    dest = packed_path(resume_path(run_path))
    for have_path in (resume_path(run_path), dest):
        try:
            have = torch.load(have_path, map_location="cpu", weights_only=True)
        except Exception:  # missing or unreadable
            continue
        if isinstance(have, dict) and have.get("key") == key and int(have.get("t", -1)) >= steps:
            return PackedFile(have_path, key, False, int(have["t"]), placed=False)
    dest.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(dest, lambda fh: torch.save(ckpt, fh))
    return PackedFile(dest, key, False, steps)
