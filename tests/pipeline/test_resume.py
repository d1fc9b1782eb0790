"""Resumable policy stages (higoc.pipeline.resume), through the real pipeline on a real (small)
pointmaze dataset: a stage stopped after a checkpoint and started again ends with exactly the
weights, metrics and learning curve of the run that was never stopped (fp32, one thread), for
every learner alone and for the stacked learners; stopped in-process, by kill -9 and by SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
import torch

from higoc import pipeline
from higoc.artifacts import read_progress
from higoc.config import ExperimentConfig
from higoc.pipeline.batched import build_policies
from higoc.pipeline.resume import ResumeEvery, StageInterrupted, batch_resume_path, resume_path

torch.set_num_threads(1)

TASK = "pointmaze-umaze"
STEPS = 40
EVERY = ResumeEvery(steps=10, seconds=0.0)  # a checkpoint after steps 10, 20 and 30
STOP_AT = 25  # stopped after step 25: the last checkpoint is step 20's


def _cfg(seed: int = 0, **kw: Any) -> ExperimentConfig:
    base: dict[str, Any] = {
        "task": TASK,
        "preset": "smoke",
        "seed": seed,
        "evaluation": {"episodes": 1},
        "policy": {"steps": STEPS, "metrics_every": 5},
        "goal_model_train": {"steps": 12},
    }
    for k, v in kw.items():
        base[k] = {**base[k], **v} if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return ExperimentConfig.model_validate(base)


VARIANTS: dict[str, dict[str, Any]] = {
    "cql": {"algo": "cql"},
    "higoc": {"algo": "higoc"},  # goals perturbed through the goal model (eta > 0)
    "higoc-curve": {"algo": "higoc", "policy": {"eval_every": 10, "eval_episodes": 1}},
    "higoc-iql": {"algo": "higoc", "policy": {"low_level": "iql"}},
    "iris": {"algo": "iris"},  # two loops: the task value, then the GCBC
    "iris-bcq": {"algo": "iris", "policy": {"iris_value": "bcq"}},
    "bc": {"algo": "bc", "policy": {"eval_every": 10, "eval_episodes": 1}},
    "iql": {"algo": "iql"},
    "cql-lagrange": {"algo": "cql", "policy": {"cql_target_gap": -50.0}},
}


class Stop(Exception):
    """What a crash leaves: the process's memory gone, the checkpoint on disk."""


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "dataset.npz"
    pipeline.build_dataset(_cfg(), path)
    return path


def _goal_model(cfg: ExperimentConfig, dataset: Path, tmp: Path) -> Path | None:
    if not cfg.policy_reads_goal_model:
        return None
    p = tmp / f"gm-{cfg.seed}.pt"
    if not p.exists():
        pipeline.build_goal_model(cfg, dataset, p)
    return p


def _state(path: Path) -> dict[str, torch.Tensor]:
    ckpt = torch.load(path, weights_only=True)
    out = {}
    for entry in ("cql", "gcbc", "bc", "iql", "bcq"):
        if entry in ckpt:
            out.update({f"{entry}.{k}": v for k, v in ckpt[entry]["state_dict"].items()})
    return out


def _assert_same_weights(a: Path, b: Path) -> None:
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys() and sa
    differ = [n for n in sa if not torch.equal(sa[n], sb[n])]
    assert not differ, f"weights differ from the uninterrupted run's: {differ[:5]}"


