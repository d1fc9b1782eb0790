"""The fp32 critic kernel's benchmark runs at a tiny size, labels its CPU and reports kernel and
reference side by side (speed is not asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from higoc import kernels

REPO = Path(__file__).resolve().parents[2]


def test_critic_kernel_bench_small_runs() -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "bench.critic_kernel_bench", "--small"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["cpu_kind"] == kernels.cpu_kind()
    assert out["fma_peak_gflops"] > 0
    for learner in ("cql_2x32_alone", "cql_2x32_stacked2", "iris_2x32_alone", "iris_2x32_stacked2"):
        assert out[f"{learner}_kernel"] > 0 and out[f"{learner}_reference"] > 0, learner
        assert out[f"{learner}_speedup"] > 0
