"""The algorithm benchmark runs at a tiny size and reports every figure (speed is not asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_algo_bench_small_runs() -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "bench.algo_bench", "--small"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in (
        "cql_fp32_steps_per_s",
        "cql_bf16_steps_per_s",
        "higoc_fp32_steps_per_s",
        "iris_fp32_steps_per_s",
        "cem_ms_h1",
        "cem_ms_h3",
        "cem_ms_h5",
        "cem_ms_h7",
        "cem_ms_h7_reference",
        "cem_ms_h7_reference_bf16",
    ):
        assert out[key] > 0, key