def _stopping_sink(log: list[tuple[str, int, float]], phase_steps: list[int]) -> Any:
    """Records metrics; raises Stop on the first metric at STOP_AT of the phase-th loop (a loop's
    steps restart at 1: IRIS's second loop is reached when the step count falls back)."""
    seen = {"loop": 0, "last": 0}

    def sink(name: str, step: int, value: float) -> None:
        if step < seen["last"]:
            seen["loop"] += 1
        seen["last"] = step
        log.append((name, step, value))
        if seen["loop"] in phase_steps and step == STOP_AT:
            raise Stop

    return sink


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_a_stopped_stage_resumes_to_the_uninterrupted_artifact(
    variant: str, dataset_path: Path, tmp_path: Path
) -> None:
    cfg = _cfg(**VARIANTS[variant])
    gm = _goal_model(cfg, dataset_path, tmp_path)
    whole: list[tuple[str, int, float]] = []
    ref = tmp_path / "whole.pt"
    pipeline.build_policy(cfg, dataset_path, gm, ref, lambda n, s, v: whole.append((n, s, v)), resume=EVERY)
    assert not resume_path(ref).exists(), "the checkpoint outlived its finished stage"

    loops = [0, 1] if cfg.algo == "iris" else [0]
    for loop in loops:  # stopped in each training loop of the stage
        out = tmp_path / f"stopped-{loop}.pt"
        first: list[tuple[str, int, float]] = []
        with pytest.raises(Stop):
            pipeline.build_policy(cfg, dataset_path, gm, out, _stopping_sink(first, [loop]), resume=EVERY)
        assert not out.exists() and resume_path(out).is_file()
        progress = read_progress(out)
        assert progress is not None and progress["steps"] == STEPS and 1 <= progress["step"] <= STEPS
        saved = torch.load(resume_path(out), weights_only=True)
        assert (saved["phase"], saved["step"]) == (loop, 20)
        again: list[tuple[str, int, float]] = []
        pipeline.build_policy(
            cfg, dataset_path, gm, out, lambda n, s, v, log=again: log.append((n, s, v)), resume=EVERY
        )
        _assert_same_weights(ref, out)
        # the resumed stage's sink gets the whole curve: replayed up to step 20, then the rest
        assert again == whole
        assert not resume_path(out).exists() and read_progress(out) is None
    if cfg.policy is not None and cfg.policy.eval_every > 0:
        assert any(n.startswith("curve/") for n, _, _ in whole)


def test_a_checkpoint_of_another_stage_is_not_read(dataset_path: Path, tmp_path: Path) -> None:
    a, b = _cfg(0, algo="cql"), _cfg(1, algo="cql")
    out = tmp_path / "p.pt"
    with pytest.raises(Stop):
        pipeline.build_policy(a, dataset_path, None, out, _stopping_sink([], [0]), resume=EVERY)
    assert resume_path(out).is_file()
    pipeline.build_policy(b, dataset_path, None, out, resume=EVERY)  # seed 1 at seed 0's path
    ref = tmp_path / "ref.pt"
    pipeline.build_policy(b, dataset_path, None, ref, resume=EVERY)
    _assert_same_weights(ref, out)


@pytest.mark.parametrize("variant", ["cql", "higoc-curve", "iris", "bc", "iql"])
def test_a_stopped_batch_resumes_to_the_uninterrupted_artifacts(
    variant: str, dataset_path: Path, tmp_path: Path
) -> None:
    cfgs = [_cfg(seed, **VARIANTS[variant]) for seed in (0, 1)]
    gms = [_goal_model(c, dataset_path, tmp_path) for c in cfgs]
    whole: list[list[tuple[str, int, float]]] = [[], []]
    refs = [tmp_path / f"whole-{c.seed}.pt" for c in cfgs]
    sinks = [lambda n, s, v, k=k: whole[k].append((n, s, v)) for k in range(2)]
    assert build_policies(cfgs, dataset_path, gms, refs, sinks, resume=EVERY) == [None, None]

    outs = [tmp_path / f"stopped-{c.seed}.pt" for c in cfgs]
    identity = "batch:" + ",".join(c.policy_key() for c in cfgs)
    with pytest.raises(Stop):
        build_policies(cfgs, dataset_path, gms, outs, [_stopping_sink([], [0]), None], resume=EVERY)
    assert batch_resume_path(outs[0], identity).is_file()
    again: list[list[tuple[str, int, float]]] = [[], []]
    sinks = [lambda n, s, v, k=k: again[k].append((n, s, v)) for k in range(2)]
    assert build_policies(cfgs, dataset_path, gms, outs, sinks, resume=EVERY) == [None, None]
    for ref, out in zip(refs, outs, strict=True):
        _assert_same_weights(ref, out)
    assert again == whole
    assert not batch_resume_path(outs[0], identity).exists()


