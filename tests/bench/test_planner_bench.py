"""The fp32 planner's benchmark on a trained run's networks (--trained): it loads a HiGoC run's
policy, goal model and dataset as the pipeline wrote them, plans from the data's states and
reports the actor's measured relu density beside the three ways' times (speed is not asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from higoc import pipeline
from higoc.artifacts import local_artifact_path
from higoc.config import ExperimentConfig

REPO = Path(__file__).resolve().parents[2]


def test_planner_bench_plans_with_a_trained_runs_networks(tmp_path: Path) -> None:
    cfg = ExperimentConfig(task="pointmaze-umaze", algo="higoc", preset="smoke", goal_period=4, horizon=3, seed=0)
    pipeline.run_local(cfg, tmp_path, progress=False)
    keys = cfg.stage_keys()
    files = [local_artifact_path(tmp_path, kind, keys[kind]) for kind in ("policy", "goal_model", "dataset")]
    assert all(f.is_file() for f in files), files
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "bench.planner_bench", "--small", "--kind", "maze", "--trained", *map(str, files)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["trained"] == [str(f) for f in files]
    assert 0.0 < out["actor_layer1_density"] <= 1.0
    for h in (1, 3):
        for way in ("reference", "torch", "kernel"):
            assert out[f"trained_maze_h{h}_{way}_cpu_ms"] > 0, (h, way)
    # a policy artifact of a learner without CQL networks is refused with its algo named
    bc = ExperimentConfig(task="pointmaze-umaze", algo="bc", preset="smoke", seed=0)
    pipeline.run_local(bc, tmp_path / "bc", progress=False)
    bc_policy = local_artifact_path(tmp_path / "bc", "policy", bc.stage_keys()["policy"])
    refused = subprocess.run(
        [sys.executable, "-m", "bench.planner_bench", "--small", "--trained", str(bc_policy), *map(str, files[1:])],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert refused.returncode != 0 and "holds no CQL networks (algo 'bc')" in refused.stderr
