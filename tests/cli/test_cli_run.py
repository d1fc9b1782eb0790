"""`higoc run` on a smoke config prints the result as one JSON object on its last line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "workers.cli", "run", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_higoc_run_prints_the_json_result(tmp_path: Path) -> None:
    cfg = tmp_path / "smoke.yaml"
    cfg.write_text(yaml.safe_dump({"task": "roundabout", "algo": "higoc", "preset": "smoke"}))
    proc = _run(
        [
            str(cfg),
            "--set",
            "policy.steps=10",
            "--set",
            "evaluation.episodes=1",
            "--set",
            "goal_model=vae",
            "--no-progress",
        ],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    last = proc.stdout.strip().splitlines()[-1]
    result = json.loads(last)
    assert set(result) == {"normalized_score", "collision_rate", "success_rate", "mean_return", "episodes"}
    assert result["episodes"] == 1 and 0.0 <= result["collision_rate"] <= 1.0
    # default work dir: ./var/runs/<config_hash>, holding every stage's artifact
    runs = list((tmp_path / "var" / "runs").iterdir())
    assert len(runs) == 1
    kinds = sorted(p.name.split("-")[0] for p in runs[0].iterdir() if p.name != "metrics.jsonl")
    assert kinds == ["dataset", "evaluation", "goal_model", "policy"]


def test_higoc_run_names_the_bad_field(tmp_path: Path) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"task": "roundabout", "preset": "smoke"}))
    proc = _run([str(cfg), "--set", "policy.steps=-5"], tmp_path)
    assert proc.returncode == 2
    assert "policy.steps" in proc.stderr and "greater than or equal to 1" in proc.stderr
    proc = _run([str(cfg), "--set", "beta"], tmp_path)
    assert proc.returncode == 2 and "field=value" in proc.stderr
    proc = _run([str(tmp_path / "missing.yaml")], tmp_path)
    assert proc.returncode == 2 and "no such file" in proc.stderr
