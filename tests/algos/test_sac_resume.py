"""A SAC behaviour run resumes (issue 31, item 1): killed with kill -9 after a resumable checkpoint,
or sent SIGTERM, a run started again with the same key continues from its checkpoint (it steps
the training env only for the env steps left) and writes the run an uninterrupted one writes,
tensor for tensor (fp32, one thread), its wall times aside.

The build trains on the fused update where the CPU runs it (higoc.kernels.sac_update_paths: on
AVX2 these runs are the fused path's) and records the path; a resumed run continues on the path
its checkpoint names, and a checkpoint without one (written by code before the choice existed)
continues on the PyTorch update, to the bit of an uninterrupted run of it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch

import higoc.algos.sac as sac
from higoc.artifacts import packed_path, progress_path, read_progress
from higoc.config import ExperimentConfig
from higoc.kernels import native, sac_fp32
from higoc.pipeline.behaviour import behaviour_path, load_or_train_run, resume_path

torch.set_num_threads(1)

ENV_STEPS = 900
_SAC = {
    "env_steps": ENV_STEPS,
    "warmup_steps": 100,
    "hidden_dim": 16,
    "batch_size": 32,
    "checkpoint_every": 300,
    "checkpoint_episodes": 1,
}

# the run in its own process, as a dataset build runs it; its checkpoint returns on stdout
_CHILD = """
import json, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from higoc.config import ExperimentConfig
from higoc.pipeline.behaviour import load_or_train_run
cfg = ExperimentConfig.model_validate(json.loads(sys.argv[1]))
def sink(name, step, value):
    if name == "sac/return":
        print("checkpoint", step, flush=True)
load_or_train_run(cfg, Path(sys.argv[2]), on_metric=sink, resume_every=int(sys.argv[3]))
"""


def _cfg() -> ExperimentConfig:
    return ExperimentConfig(
        task="roundabout",
        algo="bc",
        preset="smoke",
        quality="expert",
        data={"behaviour": "sac", "episodes": 2, "reference_episodes": 1, "sac": _SAC},
    )


def _start(cfg: ExperimentConfig, path: Path, resume_every: int, native: bool = True) -> subprocess.Popen[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SDL_VIDEODRIVER": "dummy"}
    if not native:
        env["HIGOC_NATIVE"] = "0"  # no kernels: the run takes the PyTorch update
    args = [sys.executable, "-c", _CHILD, json.dumps(cfg.to_dict()), str(path), str(resume_every)]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _same(a: Any, b: Any, where: str = "run") -> None:
    """Equal to the bit, wall times aside."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            if k != "wall_s":
                _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), where
    else:
        assert a == b, where


# the path a new run takes here
EXPECTED_PATH = (
    sac_fp32.path_of(str(sac_fp32.variant())) if {"avx2", "fma"} <= native.cpu_flags() else sac.REFERENCE_PATH
)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The uninterrupted run, through the same build."""
    cfg = _cfg()
    path = behaviour_path(cfg, tmp_path_factory.mktemp("reference") / "dataset" / "x.npz")
    load_or_train_run(cfg, path)
    assert not resume_path(path).exists()
    run = dict(torch.load(path, weights_only=True))
    assert run["update_path"] == EXPECTED_PATH
    return run


@pytest.fixture(scope="module")
def reference_pytorch(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The uninterrupted run on the PyTorch update (the kernel off for new runs)."""
    cfg = _cfg()
    path = behaviour_path(cfg, tmp_path_factory.mktemp("reference-pytorch") / "dataset" / "x.npz")
    before = sac_fp32.use_kernel(False)
    try:
        load_or_train_run(cfg, path)
    finally:
        sac_fp32.use_kernel(before)
    run = dict(torch.load(path, weights_only=True))
    assert run["update_path"] == sac.REFERENCE_PATH
    return run


def _resume_counting(
    cfg: ExperimentConfig, path: Path, monkeypatch: pytest.MonkeyPatch
) -> tuple[dict[str, Any], int, list[str]]:
    """Finish the run in this process; returns it, the training env's steps and the metric names
    the sink received (the replayed ones included)."""
    made: list[Any] = []
    real = sac.make_task

    def counting(name: str) -> Any:
        task = real(name)
        task.steps = 0
        step = task.step

        def counted(action: Any) -> Any:
            task.steps += 1
            return step(action)

        task.step = counted
        made.append(task)
        return task

    monkeypatch.setattr(sac, "make_task", counting)
    names: list[str] = []
    load_or_train_run(cfg, path, on_metric=lambda n, s, v: names.append(f"{n}@{s}"))
    return dict(torch.load(path, weights_only=True)), made[0].steps, names


