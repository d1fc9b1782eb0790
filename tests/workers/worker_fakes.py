"""Fast stand-ins of the science for dispatcher tests: a Pipeline whose stages sleep, fail,
report their pid or hang, as the config's label asks. Pickled by value into Ray workers."""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import ray.cloudpickle

from higoc.errors import Diverged

# Ray workers cannot import this test file; ship its code with each task instead.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class FakePipeline:
    """Each stage sleeps `delay_s` and writes a small JSON artifact.

    Labels steer a run: "raise" (the policy stage raises), "diverge" (it raises Diverged),
    "hang" (the policy stage sleeps
    until cancelled), "crash-once" (the policy stage writes its pid to `marker_dir` and
    sleeps on its first try, so a test can kill -9 the worker; a retry finds the pid file
    and goes on).
    """

    def __init__(self, marker_dir: str, delay_s: float = 0.2) -> None:
        self.marker_dir = marker_dir
        self.delay_s = delay_s

    def prepare(self) -> None:
        pass

    def build(
        self,
        kind: str,
        cfg: dict[str, Any],
        out_path: str,
        inputs: dict[str, str | None],
        on_metric: Callable[[str, int, float], None],
    ) -> dict[str, Any]:
        label = cfg.get("label", "")
        marker = Path(self.marker_dir)
        marker.mkdir(parents=True, exist_ok=True)
        # one line per build, so tests count what was built (appends are atomic this small)
        with open(marker / "builds.log", "a", encoding="utf-8") as f:
            f.write(f"{kind} {Path(out_path).stem} {os.getpid()} {os.getppid()}\n")
        for name, path in inputs.items():
            if path is not None and not Path(path).exists():
                raise FileNotFoundError(f"input {name} missing at {path}")
        if kind == "policy":
            if label == "raise":
                raise RuntimeError(f"planned failure in the policy stage (seed {cfg['seed']})")
            if label == "diverge":
                raise Diverged(17)
            if label == "hang":
                (marker / f"hang-{cfg['seed']}.pid").write_text(str(os.getpid()))
                time.sleep(600)
            if label == "crash-once":
                pid_file = marker / f"crash-{cfg['seed']}.pid"
                if not pid_file.exists():
                    pid_file.write_text(str(os.getpid()))
                    time.sleep(600)
        time.sleep(self.delay_s)
        for step in (0, 10, 20):
            on_metric(f"{'critic' if kind == 'policy' else kind}/loss", step, 1.0 / (step + 1))
        if kind == "evaluation":
            # what it read, so a test sees which artifact each named input was
            (marker / f"inputs-{Path(out_path).stem}.json").write_text(json.dumps(inputs))
            returns = [float(cfg["seed"]), float(cfg["seed"]) + 2.0]
            result = {
                "normalized_score": 10.0 * cfg["seed"] + (cfg.get("horizon") or 0),
                "mean_return": sum(returns) / 2,
                "collision_rate": 0.5,
                "success_rate": 0.0,
                "episodes": 2,
                "returns": returns,
            }
            Path(out_path).write_text(json.dumps({"result": result}))
            return {"result": result}
        Path(out_path).write_text(json.dumps({"kind": kind, "pid": os.getpid()}))
        return {}

    def check(self, kind: str, path: str) -> None:
        data = json.loads(Path(path).read_text())  # raises on a corrupt file
        if kind != "evaluation" and data.get("kind") != kind:
            raise ValueError(f"{path}: not a {kind} artifact")


def fake_pipeline() -> FakePipeline:
    """For `higoc dispatcher --pipeline worker_fakes:fake_pipeline` in subprocess tests."""
    return FakePipeline(os.environ["HIGOC_FAKE_MARKERS"], float(os.environ.get("HIGOC_FAKE_DELAY", "0.3")))


def worker_pid() -> int:
    """A Ray task body that tells which process ran it."""
    return os.getpid()


class BatchingFakePipeline(FakePipeline):
    """FakePipeline that also trains policy stages in batches (workers.tasks.BatchPipeline):
    each batch logs "policy-batch <members> <pid>" to builds.log, then builds its members one
    by one as FakePipeline.build does; a member's failure ("raise", "diverge") is its own."""

    def build_policies(
        self,
        cfgs: list[dict[str, Any]],
        out_paths: list[str],
        inputs: list[dict[str, str | None]],
        on_metrics: list[Callable[[str, int, float], None]],
    ) -> list[BaseException | None]:
        marker = Path(self.marker_dir)
        marker.mkdir(parents=True, exist_ok=True)
        with open(marker / "builds.log", "a", encoding="utf-8") as f:
            f.write(f"policy-batch {len(cfgs)} {os.getpid()} {os.getppid()}\n")
        outcomes: list[BaseException | None] = []
        for cfg, out, inp, sink in zip(cfgs, out_paths, inputs, on_metrics, strict=True):
            try:
                self.build("policy", cfg, out, inp, sink)
                outcomes.append(None)
            except Exception as exc:
                outcomes.append(exc)
        return outcomes
