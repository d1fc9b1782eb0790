"""The evidence behind docs/results-scripted.md, from a running service: per cell the standard error
over evaluation episodes, the paper's claims as paired per-seed differences with a
hierarchical bootstrap interval (service.compare), and learning curves as PNG pictures.

    .venv/bin/python -m bench.study_report --sweeps 1 2 3 [--url http://127.0.0.1:8000]
        [--figures docs/figures] [--claims examples/sweeps/results-claims.json]

A cell is (task, quality, label, horizon); its episodes' scores are normalized with the
dataset's own references (read from the dataset artifact the run used). A claim is
{"claim": text, "a": {field: value, ...}, "b": {...}}: the cells whose runs match each filter,
paired by seed. Prints Markdown; the last line is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.compare import episode_standard_error, paired_difference

CELL_FIELDS = ("task", "quality", "label", "horizon")

ROOT = Path(__file__).resolve().parent.parent
# the paper's claims, the BC floor, the ablations and the budget check, as pairs of filters
DEFAULT_CLAIMS = ROOT / "examples" / "sweeps" / "results-claims.json"


def _get(client: httpx.Client, path: str, **params: Any) -> Any:
    r = client.get(path, params=params)
    r.raise_for_status()
    return r.json()


def fetch_runs(client: httpx.Client, sweeps: list[int]) -> list[dict[str, Any]]:
    """Every succeeded run of the sweeps, whole (config, result, curve, artifacts)."""
    runs = []
    for sid in sweeps:
        items = _get(client, "/runs", sweep_id=sid, status="succeeded", limit=1000)["items"]
        runs += [_get(client, f"/runs/{r['id']}") for r in items]
    return runs


def dataset_paths(client: httpx.Client) -> dict[str, str]:
    """Dataset artifact key -> its file (GET /artifacts)."""
    return {a["key"]: a["path"] for a in _get(client, "/artifacts", kind="dataset", limit=1000)["items"]}


def _references(run: dict[str, Any], cache: dict[str, tuple[float, float]]) -> tuple[float, float]:
    """(random, expert) reference returns of the run's dataset; cache maps dataset key -> them."""
    key = next(a["key"] for a in run["artifacts"] if a["kind"] == "dataset")
    return cache[key]


def episode_scores(run: dict[str, Any], cache: dict[str, tuple[float, float]]) -> list[float]:
    rr, er = _references(run, cache)
    return [100.0 * (r - rr) / (er - rr) for r in run["result"]["returns"]]


def _field(run: dict[str, Any], name: str) -> Any:
    """A run's field: a top-level column (label, task, horizon, ...) or a dotted config path
    (policy.cql_alpha, data.episodes)."""
    if name in run:
        return run[name]
    value: Any = run.get("config", {})
    for part in name.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def _matches(run: dict[str, Any], flt: dict[str, Any]) -> bool:
    return all(_field(run, k) == v for k, v in flt.items())


def cells(
    runs: list[dict[str, Any]], cache: dict[str, tuple[float, float]]
) -> dict[tuple[Any, ...], dict[int, list[float]]]:
    out: dict[tuple[Any, ...], dict[int, list[float]]] = defaultdict(dict)
    for run in runs:
        out[tuple(run[f] for f in CELL_FIELDS)][int(run["seed"])] = episode_scores(run, cache)
    return out


def curve_points(run: dict[str, Any]) -> list[tuple[int, float]]:
    """The run's curve/normalized_score as (step, value) pairs ([] without a curve)."""
    points = run["curve"].get("curve/normalized_score") or []
    if points and isinstance(points[0], dict):
        return [(int(p["step"]), float(p["value"])) for p in points]
    return [(int(st), float(v)) for st, v in points]