def test_kill_9_after_a_checkpoint_resumes_to_the_uninterrupted_run(
    tmp_path: Path, reference: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _cfg()
    path = behaviour_path(cfg, tmp_path / "dataset" / "x.npz")
    ckpt = resume_path(path)
    child = _start(cfg, path, resume_every=150)
    deadline = time.monotonic() + 300
    while not ckpt.exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    child.kill()  # SIGKILL: nothing runs after it
    child.wait()
    assert child.returncode == -signal.SIGKILL, child.stderr.read() if child.stderr else ""
    assert not path.exists()
    saved = torch.load(ckpt, weights_only=True)
    done = int(saved["t"])
    assert 150 <= done < ENV_STEPS - 300, done  # a real part of the run is left to do
    assert saved["buffer"]["observations"].shape[0] == done
    assert done in saved["episode_starts"]  # an episode boundary
    assert saved["update_path"] == EXPECTED_PATH  # the code of its updates
    # the curve so far, as `higoc behaviour show` reads it from the checkpoint while the run trains
    from higoc.viz.behaviour import read_sac_curve

    shown = read_sac_curve(path, ckpt, cfg.behaviour_key() or "", cfg.data.sac)  # type: ignore[union-attr]
    assert not shown.finished and shown.env_steps_done == done and shown.env_steps == ENV_STEPS
    assert shown.steps == [p["env_steps"] for p in saved["curve"]] and shown.steps[0] == 0
    # as a checkpoint written before data.sac.stop_when_flat existed (the settings without it):
    # still this run's, so it resumes
    del saved["settings"]["stop_when_flat"]
    torch.save(saved, ckpt)
    # a checkpoint of another run is never read
    other = sac.ResumeFile(ckpt, "another-key")
    assert sac._read_resume(other, cfg.task, cfg.data.seed, cfg.data.sac) is None  # type: ignore[union-attr]

    run, stepped, names = _resume_counting(cfg, path, monkeypatch)
    assert stepped == ENV_STEPS - done  # it continued from the checkpoint, not from step 0
    _same(run, reference)
    assert not ckpt.exists() and path.exists()
    # the curve's metrics of the killed process were replayed: every checkpoint's return once
    assert [n for n in names if n.startswith("sac/return")] == [f"sac/return@{s}" for s in range(0, ENV_STEPS + 1, 300)]
    assert names[-1] == f"sac/env_steps@{ENV_STEPS}"


def test_sigterm_saves_the_last_episode_end_and_exits_then_resumes(
    tmp_path: Path, reference: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _cfg()
    path = behaviour_path(cfg, tmp_path / "dataset" / "x.npz")
    ckpt = resume_path(path)
    child = _start(cfg, path, resume_every=10**6)  # no periodic checkpoint: SIGTERM's is the only one
    assert child.stdout is not None
    for line in child.stdout:  # the checkpoint at 300 env steps is evaluated
        if line.strip() == "checkpoint 300":
            break
    assert not ckpt.exists()
    # the running run's progress, where the service reads it (service.progress)
    now = read_progress(path)
    assert now is not None and now["steps"] == ENV_STEPS and 1 <= now["step"] <= 300
    assert now["loop"] == 1 and now["resumed_at"] is None
    sent = time.monotonic()
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=60)
    assert time.monotonic() - sent < 20  # promptly: within a step, not at the run's end
    assert child.returncode == 1 and "StageInterrupted: interrupted by SIGTERM" in err, err
    assert not path.exists()
    saved = torch.load(ckpt, weights_only=True)
    done = int(saved["t"])
    assert 100 < done <= 300 + 150, done  # the last episode end before the signal
    assert done in saved["episode_starts"]

    assert not progress_path(path).exists()  # not running any more

    # the kernel off for new runs: the resumed run continues on the path its checkpoint names
    monkeypatch.setattr(sac_fp32, "_enabled", False)
    run, stepped, _ = _resume_counting(cfg, path, monkeypatch)
    assert stepped == ENV_STEPS - done
    _same(run, reference)
    assert not ckpt.exists() and not progress_path(path).exists()


def test_a_packed_checkpoint_resumes_on_a_fresh_store_to_the_uninterrupted_run(
    tmp_path: Path, reference: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The run's checkpoint moves to another machine packed (its buffer as its actions): laid into
    an empty store, the run rebuilds its buffer by replaying them and ends as the uninterrupted
    run, tensor for tensor."""
    from higoc.pipeline.behaviour import pack_behaviour, unpack_behaviour

    cfg = _cfg()
    path = behaviour_path(cfg, tmp_path / "a" / "dataset" / "x.npz")
    child = _start(cfg, path, resume_every=150)
    deadline = time.monotonic() + 300
    # the packed copy is written just after the checkpoint: kill once both are there
    while not packed_path(resume_path(path)).exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    child.kill()
    child.wait()
    full = torch.load(resume_path(path), weights_only=True)
    done = int(full["t"])
    assert 150 <= done < ENV_STEPS - 300, done

    # the run wrote a packed copy beside its checkpoint, the one a study bundle carries
    beside = packed_path(resume_path(path))
    assert sac.is_packed(torch.load(beside, weights_only=True))
    packed = pack_behaviour(path, tmp_path / "study")
    assert packed.path.name == beside.name and not packed.finished and packed.env_steps == done
    assert packed.path.read_bytes() == beside.read_bytes()
    obs_bytes = full["buffer"]["observations"].nbytes  # the observations and next observations are left out
    assert resume_path(path).stat().st_size - packed.path.stat().st_size >= 2 * obs_bytes
    small = torch.load(packed.path, weights_only=True)
    assert set(small["buffer"]) == {"actions"} and sac.is_packed(small)

    # a fresh machine's store: nothing but the packed checkpoint
    fresh = behaviour_path(cfg, tmp_path / "b" / "dataset" / "x.npz")
    placed = unpack_behaviour(packed.path, fresh.parent)
    assert placed.placed and placed.path == packed_path(resume_path(fresh)) and not resume_path(fresh).exists()
    # a second unpack keeps what the store has (as far along)
    assert not unpack_behaviour(packed.path, fresh.parent).placed

    run, stepped, _ = _resume_counting(cfg, fresh, monkeypatch)
    assert stepped == ENV_STEPS  # the first `done` steps replayed, the rest trained
    _same(run, reference)
    # done: the checkpoints are gone and the run has its packed copy beside it
    assert not resume_path(fresh).exists() and not packed_path(resume_path(fresh)).exists()
    assert sac.is_packed(torch.load(packed_path(fresh), weights_only=True))


def test_a_packed_run_unpacks_to_the_same_run_and_a_changed_action_is_refused(
    tmp_path: Path, reference: dict[str, Any]
) -> None:
    from higoc.pipeline.behaviour import pack_behaviour, unpack_behaviour

    cfg = _cfg()
    src = behaviour_path(cfg, tmp_path / "a" / "dataset" / "x.npz")
    src.parent.mkdir(parents=True)
    torch.save(reference, src)
    packed = pack_behaviour(src, tmp_path / "study")
    assert packed.finished and packed.env_steps == ENV_STEPS and packed.path.name == packed_path(src).name
    fresh = tmp_path / "b" / "behaviour"
    placed = unpack_behaviour(packed.path, fresh)
    assert placed.placed and placed.path == fresh / src.name and packed_path(placed.path).is_file()
    _same(dict(torch.load(placed.path, weights_only=True)), reference)

    # a store that holds only the packed run (as a study bundle lays it): the build rebuilds the
    # whole run from it instead of training
    only = behaviour_path(cfg, tmp_path / "d" / "dataset" / "x.npz")
    only.parent.mkdir(parents=True)
    (only.parent / packed_path(only).name).write_bytes(packed.path.read_bytes())
    load_or_train_run(cfg, only)
    _same(dict(torch.load(only, weights_only=True)), reference)

    # one action changed by a float32 step: the replay no longer gives the recorded buffer
    bad = torch.load(packed.path, weights_only=True)
    bad["buffer"]["actions"][ENV_STEPS // 2, 0] = torch.nextafter(
        bad["buffer"]["actions"][ENV_STEPS // 2, 0], torch.tensor(2.0)
    )
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(sac.SACReplayError, match="steps differently"):
        unpack_behaviour(tmp_path / "bad.pt", tmp_path / "c" / "behaviour")
    assert not (tmp_path / "c" / "behaviour" / src.name).exists()


def test_a_checkpoint_of_older_code_resumes_on_the_pytorch_update_to_the_bit(
    tmp_path: Path, reference_pytorch: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run started by code from before the fused update (its checkpoint names no update path;
    a live 1M-step run is one) continues on the PyTorch update where the kernel runs, and ends
    as the uninterrupted PyTorch run, tensor for tensor."""
    cfg = _cfg()
    path = behaviour_path(cfg, tmp_path / "dataset" / "x.npz")
    ckpt = resume_path(path)
    child = _start(cfg, path, resume_every=150, native=False)
    deadline = time.monotonic() + 300
    while not ckpt.exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    child.kill()
    child.wait()
    saved = torch.load(ckpt, weights_only=True)
    done = int(saved["t"])
    assert 150 <= done < ENV_STEPS - 300, done
    assert saved["update_path"] == sac.REFERENCE_PATH
    del saved["update_path"]  # as the older code wrote it
    torch.save(saved, ckpt)
    packed_path(ckpt).unlink(missing_ok=True)  # the packed copy too would name the path
    run, stepped, _ = _resume_counting(cfg, path, monkeypatch)  # the kernel on for new runs
    assert stepped == ENV_STEPS - done
    _same(run, reference_pytorch)
    assert run["update_path"] == sac.REFERENCE_PATH


@pytest.mark.skipif(EXPECTED_PATH == sac.REFERENCE_PATH, reason="the CPU lacks AVX2 and FMA")
def test_the_paths_differ_and_each_run_is_its_own(reference: dict[str, Any], reference_pytorch: dict[str, Any]) -> None:
    # the same run on the two paths: the same warm-up steps (no updates yet), then another
    # order of sums, so other actions and another buffer; which is why a run keeps its path
    warm = _SAC["warmup_steps"]
    for name in ("observations", "actions"):
        assert torch.equal(reference["buffer"][name][:warm], reference_pytorch["buffer"][name][:warm])
    assert not torch.equal(reference["buffer"]["actions"], reference_pytorch["buffer"]["actions"])
