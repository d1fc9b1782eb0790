"""`make bench`'s runner at a tiny size: every measurement runs (or is reported missing) and
bench/results.json carries the headline figures, the targets and the machine.

env_bench and ray_bench are left out of the tiny run (--skip): at their smallest they take
about 30 s each here (highway-env episodes; a Ray start), past this file's 60 s budget; so is
compile_bench (inductor compiles for about 40 s whatever the size), and critic_kernel_bench
(about 15 s; tests/bench/test_critic_kernel_bench.py runs it alone). The runner treats them
like the others, and the full `make bench` runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# bench/ is scripts beside the packages, not an installed package
sys.path.insert(0, str(ROOT))

from bench.cql_compare import d3rlpy_python  # noqa: E402
from bench.run import HEADLINE, MEASUREMENTS, TARGETS, Measurement, judge, run_measurement  # noqa: E402

SKIPPED = ("env_bench", "ray_bench", "compile_bench", "critic_kernel_bench")


def test_small_run_writes_results(tmp_path: Path) -> None:
    out = tmp_path / "results.json"
    proc = subprocess.run(
        [sys.executable, "-m", "bench.run", "--small", "--skip", ",".join(SKIPPED), "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,  # a hang guard, not a speed check: about 100 s here with a study on both cores
    )
    print(proc.stdout[-4000:])
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(out.read_text())
    for key, _, _ in HEADLINE:
        assert key in results
    machine = results["machine"]
    assert machine["cores"] >= 1 and machine["torch_version"] and machine["date_utc"]
    assert {m.name for m in MEASUREMENTS} == set(results["measurements"])
    for name, entry in results["measurements"].items():
        if name in SKIPPED:
            assert entry["status"] == "skipped"
            continue
        script_exists = (ROOT / "bench" / f"{name}.py").exists()
        # a script that exists must run at the tiny size; a missing one is reported, not fatal
        assert entry["status"] == ("ok" if script_exists else "not available"), (name, entry)
    cql = results["measurements"]["cql_compare"]["result"]
    assert cql["hidden"] == "2x256" and cql["batch_size"] == 256 and cql["higoc_fp32_steps_per_s"] > 0
    # bf16 only where the CPU computes it natively; elsewhere the result says why not
    native_bf16 = cql["cpu"] in ("amx", "avx512-bf16")
    assert (cql.get("higoc_bf16_steps_per_s", 0) > 0) == native_bf16
    assert cql["cql_dtype"] == ("bfloat16" if native_bf16 else "float32")
    if not native_bf16:
        assert "no native bf16" in cql["bf16"]
    # which critic path the bf16 figure ran, and where the AMX kernel runs, the other path too
    if cql["critic_kernel"].startswith("higoc/kernels/amx.c"):
        assert cql["higoc_onednn_bf16_steps_per_s"] > 0
    else:
        assert cql["critic_kernel"].startswith("oneDNN") and "higoc_onednn_bf16_steps_per_s" not in cql
    if d3rlpy_python() is None:
        # the tiny run does not build d3rlpy's venv (the full `make bench` does): it must say so
        assert "not available" in cql["d3rlpy"] and "d3rlpy" in proc.stdout
        print("NOTE: d3rlpy venv absent; the tiny run measured our side only")
    else:
        assert cql["d3rlpy_cql_steps_per_s"] > 0
        assert results["d3rlpy_cql_steps_per_s"] == cql["d3rlpy_cql_steps_per_s"]
    assert [row["figure"] for row in results["targets"]] == [t.figure for t in TARGETS]
    assert "targets:" in proc.stdout


def test_missing_script_is_reported_not_raised() -> None:
    entry = run_measurement(Measurement("no_such_bench", "nothing", (), (), 5.0), small=True)
    assert entry["status"] == "not available" and "no_such_bench" in entry["reason"]


def test_judge_ratios_and_verdicts() -> None:
    measurements = {
        "cql_compare": {"status": "ok", "result": {"cql_speedup_vs_d3rlpy": 6.0}},
        "algo_bench": {"status": "ok", "result": {"cem_ms_h7": 12.5}},
        "ray_bench": {"status": "not available"},
    }
    rows = {r["figure"]: r for r in judge(measurements)}
    assert rows["cql_speedup_vs_d3rlpy"]["met"] is True and rows["cql_speedup_vs_d3rlpy"]["ratio"] == 1.2
    assert rows["cem_ms_h7"]["met"] is False and rows["cem_ms_h7"]["ratio"] == 1.25
    assert rows["ray_2_vs_1_workers"]["value"] is None and "not available" in rows["ray_2_vs_1_workers"]["note"]


def test_env_bench_figures_are_derived_for_the_targets() -> None:
    from bench.run import derive

    result = {
        "tasks": {"roundabout": {"overhead_pct": 3.0}, "pointmaze-large": {"overhead_pct": 7.5}},
        "behaviour": {"roundabout": {"speedup": 6.123}, "intersection": {"speedup": 4.5}},
        "evaluation": {"episodes": 3, "higoc": {"overhead_pct": 150.04}, "bc": {"overhead_pct": 31.0}},
        "collect_roundabout": {"seconds": 12.34, "episodes": 5},
    }
    derive("env_bench", result)
    assert result["wrapper_overhead_max_pct"] == 7.5
    assert result["roundabout_expert_speedup"] == 6.12 and result["intersection_expert_speedup"] == 4.5
    assert result["eval_overhead_higoc_pct"] == 150.0 and result["eval_overhead_bc_pct"] == 31.0
    assert result["collect_roundabout_s"] == 12.3
    env_targets = {t.figure for t in TARGETS if t.source == "env_bench"}
    assert env_targets <= set(result) | {"env_wrapper_overhead_pct"}