def curve_table(runs: list[dict[str, Any]]) -> dict[str, dict[int, tuple[float, float, int]]]:
    """(task quality label) -> step -> (mean, std, seeds) of curve/normalized_score; a policy
    shared by several horizons counts once per seed."""
    seen: dict[str, dict[int, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
    for run in runs:
        for st, v in curve_points(run):
            seen[f"{run['task']} {run['quality']} {run['label']}"][st][int(run["seed"])] = v
    out: dict[str, dict[int, tuple[float, float, int]]] = {}
    for key, steps in sorted(seen.items()):
        out[key] = {}
        for st, by_seed in sorted(steps.items()):
            vals = np.array(list(by_seed.values()))
            out[key][st] = (float(vals.mean()), float(vals.std(ddof=1)) if vals.size > 1 else 0.0, int(vals.size))
    return out


def plot_curves(runs: list[dict[str, Any]], out_dir: Path) -> list[str]:
    """curve/normalized_score against gradient steps: per (task, quality), one line per label
    (mean over seeds, a band of one std). A policy shared by several horizons is drawn once."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], dict[str, dict[int, list[tuple[int, float]]]]] = defaultdict(
        lambda: defaultdict(dict)
    )
    for run in runs:
        pts = curve_points(run)
        if pts:
            groups[(run["task"], run["quality"])][run["label"]].setdefault(int(run["seed"]), pts)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for (task, quality), labels in sorted(groups.items()):
        fig, ax = plt.subplots(figsize=(7.2, 4.6), dpi=110)
        colors = plt.get_cmap("tab20").colors
        for i, (label, seeds) in enumerate(sorted(labels.items())):
            steps = sorted(set.intersection(*(set(s for s, _ in pts) for pts in seeds.values())))
            if not steps:
                continue
            vals = np.array([[dict(pts)[s] for s in steps] for pts in seeds.values()])  # (seeds, steps)
            mean, std = vals.mean(0), vals.std(0, ddof=1) if len(vals) > 1 else np.zeros(len(steps))
            color = colors[(2 * i) % 20 + (2 * i) // 20 % 2]  # the dark shades first, one a label
            ax.plot(steps, mean, marker="o", color=color, label=f"{label} (n={len(vals)})")
            ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.12)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalized score (curve episodes)")
        ax.set_title(f"{task}, {quality} data: learning curves, mean ± std over seeds")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        name = f"curves-{task}-{quality}.png"
        fig.tight_layout()
        fig.savefig(out_dir / name)
        plt.close(fig)
        written.append(str(out_dir / name))
    return written


BUILT = re.compile(r"built (\w+) (\w+) in ([\d.]+) s for run\(s\) ([\d,]+)")


def stage_times(log: Path, runs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Wall seconds of each stage build in a `higoc serve` log, by stage and the building run's
    (task, algo, policy steps): {"policy roundabout higoc 10000": {"n", "mean", "min", "max"}}."""
    by_id = {int(r["id"]): r for r in runs}
    times: dict[str, list[float]] = defaultdict(list)
    for line in log.read_text(encoding="utf-8", errors="replace").splitlines():
        m = BUILT.search(line)
        if not m:
            continue
        run = by_id.get(int(m.group(4).split(",")[0]))
        if run is None:
            continue
        what = m.group(1) if m.group(1) == "dataset" else f"{m.group(1)} {run['algo']}"
        if m.group(1) == "policy":
            what += f" {run['config']['policy']['steps']} steps"
        times[f"{what} ({run['task']})"].append(float(m.group(3)))
    return {k: {"n": len(v), "mean": float(np.mean(v)), "min": min(v), "max": max(v)} for k, v in sorted(times.items())}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default=os.environ.get("HIGOC_URL", "http://127.0.0.1:8000"))
    ap.add_argument("--sweeps", type=int, nargs="+", required=True)
    ap.add_argument("--figures", type=Path, default=None)
    ap.add_argument("--claims", type=Path, default=DEFAULT_CLAIMS, help="JSON list of claims")
    ap.add_argument("--reps", type=int, default=10_000)
    ap.add_argument("--serve-log", type=Path, default=None, help="a `higoc serve` log: stage wall times")
    args = ap.parse_args(argv)
    claims = json.loads(args.claims.read_text())
    from higoc.data.datasets import load_dataset

    with httpx.Client(base_url=args.url.rstrip("/") + "/api/v1", timeout=60.0) as client:
        runs = fetch_runs(client, args.sweeps)
        paths = dataset_paths(client)
    cache: dict[str, tuple[float, float]] = {}
    for key, path in paths.items():
        meta = load_dataset(path).meta
        cache[key] = (float(meta.random_return), float(meta.expert_return))
    table = cells(runs, cache)
    report: dict[str, Any] = {"runs": len(runs), "cells": [], "claims": []}
    print("| task | quality | label | H | seeds | episodes | mean NS | SE over episodes |")
    print("|---|---|---|---|---:|---:|---:|---:|")
    for key, per_seed in sorted(table.items(), key=lambda kv: tuple(str(x) for x in kv[0])):
        eps = sum(len(v) for v in per_seed.values())
        mean = float(np.mean([np.mean(v) for v in per_seed.values()]))
        se = episode_standard_error(per_seed)
        report["cells"].append(
            {
                **dict(zip(CELL_FIELDS, key, strict=True)),
                "seeds": len(per_seed),
                "episodes": eps,
                "mean": mean,
                "episode_se": se,
            }
        )
        h = "-" if key[3] is None else key[3]
        print(f"| {key[0]} | {key[1]} | {key[2]} | {h} | {len(per_seed)} | {eps} | {mean:.1f} | {se:.1f} |")
    print()
    print("| claim | a - b (paired, per seed) | 95 % interval | P(a > b) over seeds | verdict |")
    print("|---|---|---|---:|---|")
    for c in claims:
        a = {int(r["seed"]): episode_scores(r, cache) for r in runs if _matches(r, c["a"])}
        b = {int(r["seed"]): episode_scores(r, cache) for r in runs if _matches(r, c["b"])}
        try:
            d = paired_difference(a, b, reps=args.reps)
        except ValueError as exc:
            print(f"| {c['claim']} | - | - | - | cannot tell ({exc}) |")
            report["claims"].append({"claim": c["claim"], "error": str(exc)})
            continue
        seeds = ", ".join(f"{x:+.1f}" for x in d.per_seed)
        print(
            f"| {c['claim']} | {d.mean:+.1f} ({seeds}) | [{d.low:+.1f}, {d.high:+.1f}] | "
            f"{d.prob_improvement:.2f} | {d.verdict} (n = {d.seeds}) |"
        )
        report["claims"].append(
            {
                "claim": c["claim"],
                "mean": d.mean,
                "low": d.low,
                "high": d.high,
                "per_seed": d.per_seed,
                "verdict": d.verdict,
                "seeds": d.seeds,
            }
        )
    curves = curve_table(runs)
    report["curves"] = {k: {str(st): v for st, v in c.items()} for k, c in curves.items()}
    all_steps = sorted({st for c in curves.values() for st in c})
    print("\n| learning curve (mean over seeds) | " + " | ".join(str(st) for st in all_steps) + " |")
    print("|---|" + "---:|" * len(all_steps))
    for key, c in curves.items():
        print(f"| {key} | " + " | ".join(f"{c[st][0]:.1f}" if st in c else "" for st in all_steps) + " |")
    if args.serve_log is not None:
        report["stage_times"] = stage_times(args.serve_log, runs)
        print("\n| stage (building run) | builds | mean s | min s | max s |")
        print("|---|---:|---:|---:|---:|")
        for k, v in report["stage_times"].items():
            print(f"| {k} | {v['n']} | {v['mean']:.0f} | {v['min']:.0f} | {v['max']:.0f} |")
    if args.figures is not None:
        report["figures"] = plot_curves(runs, args.figures)
        for f in report["figures"]:
            print(f"\n![learning curves]({f})")
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
