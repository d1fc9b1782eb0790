"""`higoc run` on a smoke config prints the result as one JSON object on its last line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]


def _run(args: list[str], cwd: Path, omp: str | None = "1") -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env["PYTHONPATH"] = str(REPO)
    if omp is not None:
        env["OMP_NUM_THREADS"] = omp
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


def test_higoc_run_uses_one_torch_thread_unless_told(tmp_path: Path) -> None:
    """Torch's default (a thread per core) is the slow case on a busy machine (BENCHMARKS.md,
    "Threads of higoc run"): `higoc run` takes one thread whatever OMP_NUM_THREADS says, and
    --threads N when given."""
    cfg = tmp_path / "smoke.yaml"
    cfg.write_text(yaml.safe_dump({"task": "roundabout", "algo": "bc", "preset": "smoke"}))
    args = [str(cfg), "--set", "policy.steps=5", "--set", "evaluation.episodes=1", "--no-progress"]
    args += ["--workdir", str(tmp_path / "wd")]
    proc = _run(args, tmp_path, omp="2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "torch threads: 1\n" in proc.stderr
    again = _run([*args, "--threads", "2"], tmp_path, omp=None)  # every stage reused from wd
    assert again.returncode == 0, again.stderr[-2000:]
    assert "torch threads: 2\n" in again.stderr
    assert json.loads(again.stdout.strip().splitlines()[-1]) == json.loads(proc.stdout.strip().splitlines()[-1])
    bad = _run([*args, "--threads", "0"], tmp_path)
    assert bad.returncode == 2 and "--threads" in bad.stderr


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


def _policies(workdir: Path) -> list[Path]:
    return [p for p in workdir.glob("policy-*.pt") if p.name.count(".") == 1]


def test_higoc_run_stopped_by_sigterm_resumes_in_its_workdir(tmp_path: Path) -> None:
    """SIGTERM during the policy stage: `higoc run` saves its checkpoint and says so; the same
    command again resumes it and writes the policy an uninterrupted run writes, with one curve."""
    import signal
    import time

    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"task": "pointmaze-umaze", "algo": "cql", "preset": "smoke"}))
    args = [str(cfg), "--set", "policy.steps=1000", "--set", "evaluation.episodes=1", "--no-progress"]
    whole = _run([*args, "--workdir", str(tmp_path / "whole")], tmp_path)
    assert whole.returncode == 0, whole.stderr[-2000:]

    wd = tmp_path / "stopped"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "workers.cli", "run", *args, "--workdir", str(wd)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 240
    while not list(wd.glob("policy-*.pt.progress.json")):
        assert proc.poll() is None and time.monotonic() < deadline, "the policy stage never started"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err[-2000:]
    assert "the same command with the same --workdir resumes it" in err
    assert list(wd.glob("policy-*.pt.resume.pt")) and not _policies(wd)

    again = _run([*args, "--workdir", str(wd)], tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stdout.strip().splitlines()[-1] == whole.stdout.strip().splitlines()[-1]
    (a,) = _policies(tmp_path / "whole")
    (b,) = _policies(wd)
    assert a.read_bytes() == b.read_bytes()
    lines = [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]
    ref = [json.loads(x) for x in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    assert [x for x in lines if x["stage"] == "policy"] == [x for x in ref if x["stage"] == "policy"]


def test_higoc_run_on_an_antmaze_trains_its_ant_and_scores_by_d4rls_references(tmp_path: Path) -> None:
    """An antmaze run end to end at the smoke preset: the ant's SAC run (600 env steps, an ant that
    cannot walk yet), play data on its waypoints, HiGoC, and an evaluation whose NS is 100 x its
    success rate (D4RL's references 0 and 1)."""
    cfg = tmp_path / "ant.yaml"
    values = {"task": "antmaze-umaze", "algo": "higoc", "preset": "smoke", "data": {"behaviour": "play", "episodes": 1}}
    cfg.write_text(yaml.safe_dump(values))
    proc = _run(
        [str(cfg), "--set", "evaluation.episodes=1", "--workdir", str(tmp_path / "w"), "--no-progress"], tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 1 and result["normalized_score"] == 100.0 * result["success_rate"]
    assert result["mean_return"] == result["success_rate"]  # 1 at the goal, the episode ends there
    runs = sorted(p.name for p in (tmp_path / "w" / "behaviour").iterdir() if p.suffix == ".pt")
    from higoc.config import ExperimentConfig

    key = ExperimentConfig.model_validate(values).behaviour_key()
    assert runs == [f"{key}.packed.pt", f"{key}.pt"]  # the ant, by its key, and its packed copy
