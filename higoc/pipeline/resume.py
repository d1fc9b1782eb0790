"""Resumable policy stages: a stage's whole training state written every K gradient steps and on
SIGTERM, and a stage started again with the same key continuing from there to the very bytes an
uninterrupted run writes (DESIGN.md, "Long stages and studies").

A stage makes one ``Checkpointer`` (its file beside the artifact, ``resume_path``); every
training loop of the stage (``higoc.algos.nets.train_loop``; IRIS runs two, its task value and
its GCBC) asks it for a ``phase`` with the objects that loop mutates: trainers (their modules,
optimisers, schedulers, torch and numpy generators, tensors and plain counters, found among the
trainer's attributes), modules, optimisers, generators. The stage's own draws (the batches'
numpy generator, torch's default generator) are registered once when the checkpointer is made.
A checkpoint holds every phase's objects so far, the phase and step it stopped after, the last
metrics reported, and every metric the stage's sinks received up to then, which a resumed stage
replays into its sinks first, so its learning curve is whole. A checkpoint of another stage key
(or of another batch of seeds) is ignored, never read. The file is removed once the artifact
is written.

Only the state at a step boundary is ever saved: SIGTERM sets a flag (in the process's main
thread, where Python runs signal handlers), and the loop saves after the step it is in and then
raises ``StageInterrupted``, a BaseException so no learner's per-member ``except Exception``
keeps it.
"""

from __future__ import annotations

import contextlib
import hashlib
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from higoc.algos.nets import MetricSink
from higoc.artifacts import progress_path
from higoc.atomic import write_atomic, write_json_atomic

RESUME_FORMAT = 1
# A CQL-family update is 60-100 ms on one AVX2 core: a checkpoint a minute loses at most a
# minute to a kill and costs well under 1 % of the stage (a few MB, written atomically).
RESUME_EVERY_S = 60.0
RESUME_SUFFIX = ".resume.pt"


class StageInterrupted(BaseException):
    """A stage stopped by SIGTERM after saving its checkpoint at ``step`` of its phase."""

    def __init__(self, step: int) -> None:
        super().__init__(f"interrupted by SIGTERM after step {step}; its checkpoint is saved")
        self.step = step


@dataclass(frozen=True)
class ResumeEvery:
    """When a stage checkpoints: every ``steps`` gradient steps and every ``seconds`` of wall time
    (0 turns either off; SIGTERM always saves). When never changes what a stage computes."""

    steps: int = 0
    seconds: float = RESUME_EVERY_S


def resume_path(artifact: Path) -> Path:
    """The resumable checkpoint beside a stage's artifact (a study bundle carries it along)."""
    return artifact.with_name(artifact.name + RESUME_SUFFIX)


def batch_resume_path(first_artifact: Path, identity: str) -> Path:
    """A stacked batch's checkpoint, beside its first member's artifact and named for exactly its
    members (``identity``), so a batch of other members never reads it."""
    tag = hashlib.sha256(identity.encode("utf-8")).hexdigest()[:12]
    return first_artifact.with_name(f"{first_artifact.name}.batch-{tag}{RESUME_SUFFIX}")


# -- state of arbitrary training objects -----------------------------------------------------

_PLAIN = (bool, int, float, str, type(None))


def _is_plain(value: Any) -> bool:
    if isinstance(value, _PLAIN):
        return True
    if isinstance(value, (list, tuple)):
        return all(_is_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, _PLAIN) and _is_plain(v) for k, v in value.items())
    return False


def _holds_state(value: Any) -> bool:
    if isinstance(value, (torch.Generator, np.random.Generator, torch.Tensor)):
        return True
    if hasattr(value, "state_dict") and hasattr(value, "load_state_dict"):  # modules, optimisers, schedulers
        return True
    return isinstance(value, (list, tuple)) and bool(value) and all(_holds_state(v) for v in value)


def capture(obj: Any) -> Any:
    """The restorable state of one training object (see ``restore``): a generator's state, a
    tensor, a state_dict, the items of a list of such, or a trainer's attributes that are such
    or plain data (numbers, strings and their lists and dicts: its counters, its ``diverged``)."""
    if isinstance(obj, torch.Generator):
        return {"torch_generator": obj.get_state()}
    if isinstance(obj, np.random.Generator):
        return {"numpy_generator": obj.bit_generator.state}
    if isinstance(obj, torch.Tensor):
        return {"tensor": obj.detach().clone()}
    if hasattr(obj, "state_dict") and hasattr(obj, "load_state_dict"):
        return {"state_dict": obj.state_dict()}
    if isinstance(obj, (list, tuple)):
        return {"items": [capture(v) for v in obj]}
    attrs = {}
    for name, value in vars(obj).items():
        if _holds_state(value):
            attrs[name] = capture(value)
        elif _is_plain(value):
            attrs[name] = {"plain": value}
    return {"attrs": attrs}


