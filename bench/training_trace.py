"""What a policy's training did, step by step, next to its learning curve: the logged training
metrics of every run of a sweep (each policy artifact's `.metrics.json`), averaged over seeds
per cell.

    .venv/bin/python -m bench.training_trace --sweep 7 --artifacts var/study/artifacts
        [--url http://127.0.0.1:8000] [--where algo=higoc --where horizon=3]
        [--metrics actor/alpha actor/entropy critic/q_data curve/normalized_score]
        [--every 2000]

A cell is (task, quality, label); runs that share a policy (different horizons of one HiGoC
policy) count once per policy. Prints one Markdown table per metric: a row per cell, a
column per logged step (every ``--every``), mean over the cell's policies; then, per cell,
how the learning curve's last two points differ from its first two.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.study_report import _field, fetch_runs

DEFAULT_METRICS = (
    "curve/normalized_score",
    "actor/alpha",
    "actor/entropy",
    "actor/q",
    "critic/q_data",
    "critic/cql_gap",
)


def policy_traces(url: str, sweep: int, artifacts: Path, where: dict[str, str]) -> dict[tuple, list[dict]]:
    """Per cell, each distinct policy's metrics as {metric: {step: value}}, over the sweep's
    succeeded runs that match ``where`` (fields as `bench.study_report`'s claim filters)."""
    cells: dict[tuple, dict[str, dict]] = defaultdict(dict)
    with httpx.Client(base_url=url.rstrip("/") + "/api/v1", timeout=60) as client:
        runs = fetch_runs(client, [sweep])
    for run in runs:
        if not all(str(_field(run, k)) == v for k, v in where.items()):
            continue
        key = next((a["key"] for a in run["artifacts"] if a["kind"] == "policy"), None)
        if key is None:
            continue
        cell = (run["task"], run["quality"], run["label"])
        if key not in cells[cell]:
            cells[cell][key] = _read(artifacts / "policy", key)
    return {cell: list(by_key.values()) for cell, by_key in sorted(cells.items())}


def _read(root: Path, key: str) -> dict[str, dict[int, float]]:
    path = next(root.glob(f"{key}*.metrics.json"))
    out: dict[str, dict[int, float]] = defaultdict(dict)
    for name, step, value in json.loads(path.read_text()):
        out[name][int(step)] = float(value)
    return out


def tables(traces: dict[tuple, list[dict]], metrics: list[str], every: int) -> str:
    lines: list[str] = []
    for metric in metrics:
        steps = sorted({s for runs in traces.values() for r in runs for s in r.get(metric, {}) if s % every == 0})
        if not steps:
            continue
        lines += [f"\n{metric} (mean over policies)\n", "| cell | n | " + " | ".join(map(str, steps)) + " |"]
        lines.append("|---|---:|" + "---:|" * len(steps))
        for cell, runs in traces.items():
            row = []
            for s in steps:
                vals = [r[metric][s] for r in runs if s in r.get(metric, {})]
                row.append(f"{np.mean(vals):.2f}" if vals else "")
            lines.append(f"| {' '.join(map(str, cell))} | {len(runs)} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def curve_change(traces: dict[tuple, list[dict]], metric: str = "curve/normalized_score") -> str:
    """Per cell, the learning curve's last two points against its first two, per policy: does
    the score rise or fall with training? Mean and standard error over the cell's policies."""
    lines = [
        f"\n{metric}: mean of the last two points - mean of the first two, per policy\n",
        "| cell | n | early | late | late - early | per policy | SE |",
        "|---|---:|---:|---:|---:|---|---:|",
    ]
    for cell, runs in traces.items():
        curves = [r[metric] for r in runs if len(r.get(metric, {})) >= 4]
        if not curves:
            continue
        early = np.array([np.mean([c[s] for s in sorted(c)[:2]]) for c in curves])
        late = np.array([np.mean([c[s] for s in sorted(c)[-2:]]) for c in curves])
        d = late - early
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        per = ", ".join(f"{x:+.0f}" for x in d)
        lines.append(
            f"| {' '.join(map(str, cell))} | {len(d)} | {early.mean():.1f} | {late.mean():.1f} | "
            f"{d.mean():+.1f} | {per} | {se:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sweep", type=int, required=True)
    p.add_argument("--artifacts", type=Path, required=True)
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--where", action="append", default=[], help="field=value: a run field or a dotted config path")
    p.add_argument("--metrics", nargs="+", default=list(DEFAULT_METRICS))
    p.add_argument("--every", type=int, default=2000)
    args = p.parse_args(argv)
    where: dict[str, Any] = dict(w.split("=", 1) for w in args.where)
    traces = policy_traces(args.url, args.sweep, args.artifacts, where)
    print(tables(traces, args.metrics, args.every))
    print(curve_change(traces))


if __name__ == "__main__":
    main()
