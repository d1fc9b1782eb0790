"""`make bench`: every benchmark of the project in one run, each figure beside its target.

    .venv/bin/python -m bench.run [--small] [--only NAME,...] [--out bench/results.json]

Each measurement is a script under bench/ with main(argv), a --small flag and one JSON object
on its last line of output. They run one after another as subprocesses (so each sets its own
torch threads and a crash in one does not take down the rest), and the results land in
bench/results.json with the machine they ran on and the load around each. A script that is
not there gives a "not available" entry, not a crash; a full run builds what it needs
(d3rlpy's own virtualenv under var/, for the CQL comparison).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "bench" / "results.json"


@dataclass(frozen=True)
class Measurement:
    name: str  # module bench.<name>
    what: str
    full_args: tuple[str, ...]  # a full run's arguments (threads are set explicitly here)
    small_args: tuple[str, ...]  # with --small (which is always passed then)
    timeout_s: float  # for a full run; --small runs get SMALL_TIMEOUT_S


@dataclass(frozen=True)
class Target:
    figure: str
    source: str  # measurement name
    keys: tuple[str, ...]  # the first key present in that measurement's JSON is the figure
    op: str  # ">=" or "<="
    bound: float
    unit: str
    why: str


SMALL_TIMEOUT_S = 120.0

MEASUREMENTS: tuple[Measurement, ...] = (
    Measurement(
        "env_bench",
        "env steps/s bare and through our Task, highway-env's observation code against "
        "higoc.envs.highway_fast's; under the expert; evaluation against the bare simulator; collection time",
        (),
        (),
        900.0,
    ),
    Measurement("service_bench", "sweep acceptance over HTTP and ablation table time (service)", (), (), 120.0),
    Measurement(
        "dashboard_bench",
        "the dashboard's sweep page over a 5,000-run sweep: its HTML, each JSON request "
        "it makes on load, and the page in headless chromium until table and charts are drawn (issue 13)",
        ("--browser",),
        (),
        300.0,
    ),
    Measurement(
        "algo_bench",
        "gradient steps/s per algo, CEM plan latency at H = 1, 3, 5, 7 (issue 4), 1 thread",
        ("--threads", "1"),
        ("--threads", "1"),
        180.0,
    ),
    Measurement(
        "planner_bench",
        "the CEM planner in fp32: ms per plan at H = 1, 3, 5, 7, driving and maze shapes, the readable "
        "objective, the fused torch objective and higoc/kernels/planner_fp32.c side by side, 1 thread (issue 32)",
        (),
        (),
        600.0,
    ),
    Measurement(
        "batched_bench",
        "seeds trained together: per-policy steps/s at 2, 3, 5, 10 members over one at a time, "
        "CQL, HiGoC, IRIS, BC, IQL at 2x128 and 3x256, fp32, 1 thread (issue 26)",
        ("--threads", "1", "--seconds", "3"),
        ("--threads", "1"),
        900.0,
    ),
    Measurement(
        "fma_peak",
        "the core's fp32 FMA peak on one thread (register-only FMA chains, best of many short runs)",
        (),
        (),
        120.0,
    ),
    Measurement(
        "critic_kernel_bench",
        "the fp32 critic kernel (higoc/kernels/critic_fp32.c) against the PyTorch path: the critic "
        "alone as a share of the FMA peak, CQL/HiGoC/IRIS update steps/s at 2x128 and 3x256, alone "
        "and 5 stacked, 1 thread (issue 32)",
        (),
        (),
        1500.0,
    ),
    Measurement(
        "compile_bench",
        "torch.compile (inductor) over the CQL critic loss and backward against eager, with and "
        "without the fast many-action critic, 1 thread (issue 26)",
        ("--threads", "1"),
        ("--threads", "1"),
        600.0,
    ),
    # the tiny run uses one thread: it checks the script, and 2 threads on busy cores crawl
    Measurement(
        "cql_compare",
        "our CQL vs d3rlpy 2.8.1 at d3rlpy's defaults, 2 threads, one script run (issue 6)",
        ("--threads", "2", "--build-d3rlpy", "--seconds", "6"),
        ("--threads", "1"),
        300.0,
    ),
    Measurement(
        "ray_bench",
        "sweep throughput with 2 Ray workers vs 1 on equal runs, phases 1, 2, 2, 1 (issue 5); one "
        "cell's 5 seeds at the standard CQL sizes, 1,000 steps, trained in batches vs alone (issue 26)",
        ("--cell",),
        ("--runs", "2", "--steps", "20"),
        1500.0,
    ),
    Measurement(
        "soak",
        "8 claimers over 500 runs (SQLite, PostgreSQL), 20 kill -9s of a dispatcher mid-sweep, "
        "1,000+ generated and hostile requests (issue 14), the run media routes over links, races "
        "and odd files, and 12 slow clients (issue 35)",
        (),
        # the tiny run leaves out the kill trials (a Ray start and 3 sweeps: ~60 s)
        ("--parts", "claimers,requests"),
        1200.0,
    ),
)

TARGETS: tuple[Target, ...] = (
    Target(
        "fp32_critic_kernel_cql_2x128",
        "critic_kernel_bench",
        ("cql_2x128_alone_speedup",),
        ">=",
        2.0,
        "x",
        "fp32 CQL update steps/s with the C critic kernel over the PyTorch path (2x128, one thread)",
    ),
    Target(
        "batched_policies_per_hour_m5",
        "batched_bench",
        ("cql_2x128_fp32_m5_speedup",),
        ">=",
        3.0,
        "x",
        "CQL policies an hour of one core trains, 5 seeds stacked over one at a time (2x128, fp32)",
    ),
    Target(
        "dashboard_sweep_page_s",
        "dashboard_bench",
        ("html_s",),
        "<=",
        1.0,
        "s",
        "the sweep page answers under a 5,000-run sweep (its HTML)",
    ),
    Target(
        "dashboard_table_s",
        "dashboard_bench",
        ("table_s",),
        "<=",
        1.0,
        "s",
        "that sweep's ablation table JSON, what the page shows first",
    ),
    Target(
        "cql_speedup_vs_d3rlpy",
        "cql_compare",
        ("cql_speedup_vs_d3rlpy",),
        ">=",
        5.0,
        "x",
        "goal-conditioned CQL steps/s over d3rlpy CQL's at identical sizes",
    ),
    Target(
        "cem_ms_h7",
        "algo_bench",
        ("cem_ms_h7",),
        "<=",
        10.0,
        "ms",
        "one CEM plan, H=7, population 256, 5 iterations, one thread, fp32",
    ),
    Target(
        "cem_fp32_kernel_ms_h7_driving",
        "planner_bench",
        ("driving_h7_kernel_ms",),
        "<=",
        15.0,
        "ms",
        "one fp32 CEM plan through the planner's C kernel, H=7, driving shapes, standard preset, one thread",
    ),
    Target(
        "cem_ms_h7_bf16",
        "algo_bench",
        ("cem_ms_h7_bf16",),
        "<=",
        10.0,
        "ms",
        "the same plan with the planner in bf16 (policy.compute_dtype=bfloat16)",
    ),
    Target(
        "ray_2_vs_1_workers",
        "ray_bench",
        ("ray_2_vs_1_workers", "speedup_2_vs_1", "throughput_ratio"),
        ">=",
        1.8,
        "x",
        "sweep throughput, 2 Ray workers over 1",
    ),
    Target(
        "env_wrapper_overhead_pct",
        "env_bench",
        ("wrapper_overhead_max_pct",),
        "<=",
        10.0,
        "%",
        "our task wrappers' slowdown over the raw env, worst task",
    ),
    Target(
        "roundabout_expert_speedup",
        "env_bench",
        ("roundabout_expert_speedup",),
        ">=",
        2.5,
        "x",
        "roundabout Task end to end under the expert, numpy observation code over highway-env's",
    ),
    Target(
        "intersection_expert_speedup",
        "env_bench",
        ("intersection_expert_speedup",),
        ">=",
        2.5,
        "x",
        "intersection Task end to end under the expert, numpy observation code over highway-env's",
    ),
    Target(
        "eval_overhead_bc_pct",
        "env_bench",
        ("eval_overhead_bc_pct",),
        "<=",
        20.0,
        "%",
        "roundabout evaluation of a flat (BC) agent over the bare simulator's time, same episodes",
    ),
    Target(
        "eval_overhead_higoc_pct",
        "env_bench",
        ("eval_overhead_higoc_pct",),
        "<=",
        20.0,
        "%",
        "roundabout evaluation of HiGoC (H = 3, N = 4, CEM 256 x 5) over the bare simulator's time",
    ),
    Target(
        "soak_runs_claimed_twice",
        "soak",
        ("runs_claimed_twice",),
        "<=",
        0,
        "runs",
        "concurrent claimer processes, SQLite and PostgreSQL together",
    ),
    Target(
        "soak_runs_lost",
        "soak",
        ("runs_lost",),
        "<=",
        0,
        "runs",
        "dispatcher kill -9s mid-sweep: runs that did not end succeeded",
    ),
    Target(
        "soak_results_duplicated",
        "soak",
        ("results_duplicated",),
        "<=",
        0,
        "runs",
        "dispatcher kill -9s mid-sweep: runs with more than one result",
    ),
    Target(
        "soak_5xx",
        "soak",
        ("status_5xx",),
        "<=",
        0,
        "responses",
        "generated (schemathesis) and hostile requests answered 5xx",
    ),
    Target(
        "soak_media_outside_served",
        "soak",
        ("media_outside_served",),
        "<=",
        0,
        "responses",
        "run media answers carrying a file from outside the artifact root (links, a swap race; issue 35)",
    ),
    Target(
        "soak_slow_clients_not_cut",
        "soak",
        ("slow_clients_not_cut",),
        "<=",
        0,
        "connections",
        "slow-header and slow-body connections still open 3 s past the API's request bound (issue 35)",
    ),
)

# headline figures copied to the top level of results.json: (key there, source, keys in source)
HEADLINE: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("dashboard_page_requests_s", "dashboard_bench", ("page_requests_s",)),
    ("cql_steps_per_s", "cql_compare", ("cql_steps_per_s",)),
    ("d3rlpy_cql_steps_per_s", "cql_compare", ("d3rlpy_cql_steps_per_s",)),
    ("cql_speedup_vs_d3rlpy", "cql_compare", ("cql_speedup_vs_d3rlpy",)),
    ("cql_speedup_vs_d3rlpy_cpu", "cql_compare", ("cql_speedup_vs_d3rlpy_cpu",)),
    ("cem_ms_h7_bf16", "algo_bench", ("cem_ms_h7_bf16",)),
    ("cem_ms_h7", "algo_bench", ("cem_ms_h7",)),
    ("ray_2_vs_1_workers", "ray_bench", ("ray_2_vs_1_workers", "speedup_2_vs_1", "throughput_ratio")),
    ("env_wrapper_overhead_max_pct", "env_bench", ("wrapper_overhead_max_pct",)),
    ("collect_roundabout_s", "env_bench", ("collect_roundabout_s",)),
    ("roundabout_expert_speedup", "env_bench", ("roundabout_expert_speedup",)),
    ("intersection_expert_speedup", "env_bench", ("intersection_expert_speedup",)),
)


def derive(name: str, result: dict[str, Any]) -> None:
    """Figures the runner reads out of a script's nested JSON, added beside it (named here)."""
    if name == "env_bench":
        tasks = result.get("tasks") or {}
        overheads = [t["overhead_pct"] for t in tasks.values() if isinstance(t, dict) and "overhead_pct" in t]
        if overheads:
            result["wrapper_overhead_max_pct"] = round(max(overheads), 2)
        for name_, b in (result.get("behaviour") or {}).items():
            if isinstance(b, dict) and "speedup" in b:
                result[f"{name_}_expert_speedup"] = round(float(b["speedup"]), 2)
        for algo, e in (result.get("evaluation") or {}).items():
            if isinstance(e, dict) and "overhead_pct" in e:
                result[f"eval_overhead_{algo}_pct"] = round(float(e["overhead_pct"]), 1)
        collect = result.get("collect_roundabout") or {}
        if "seconds" in collect:
            result["collect_roundabout_s"] = round(float(collect["seconds"]), 1)
            result["collect_roundabout_episodes"] = collect.get("episodes")
    if name == "soak":
        claimers = [v for k, v in result.items() if k.startswith("claimers_") and isinstance(v, dict)]
        if claimers:
            result["runs_claimed_twice"] = sum(c["claimed_twice"] + c["never_claimed"] for c in claimers)
        kills = result.get("kills") or {}
        for key in ("runs_lost", "results_duplicated"):
            if key in kills:
                result[key] = kills[key]
        if "status_5xx" in (result.get("requests") or {}):
            result["status_5xx"] = result["requests"]["status_5xx"]
        media = (result.get("requests") or {}).get("media") or {}
        if "outside_served" in media:
            result["media_outside_served"] = media["outside_served"]
        slow = (result.get("requests") or {}).get("slow_clients") or {}
        if "cut_in_time" in slow:
            result["slow_clients_not_cut"] = slow["connections"] - slow["cut_in_time"]