def restore(obj: Any, state: Any) -> None:
    """Put ``state`` (from ``capture`` of an object built the same way) back into ``obj``, in
    place: containers other code holds a reference to (a trainer's ``diverged`` dict) stay the
    same objects."""
    if state is None:
        return
    if "torch_generator" in state:
        obj.set_state(state["torch_generator"])
    elif "numpy_generator" in state:
        obj.bit_generator.state = state["numpy_generator"]
    elif "tensor" in state:
        with torch.no_grad():
            obj.copy_(state["tensor"])
    elif "state_dict" in state:
        obj.load_state_dict(state["state_dict"])
    elif "items" in state:
        if len(obj) != len(state["items"]):
            raise ValueError(f"checkpoint: {len(state['items'])} items saved, {len(obj)} to restore")
        for item, item_state in zip(obj, state["items"], strict=True):
            restore(item, item_state)
    elif "attrs" in state:
        for name, attr_state in state["attrs"].items():
            if "plain" in attr_state:
                current, saved = getattr(obj, name), attr_state["plain"]
                if isinstance(current, dict):
                    current.clear()
                    current.update(saved)
                elif isinstance(current, list):
                    current[:] = saved
                else:
                    setattr(obj, name, saved)
            else:
                restore(getattr(obj, name), attr_state)
    else:
        raise ValueError(f"checkpoint: unknown state entry {sorted(state)}")


# -- the checkpointer ------------------------------------------------------------------------


class Phase:
    """One training loop's view of the stage's checkpointer (``higoc.algos.nets.LoopCheckpoint``)."""

    def __init__(self, owner: Checkpointer, index: int, objects: Sequence[Any]) -> None:
        self.owner = owner
        self.index = index
        self.objects = list(objects)
        self.last: dict[str, float] = {}  # the last metrics the loop reported

    def resume(self, steps: int) -> tuple[int, dict[str, float]]:
        return self.owner._resume(self, steps)

    def after(self, step: int, steps: int, last: dict[str, float]) -> None:
        self.owner._after(self, step, steps, last)