# -- real processes: kill -9 and SIGTERM -----------------------------------------------------

_SCRIPT = textwrap.dedent(
    """
    import json, os, signal, sys
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    from higoc import pipeline
    from higoc.config import ExperimentConfig
    from higoc.pipeline.batched import build_policies
    from higoc.pipeline.resume import ResumeEvery

    spec = json.loads(sys.argv[1])
    cfgs = [ExperimentConfig.model_validate(c) for c in spec["cfgs"]]
    stop_sig = spec["signal"]

    def sink(name, step, value):
        if stop_sig and step == spec["stop_at"]:
            os.kill(os.getpid(), stop_sig)

    gms = [Path(g) if g else None for g in spec["gms"]]
    outs = [Path(p) for p in spec["outs"]]
    every = ResumeEvery(steps=spec["every"], seconds=0.0)
    if len(cfgs) == 1:
        pipeline.build_policy(cfgs[0], Path(spec["dataset"]), gms[0], outs[0], sink, resume=every)
    else:
        res = build_policies(cfgs, Path(spec["dataset"]), gms, outs, [sink] + [None] * (len(cfgs) - 1), resume=every)
        assert res == [None] * len(cfgs), res
    """
)


def _run(
    script: Path, cfgs: list[ExperimentConfig], dataset: Path, gms: list[Path | None], outs: list[Path], sig: int
) -> int:
    spec = {
        "cfgs": [c.to_dict() for c in cfgs],
        "dataset": str(dataset),
        "gms": [str(g) if g else None for g in gms],
        "outs": [str(o) for o in outs],
        "every": EVERY.steps,
        "stop_at": STOP_AT,
        "signal": sig,
    }
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(script), json.dumps(spec)], env=env, capture_output=True, text=True)
    if sig == 0:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.returncode


@pytest.mark.parametrize("stacked", [False, True], ids=["alone", "stacked"])
def test_kill_9_and_sigterm_resume_to_the_uninterrupted_artifact(
    stacked: bool, dataset_path: Path, tmp_path: Path
) -> None:
    script = tmp_path / "stage.py"
    script.write_text(_SCRIPT, encoding="utf-8")
    cfgs = [_cfg(seed, algo="higoc") for seed in ((0, 1) if stacked else (0,))]
    gms = [_goal_model(c, dataset_path, tmp_path) for c in cfgs]
    refs = [tmp_path / f"whole-{c.seed}.pt" for c in cfgs]
    _run(script, cfgs, dataset_path, gms, refs, 0)
    for sig in (signal.SIGKILL, signal.SIGTERM):
        outs = [tmp_path / f"{sig.name}-{c.seed}.pt" for c in cfgs]
        rc = _run(script, cfgs, dataset_path, gms, outs, int(sig))
        assert rc != 0 and not any(o.exists() for o in outs)
        identity = "batch:" + ",".join(c.policy_key() for c in cfgs)
        ck = batch_resume_path(outs[0], identity) if stacked else resume_path(outs[0])
        saved = torch.load(ck, weights_only=True)
        # kill -9 leaves the last periodic checkpoint; SIGTERM saves the step it stopped after
        assert saved["step"] == (20 if sig == signal.SIGKILL else STOP_AT)
        _run(script, cfgs, dataset_path, gms, outs, 0)
        for ref, out in zip(refs, outs, strict=True):
            _assert_same_weights(ref, out)
            assert ref.read_bytes() == out.read_bytes()
        assert not ck.exists()


def test_sigterm_raises_stage_interrupted_after_saving(dataset_path: Path, tmp_path: Path) -> None:
    cfg = _cfg(algo="bc")
    out = tmp_path / "p.pt"

    def sink(name: str, step: int, value: float) -> None:
        if step == 15:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(StageInterrupted) as info:
        pipeline.build_policy(cfg, dataset_path, None, out, sink, resume=EVERY)
    assert info.value.step == 15
    assert torch.load(resume_path(out), weights_only=True)["step"] == 15
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL or callable(signal.getsignal(signal.SIGTERM))