def machine_info() -> dict[str, Any]:
    model, flags = "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model == "unknown":
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    info: dict[str, Any] = {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "avx512f": "avx512f" in flags,
        "amx_bf16": "amx_bf16" in flags,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "date_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    try:
        import torch

        info["torch_version"] = torch.__version__
    except ImportError:
        info["torch_version"] = None
    try:
        info["git_commit"] = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        info["git_commit"] = None
    return info


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("SDL_VIDEODRIVER", "dummy")
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _last_json(stdout: str) -> dict[str, Any] | None:
    for line in reversed(stdout.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                value = json.loads(line)
            except json.JSONDecodeError:
                return None
            return value if isinstance(value, dict) else None
    return None


def run_measurement(m: Measurement, small: bool, python: str = sys.executable) -> dict[str, Any]:
    """Run bench/<name>.py as ``python -m bench.<name>``; never raises for the script's failures."""
    script = ROOT / "bench" / f"{m.name}.py"
    entry: dict[str, Any] = {"what": m.what}
    if not script.exists():
        entry.update(status="not available", reason=f"bench/{m.name}.py does not exist")
        return entry
    args = ["--small", *m.small_args] if small else list(m.full_args)
    cmd = [python, "-m", f"bench.{m.name}", *args]
    timeout = SMALL_TIMEOUT_S if small else m.timeout_s
    entry["command"] = " ".join(["python", "-m", f"bench.{m.name}", *args])
    entry["load_before"] = round(os.getloadavg()[0], 2)
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        entry.update(
            status="failed",
            reason=f"timed out after {timeout:.0f} s",
            stderr_tail=_tail(e.stderr),
            wall_s=round(time.perf_counter() - start, 1),
        )
        return entry
    entry["wall_s"] = round(time.perf_counter() - start, 1)
    entry["load_after"] = round(os.getloadavg()[0], 2)
    result = _last_json(proc.stdout)
    if proc.returncode != 0 or result is None:
        why = f"exit code {proc.returncode}" if proc.returncode != 0 else "no JSON object on its last line"
        entry.update(status="failed", reason=why, stderr_tail=_tail(proc.stderr), stdout_tail=_tail(proc.stdout))
        return entry
    derive(m.name, result)
    entry.update(status="ok", result=result)
    return entry


def _tail(text: str | bytes | None, n: int = 2000) -> str:
    if text is None:
        return ""
    if isinstance(text, bytes):
        text = text.decode(errors="replace")
    return text[-n:]


def _lookup(measurements: dict[str, dict[str, Any]], source: str, keys: tuple[str, ...]) -> float | None:
    entry = measurements.get(source, {})
    result = entry.get("result") or {}
    for key in keys:
        value = result.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    return None


def judge(measurements: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Each target with its measured value, ratio (value / bound) and whether it is met."""
    rows = []
    for t in TARGETS:
        value = _lookup(measurements, t.source, t.keys)
        row: dict[str, Any] = {
            "figure": t.figure,
            "target": f"{t.op} {t.bound:g}{t.unit}",
            "why": t.why,
            "value": value,
        }
        if value is None:
            row.update(
                ratio=None,
                met=None,
                note=f"not measured ({t.source}: {measurements.get(t.source, {}).get('status', 'not run')})",
            )
        else:
            row["ratio"] = round(value / t.bound, 3) if t.bound else None
            row["met"] = value >= t.bound if t.op == ">=" else value <= t.bound
        rows.append(row)
    return rows


def _print_entry(name: str, entry: dict[str, Any]) -> None:
    status = entry.get("status")
    if status != "ok":
        print(f"  {name}: {status}: {entry.get('reason', '')}")
        return
    load = f"load {entry.get('load_before')} -> {entry.get('load_after')}"
    print(f"  {name} ({entry['wall_s']} s, {load}): {entry['command']}")
    for key, value in entry["result"].items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            print(f"      {key} = {value}")
        elif isinstance(value, str) and key != "command":
            print(f"      {key}: {value}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="tiny sizes: checks the runner, measures nothing")
    ap.add_argument("--only", default="", help="comma-separated measurement names (default: all)")
    ap.add_argument("--skip", default="", help="comma-separated measurement names to leave out (reported as skipped)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where results.json goes")
    args = ap.parse_args(argv)

    known = {m.name: m for m in MEASUREMENTS}
    names = [n for n in args.only.split(",") if n] or list(known)
    skip = [n for n in args.skip.split(",") if n]
    for flag, given in (("--only", names), ("--skip", skip)):
        unknown = [n for n in given if n not in known]
        if unknown:
            ap.error(f"{flag}: unknown measurement(s) {', '.join(unknown)}; known: {', '.join(known)}")

    started = time.perf_counter()
    machine = machine_info()
    print(
        f"bench on {machine['cpu_model']}, {machine['cores']} cores, torch {machine['torch_version']}, "
        f"{machine['date_utc']}{' (--small: sizes too tiny to mean anything)' if args.small else ''}"
    )
    measurements: dict[str, dict[str, Any]] = {}
    for name in names:
        print(f"-> {name}: {known[name].what}", flush=True)
        if name in skip:
            entry = {"what": known[name].what, "status": "skipped", "reason": "--skip"}
            measurements[name] = entry
            _print_entry(name, entry)
            continue
        entry = run_measurement(known[name], args.small)
        measurements[name] = entry
        _print_entry(name, entry)

    results: dict[str, Any] = {}
    for key, source, keys in HEADLINE:
        results[key] = _lookup(measurements, source, keys)
    targets = judge(measurements)
    results.update(
        small=args.small,
        machine=machine,
        targets=targets,
        measurements=measurements,
        total_wall_s=round(time.perf_counter() - started, 1),
    )

    print("targets:")
    for row in targets:
        if row["value"] is None:
            print(f"  {row['figure']:<24} {row['note']}  (target {row['target']})")
        else:
            verdict = "met" if row["met"] else "MISSED"
            ratio = "-" if row["ratio"] is None else f"{row['ratio']:.2f}"
            print(f"  {row['figure']:<24} {row['value']:>10.3f}  target {row['target']:<8} ratio {ratio}  {verdict}")
    cql = measurements.get("cql_compare", {}).get("result", {})
    if cql and "d3rlpy" in cql:
        print(f"  note: {cql['d3rlpy']}")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(f"wrote {args.out} ({results['total_wall_s']} s)")
    return results


if __name__ == "__main__":
    main()