class Checkpointer:
    """The resumable state of one policy stage (or one stacked batch of policy stages).

    ``identity``: what the checkpoint belongs to (the policy key, or the batch's member keys);
    ``every`` gradient steps and ``every_s`` seconds between checkpoints (0: off; SIGTERM
    always saves); ``stage_state``: the
    objects every phase draws from (the batches' numpy generators), with torch's default
    generator added. Metrics reach the stage's sinks through ``sink(k, ...)`` so they are kept
    for the checkpoint; a loaded checkpoint's metrics are replayed there at once. Progress goes
    beside each of ``artifacts`` (higoc.artifacts.progress_path) every 10 s while it trains.
    """

    def __init__(
        self,
        path: Path | None,
        identity: str,
        every: int,
        every_s: float,
        stage_state: Sequence[Any],
        sinks: Sequence[MetricSink],
        artifacts: Sequence[Path] = (),
    ) -> None:
        if every < 0 or every_s < 0:
            raise ValueError(f"every, every_s: must be >= 0, got {every}, {every_s}")
        self.every_s = every_s
        self._saved_at = time.monotonic()
        self.path = None if path is None else Path(path)
        self.identity = identity
        self.every = every
        self.stage_state = list(stage_state)
        self._sinks = list(sinks)
        self._phases: list[Phase] = []
        self._metrics: list[tuple[int, str, int, float]] = []  # (member, name, step, value)
        self._stop = False
        self._started = time.monotonic()
        self._progress_at = 0.0
        self.resumed_from: tuple[int, int] | None = None  # (phase, step) of the checkpoint loaded
        self._progress = [progress_path(Path(a)) for a in artifacts]
        self._saved: dict[str, Any] | None = self._load()
        if self._saved is not None:
            self.resumed_from = (int(self._saved["phase"]), int(self._saved["step"]))
            for member, name, step, value in self._saved["metrics"]:
                self._record(int(member), str(name), int(step), float(value))

    # metrics
    def sink(self, member: int) -> MetricSink:
        def on_metric(name: str, step: int, value: float) -> None:
            self._record(member, name, step, value)

        return on_metric

    def _record(self, member: int, name: str, step: int, value: float) -> None:
        self._metrics.append((member, name, int(step), float(value)))
        self._sinks[member](name, step, value)

    # loops
    def phase(self, objects: Sequence[Any]) -> Phase:
        p = Phase(self, len(self._phases), objects)
        self._phases.append(p)
        return p

    def _load(self) -> dict[str, Any] | None:
        if self.path is None or not self.path.is_file():
            return None
        try:
            ckpt = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception:  # a torn or foreign file: start afresh (it is overwritten at the first save)
            return None
        if not isinstance(ckpt, dict) or ckpt.get("format") != RESUME_FORMAT or ckpt.get("identity") != self.identity:
            return None
        return ckpt

    def _resume(self, phase: Phase, steps: int) -> tuple[int, dict[str, float]]:
        saved = self._saved
        if saved is None or int(saved["phase"]) < phase.index:
            return 0, {}
        for obj, state in zip(phase.objects, saved["phases"][phase.index], strict=True):
            restore(obj, state)
        self._restore_stage_state(saved)
        if int(saved["phase"]) > phase.index:  # this loop had finished before the checkpoint
            return steps, dict(saved["last"][phase.index])
        return int(saved["step"]), dict(saved["last"][phase.index])

    def _restore_stage_state(self, saved: dict[str, Any]) -> None:
        torch.set_rng_state(saved["torch_rng"])
        for obj, state in zip(self.stage_state, saved["stage"], strict=True):
            restore(obj, state)

    def _after(self, phase: Phase, step: int, steps: int, last: dict[str, float]) -> None:
        phase.last = dict(last)
        if self._stop:
            self.save(phase, step)
            raise StageInterrupted(step)
        now = time.monotonic()
        due = (self.every > 0 and step % self.every == 0) or (self.every_s > 0 and now - self._saved_at >= self.every_s)
        if due and step < steps:
            self.save(phase, step)
        if now - self._progress_at >= 10.0 or step == steps:
            self._progress_at = now
            self._write_progress(phase, step, steps)

    def save(self, phase: Phase, step: int) -> None:
        """Write the checkpoint after ``step`` of ``phase`` (atomically: a reader sees the old one or this)."""
        if self.path is None:
            return
        ckpt = {
            "format": RESUME_FORMAT,
            "identity": self.identity,
            "phase": phase.index,
            "step": step,
            "phases": [[capture(o) for o in p.objects] for p in self._phases],
            "last": [dict(p.last) for p in self._phases],
            "stage": [capture(o) for o in self.stage_state],
            "torch_rng": torch.get_rng_state(),
            "metrics": list(self._metrics),
        }
        write_atomic(self.path, lambda fh: torch.save(ckpt, fh))
        self._saved_at = time.monotonic()

    def _write_progress(self, phase: Phase, step: int, steps: int) -> None:
        elapsed = time.monotonic() - self._started
        done_here = step - (self.resumed_from[1] if self.resumed_from and self.resumed_from[0] == phase.index else 0)
        rate = done_here / elapsed if elapsed > 0 and done_here > 0 else None
        progress = {
            "loop": phase.index + 1,
            "step": step,
            "steps": steps,
            "steps_per_s": rate,
            "eta_s": (steps - step) / rate if rate else None,
            "resumed_at": None if self.resumed_from is None else list(self.resumed_from),
            "updated": time.time(),
        }
        for p in self._progress:
            write_json_atomic(p, progress)

    def finish(self) -> None:
        """The artifact is written: the checkpoint and the progress file are scratch now."""
        for p in [self.path, *self._progress]:
            if p is None:
                continue
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    @contextlib.contextmanager
    def on_sigterm(self) -> Iterator[None]:
        """While the stage trains: SIGTERM makes the running loop save and stop at its next step
        boundary. Only the main thread can handle signals; elsewhere the periodic checkpoints are
        what a kill leaves."""
        if self.path is None or threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: Any) -> None:
            self._stop = True

        previous = signal.signal(signal.SIGTERM, handler)
        try:
            yield
        finally:
            signal.signal(signal.SIGTERM, previous)
