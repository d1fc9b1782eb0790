"""An external anchor: d3rlpy 2.8.1's CQL, IQL, TD3+BC and BC on our datasets, in our tasks,
through our evaluation protocol and seeds (issue 21, item 6).

    .venv/bin/python -m bench.d3rlpy_anchor [--task roundabout] [--qualities medium,expert]
        [--steps 5000] [--hidden-dim 128 --hidden-layers 2] [--batch-size 256] [--seeds 0,1]
        [--episodes 20] [--ours bc,iql,cql | --ours-results FILE] [--build-d3rlpy]

(`make bench-anchor` builds d3rlpy's venv and runs it.) It tells our learners from our data: if
no d3rlpy learner beats BC on a dataset either, the dataset is why offline RL does not pass
imitation there; if one does and ours do not, our learners are why.

What runs where:

- The dataset is the one higoc's data stage builds for (task, quality, data.behaviour, preset):
  ``build_dataset`` into ``<workdir>/dataset-<key>.npz``, the name ``run_local`` gives it.
  ``export_for_d3rlpy`` writes it as a Minari dataset (`higoc data export --minari`'s writer,
  higoc.data.minari_io) under ``<workdir>/minari`` as ``anchor_dataset_id``'s id, and both sides
  train on that one file: d3rlpy's learners read it with minari's reader in d3rlpy's venv
  (bench/d3rlpy_train.minari_arrays, as d3rlpy's get_minari reads a Box dataset), ours
  (``--ours``) through data.behaviour "minari" (``minari_config``; MINARI_DATASETS_PATH is set
  to ``<workdir>/minari`` for the run). The round trip is exact (tests/data/test_minari.py), so
  ours train on the arrays of the .npz, with its random and expert returns as the Minari
  dataset's ref_min_score / ref_max_score.
- Each d3rlpy learner trains in d3rlpy's own virtualenv (var/d3rlpy-venv, bench/setup_d3rlpy.sh;
  d3rlpy pins a gymnasium that breaks gymnasium-robotics, so it is never imported here) by
  bench/d3rlpy_train.py, a subprocess: d3rlpy's defaults for the learner except network sizes,
  batch, steps, seed and a standard observation scaler (our learners normalise observations
  the same way), and saves its greedy policy with d3rlpy's ``save_policy`` (TorchScript).
- Here the TorchScript is loaded with torch.jit.load (same torch) into ``TorchScriptAgent``,
  an Agent of higoc.envs.evaluation, and evaluated exactly as ``run_evaluation`` evaluates ours:
  ``evaluate(agent, task, episodes, seed, dataset's random and expert returns)`` with
  torch.manual_seed(seed) first, so training seed s is evaluated on the episodes our learners
  of seed s are.

The table: per dataset and learner, NS mean ± sample std over seeds (each seed's NS from its
mean return), the collision rate over all episodes, and seeds. "Beats BC" is decided on the
paired per-episode NS differences (same seed, same episode), mean ± 1.96 standard errors: an
interval above 0 beats, below 0 loses, else ties. Those intervals count episode noise only,
not the spread over training seeds (with 2 seeds there is no honest estimate of that).
Prints the table and one VERDICT line per dataset, then one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bench.cql_compare import D3RLPY_VENV, build_d3rlpy, d3rlpy_python

if TYPE_CHECKING:
    import torch

    from higoc.config import ExperimentConfig
    from higoc.data.datasets import Dataset, DatasetMeta

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_WORKDIR = ROOT / "var" / "anchor"
TRAIN_SCRIPT = ROOT / "bench" / "d3rlpy_train.py"
D3RLPY_LEARNERS: dict[str, str] = {"cql": "CQL", "iql": "IQL", "td3bc": "TD3+BC", "bc": "BC"}
OUR_NAMES: dict[str, str] = {"bc": "BC", "iql": "IQL", "cql": "CQL", "iris": "IRIS", "higoc": "HiGoC"}
Z95 = 1.96


MINARI_STAMP = ".installed-minari-0.5.4"  # bench/setup_d3rlpy.sh: minari beside d3rlpy in its venv


def anchor_python() -> Path | None:
    """The d3rlpy venv's python where it also has minari (the anchor's data are Minari datasets)."""
    python = d3rlpy_python()
    return python if python is not None and (D3RLPY_VENV / MINARI_STAMP).exists() else None


# -- the dataset, both sides -----------------------------------------------------------------


def anchor_dataset_id(cfg: ExperimentConfig) -> str:
    """The Minari id the anchor exports a dataset under: its task, behaviour, quality and key."""
    assert cfg.data is not None
    return f"higoc-anchor/{cfg.task}/{cfg.data.behaviour}-{cfg.quality}-{cfg.dataset_key()[:16]}-v0"


def export_for_d3rlpy(ds: Dataset, root: Path, dataset_id: str, stage_key: str) -> dict[str, Any]:
    """``ds`` as Minari dataset ``dataset_id`` under the Minari root ``root`` (written once: an
    export of this stage key found there is reused), the file both sides of the anchor read.
    d3rlpy cuts episodes where terminals or timeouts is 1 and takes a step's next observation
    from the following row; a Minari episode holds T + 1 observations, so the writer refuses a
    dataset whose next_observations differ from the following row inside an episode, and our
    episodes end on a terminal or a timeout (Dataset.validate). Returns what it wrote, in numbers."""
    from higoc.config.minari_root import HIGOC_METADATA
    from higoc.data.minari_io import export_minari

    path = Path(root) / dataset_id
    meta_file = path / "data" / "metadata.json"
    if meta_file.is_file():
        written = json.loads(meta_file.read_text(encoding="utf-8")).get(HIGOC_METADATA, {})
        if written.get("stage_key") != stage_key:
            raise ValueError(f"{path}: holds stage key {written.get('stage_key')!r}, not {stage_key!r}")
    else:
        export_minari(ds, dataset_id, root, stage_key)
    ends = ds.episode_starts[1:] - 1
    return {
        "root": str(root),
        "dataset_id": dataset_id,
        "path": str(path),
        "transitions": int(ds.num_transitions),
        "episodes": int(ds.num_episodes),
        "terminal_episodes": int(ds.terminals[ends].sum()),
    }


def minari_config(cfg: ExperimentConfig, dataset_id: str) -> ExperimentConfig:
    """The config whose data stage reads the anchor's Minari export of ``cfg``'s dataset (the
    local Minari root must be the export's: MINARI_DATASETS_PATH)."""
    from higoc.config import ExperimentConfig

    assert cfg.data is not None
    data = {
        "behaviour": "minari",
        "minari_dataset": dataset_id,
        "seed": cfg.data.seed,
        "reference_episodes": cfg.data.reference_episodes,
    }
    return ExperimentConfig(task=cfg.task, quality=cfg.quality, algo="bc", preset=cfg.preset, data=data)


def dataset_config(
    task: str, quality: str, behaviour: str, preset: str, data: Mapping[str, Any] | None = None
) -> ExperimentConfig:
    """The config whose dataset stage builds the anchor's data (its algo and seed do not enter
    the dataset key)."""
    from higoc.config import ExperimentConfig

    return ExperimentConfig(
        task=task, quality=quality, algo="bc", preset=preset, data={"behaviour": behaviour, **(data or {})}
    )


def ensure_dataset(cfg: ExperimentConfig, workdir: Path) -> Path:
    """``<workdir>/dataset-<key>.npz`` (run_local's name), built by higoc's data stage if absent."""
    from higoc.pipeline.stages import ArtifactError, build_dataset, check_artifact

    path = Path(workdir) / f"dataset-{cfg.dataset_key()}.npz"
    try:
        check_artifact("dataset", path)
    except ArtifactError:
        build_dataset(cfg, path, behaviour_dir=Path(workdir) / "behaviour")
    return path


# -- the policy, on our side -----------------------------------------------------------------


class TorchScriptAgent:
    """higoc.envs.evaluation.Agent over a TorchScript policy (d3rlpy's ``save_policy``): a
    (1, obs_dim) float32 batch in, a (1, act_dim) action out, deterministic, no state between
    steps. Actions are clipped to the tasks' [-1, 1] (d3rlpy's squashed policies stay inside)."""

    def __init__(self, module: torch.jit.ScriptModule) -> None:
        self.module = module

    @classmethod
    def load(cls, path: Path) -> TorchScriptAgent:
        import torch

        return cls(torch.jit.load(str(path), map_location="cpu"))

    def reset(self, obs: np.ndarray) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(1, -1)  # (1, obs_dim)
        with torch.no_grad():
            action = self.module(x)
        return np.clip(action.reshape(-1).numpy().astype(np.float32), -1.0, 1.0)  # (act_dim,)


def evaluate_agent(agent: Any, task: str, meta: DatasetMeta, episodes: int, seed: int) -> dict[str, Any]:
    """Our protocol, as higoc.pipeline.stages.run_evaluation runs it: the dataset's reference
    returns, evaluation seed = training seed, torch's generator seeded first."""
    import torch

    from higoc.envs.evaluation import evaluate

    torch.manual_seed(seed)
    res = evaluate(agent, task, episodes, seed, meta.random_return, meta.expert_return)
    return res.to_dict()


# -- the runs ----------------------------------------------------------------------------------


def train_d3rlpy(
    python: Path,
    export: Mapping[str, Any],
    learner: str,
    out: Path,
    steps: int,
    batch_size: int,
    hidden: Sequence[int],
    seed: int,
    threads: int,
    timeout_s: float = 3600.0,
) -> dict[str, Any]:
    """bench/d3rlpy_train.py in d3rlpy's venv; its JSON line."""
    Path(out).parent.mkdir(parents=True, exist_ok=True)  # d3rlpy's save_policy makes no folder
    cmd = [
        str(python),
        str(TRAIN_SCRIPT),
        "--minari-root",
        str(export["root"]),
        "--dataset-id",
        str(export["dataset_id"]),
        "--learner",
        learner,
        "--out",
        str(out),
        "--steps",
        str(steps),
        "--batch-size",
        str(batch_size),
        "--hidden",
        ",".join(str(h) for h in hidden),
        "--seed",
        str(seed),
        "--threads",
        str(threads),
    ]
    # a clean environment for the other venv: nothing of ours on its path
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["OMP_NUM_THREADS"] = str(threads)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"d3rlpy_train.py {learner} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def _row(source: str, learner: str, cfg: ExperimentConfig, seed: int, res: Mapping[str, Any]) -> dict[str, Any]:
    assert cfg.data is not None
    return {
        "source": source,
        "learner": learner,
        "task": cfg.task,
        "quality": cfg.quality,
        "behaviour": cfg.data.behaviour,
        "seed": seed,
        "normalized_score": float(res["normalized_score"]),
        "collision_rate": float(res["collision_rate"]),
        "mean_return": float(res["mean_return"]),
        "returns": [float(r) for r in res.get("returns") or []],
    }


def run_ours(
    algo: str,
    data_cfg: ExperimentConfig,
    seed: int,
    steps: int,
    hidden_dim: int,
    hidden_layers: int,
    batch_size: int,
    episodes: int,
    workdir: Path,
    row_cfg: ExperimentConfig | None = None,
) -> dict[str, Any]:
    """One of our learners through run_local at the anchor's budget, on the anchor's dataset file
    (``data_cfg``: `minari_config`'s, reading the Minari export). ``row_cfg``: the config whose
    task, quality and behaviour name the row (default ``data_cfg``), so a row trained on the
    export sits beside d3rlpy's on the same data."""
    from higoc.config import ExperimentConfig
    from higoc.pipeline.stages import run_local

    assert data_cfg.data is not None
    cfg = ExperimentConfig(
        task=data_cfg.task,
        quality=data_cfg.quality,
        algo=algo,
        seed=seed,
        preset=data_cfg.preset,
        data=data_cfg.data.model_dump(),
        policy={
            "steps": steps,
            "hidden_dim": hidden_dim,
            "hidden_layers": hidden_layers,
            "batch_size": batch_size,
            "eval_every": 0,
        },
        evaluation={"episodes": episodes},
    )
    assert cfg.dataset_key() == data_cfg.dataset_key()
    t0 = time.perf_counter()
    res = run_local(cfg, workdir, progress=False)
    row = _row("higoc", OUR_NAMES.get(algo, algo), row_cfg or cfg, seed, res)
    row["train_s"] = round(time.perf_counter() - t0, 1)
    return row


def read_results(path: Path) -> list[dict[str, Any]]:
    """Our learners' rows from a file: this script's own JSON output (its "rows" of source higoc),
    or a sweep's export (`higoc export`, JSON or CSV: algo, task, quality, data.behaviour, seed,
    normalized_score, collision_rate, mean_return; succeeded runs only)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".csv":
        raw: list[dict[str, Any]] = list(csv.DictReader(text.splitlines()))
    else:
        data = json.loads(text)
        if isinstance(data, dict) and "rows" in data:
            return [dict(r) for r in data["rows"] if r.get("source") == "higoc"]
        raw = list(data["items"] if isinstance(data, dict) and "items" in data else data)
    rows = []
    for r in raw:
        if r.get("status") not in (None, "succeeded") or r.get("normalized_score") in (None, ""):
            continue
        rows.append(
            {
                "source": "higoc",
                "learner": OUR_NAMES.get(str(r["algo"]), str(r["algo"])),
                "task": r["task"],
                "quality": r["quality"],
                "behaviour": r.get("data.behaviour") or "scripted",
                "seed": int(r["seed"]),
                "normalized_score": float(r["normalized_score"]),
                "collision_rate": float(r["collision_rate"]),
                "mean_return": float(r.get("mean_return") or "nan"),
                "returns": [],
            }
        )
    return rows


MERGE_SETTINGS = ("task", "behaviour", "preset", "steps", "hidden", "batch_size", "episodes")


def merge_results(
    earlier: Mapping[str, Any],
    settings: Mapping[str, Any],
    datasets: dict[str, dict[str, Any]],
    rows: list[dict[str, Any]],
) -> Mapping[str, Any]:
    """Add an earlier run's datasets and rows (its ``--out`` JSON) to this run's, in place: a
    (dataset, source, learner, seed) this run has keeps this run's row. Refuses a run of another
    budget (MERGE_SETTINGS), whose numbers would not belong in one table."""
    theirs = earlier.get("settings", {})
    differ = [k for k in MERGE_SETTINGS if theirs.get(k) != settings.get(k)]
    if differ:
        raise ValueError(
            "merge: the earlier run differs in "
            + ", ".join(f"{k} ({theirs.get(k)!r}, here {settings.get(k)!r})" for k in differ)
        )
    for name, d in earlier.get("datasets", {}).items():
        d = datasets.setdefault(name, dict(d))
        if "expert" not in d and Path(d.get("path", "")).is_file():  # a run from before the entry named it
            from higoc.data.datasets import load_dataset

            d["expert"] = load_dataset(Path(d["path"])).meta.references()["expert"]

    def ident(r: Mapping[str, Any]) -> tuple[Any, ...]:
        return (r["task"], r["quality"], r["behaviour"], r["source"], r["learner"], int(r["seed"]))

    have = {ident(r) for r in rows}
    rows += [dict(r) for r in earlier.get("rows", []) if ident(r) not in have]
    return {"d3rlpy_runs": list(earlier.get("d3rlpy_runs", []))}


# -- the table and the verdict -----------------------------------------------------------------


def _ns(returns: Sequence[float], random_return: float, expert_return: float) -> np.ndarray:
    return 100.0 * (np.asarray(returns, dtype=np.float64) - random_return) / (expert_return - random_return)


def paired_difference(
    a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]], random_return: float, expert_return: float
) -> dict[str, Any] | None:
    """NS of ``a`` minus NS of ``b`` on the same (seed, episode) pairs: mean and mean ± 1.96
    standard errors. Per-episode returns where both sides have them, else per seed; None when
    fewer than two pairs."""
    by_seed_b = {int(r["seed"]): r for r in b}
    diffs: list[float] = []
    basis = "episodes"
    pairs = [(r, by_seed_b[int(r["seed"])]) for r in a if int(r["seed"]) in by_seed_b]
    if pairs and all(len(x["returns"]) == len(y["returns"]) > 0 for x, y in pairs):
        for x, y in pairs:
            diffs.extend(
                _ns(x["returns"], random_return, expert_return) - _ns(y["returns"], random_return, expert_return)
            )
    else:
        basis = "seeds"
        diffs = [float(x["normalized_score"]) - float(y["normalized_score"]) for x, y in pairs]
    if len(diffs) < 2:
        return None
    mean = float(np.mean(diffs))
    se = float(np.std(diffs, ddof=1)) / math.sqrt(len(diffs))
    low, high = mean - Z95 * se, mean + Z95 * se
    outcome = "beats" if low > 0 else ("loses to" if high < 0 else "ties")
    return {"mean": mean, "low": low, "high": high, "n": len(diffs), "basis": basis, "outcome": outcome}


def _mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    return float(np.mean(values)), (statistics.stdev(values) if len(values) > 1 else None)


def summary_rows(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One line per (dataset, source, learner): NS mean ± sample std over seeds, collision rate
    over all episodes (seeds weighted equally), seeds."""
    groups: dict[tuple[str, str, str, str, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["quality"], r["behaviour"], r["source"], r["learner"]), []).append(r)
    out = []
    for (task, quality, behaviour, source, learner), rs in groups.items():
        ns_mean, ns_std = _mean_std([float(r["normalized_score"]) for r in rs])
        out.append(
            {
                "task": task,
                "quality": quality,
                "behaviour": behaviour,
                "source": source,
                "learner": learner,
                "ns_mean": ns_mean,
                "ns_std": ns_std,
                "collision_rate": float(np.mean([float(r["collision_rate"]) for r in rs])),
                "seeds": sorted(int(r["seed"]) for r in rs),
            }
        )
    return out


def verdict(
    task: str, quality: str, rows: Sequence[Mapping[str, Any]], random_return: float, expert_return: float
) -> dict[str, Any]:
    """The anchor's reading of one dataset: does any d3rlpy learner beat d3rlpy's BC, and, if so,
    does any of ours beat our BC (d3rlpy's where ours is missing)?"""

    def of(source: str, learner: str) -> list[Mapping[str, Any]]:
        return [r for r in rows if r["source"] == source and r["learner"] == learner]

    d3_bc = of("d3rlpy", "BC")
    name = f"{task} {quality}"
    if not d3_bc:
        return {"dataset": name, "line": f"VERDICT {name}: undetermined (d3rlpy's BC was not run)"}
    d3 = {
        learner: paired_difference(of("d3rlpy", learner), d3_bc, random_return, expert_return)
        for learner in sorted({r["learner"] for r in rows if r["source"] == "d3rlpy"} - {"BC"})
    }

    def said(learner: str, d: Mapping[str, Any] | None) -> str:
        if d is None:
            return f"{learner} undetermined"
        return f"{learner} {d['mean']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}]"

    versus = "; ".join(said(k, v) for k, v in d3.items())
    winners = [k for k, v in d3.items() if v is not None and v["outcome"] == "beats"]
    out: dict[str, Any] = {"dataset": name, "d3rlpy_vs_bc": d3, "d3rlpy_beating_bc": winners}
    if not winners:
        undetermined = [k for k, v in d3.items() if v is None]
        if undetermined:
            out["line"] = f"VERDICT {name}: undetermined ({', '.join(undetermined)} without paired results)"
        else:
            out["line"] = (
                f"VERDICT {name}: no d3rlpy learner beats BC beyond the episodes' noise either (NS minus d3rlpy "
                f"BC's, mean [95 % interval over paired episodes]: {versus}): the dataset is why offline RL does "
                "not pass imitation here"
            )
        return out
    ours = sorted({r["learner"] for r in rows if r["source"] == "higoc"} - {"BC"})
    our_bc = of("higoc", "BC") or d3_bc
    bc_name = "our BC" if of("higoc", "BC") else "d3rlpy's BC"
    mine = {learner: paired_difference(of("higoc", learner), our_bc, random_return, expert_return) for learner in ours}
    out["ours_vs_bc"] = mine
    head = (
        f"VERDICT {name}: {', '.join(winners)} of d3rlpy beat{'s' if len(winners) == 1 else ''} BC (NS minus "
        f"d3rlpy BC's, mean [95 % interval over paired episodes]: {versus})"
    )
    if not ours:
        out["line"] = f"{head}: the data lets offline RL pass imitation; run ours (--ours) to tell whether ours do"
    elif any(v is not None and v["outcome"] == "beats" for v in mine.values()):
        better = [k for k, v in mine.items() if v is not None and v["outcome"] == "beats"]
        out["line"] = f"{head}, and so do ours ({', '.join(better)} over {bc_name})"
    else:
        theirs = "; ".join(said(k, v) for k, v in mine.items())
        out["line"] = f"{head}, ours do not ({theirs} over {bc_name}): our learners are why"
    return out


def _fmt_ns(mean: float, std: float | None) -> str:
    return f"{mean:.1f}" if std is None else f"{mean:.1f} ± {std:.1f}"


def render_table(summary: Sequence[Mapping[str, Any]], datasets: Mapping[str, Mapping[str, Any]]) -> str:
    """A Markdown table of ``summary_rows`` with one line per dataset's behaviour above it, and
    the normalized score's references under it."""
    lines = [
        "| dataset | source | learner | NS (mean ± std over seeds) | collision rate | seeds |",
        "|---|---|---|---:|---:|---|",
    ]
    for key, d in datasets.items():
        lines.append(
            f"| {key} | data | behaviour | {d['behaviour_ns']:.1f} | {d['behaviour_collision_rate']:.3f} | - |"
        )
        for s in summary:
            if f"{s['task']} {s['quality']}" == key:
                lines.append(
                    f"| {key} | {s['source']} | {s['learner']} | {_fmt_ns(s['ns_mean'], s['ns_std'])} | "
                    f"{s['collision_rate']:.3f} | {','.join(str(x) for x in s['seeds'])} |"
                )
    lines.append("")
    for key, d in datasets.items():
        lines.append(
            f"{key}: NS = 100 (R - R_random) / (R_expert - R_random) with R_random {d['random_return']:.2f} (uniform "
            f"random actions) and R_expert {d['expert_return']:.2f} ({d.get('expert') or 'the task expert'}), "
            f"{d['reference_episodes']} episodes each, on medium data too; the data's own policy returns "
            f"{d['behaviour_return']:.2f}; {d['transitions']} transitions in {d['episodes']} episodes "
            f"({d['behaviour_source']} behaviour)"
        )
    return "\n".join(lines) + "\n"


# -- main ----------------------------------------------------------------------------------------


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="roundabout")
    ap.add_argument("--qualities", default="medium,expert", help="datasets, comma-separated")
    ap.add_argument("--behaviour", default="scripted", help="data.behaviour of the datasets")
    ap.add_argument("--preset", default="standard", help="the preset whose data stage builds the datasets")
    ap.add_argument("--data-episodes", type=int, default=None, help="data.episodes (default: the preset's)")
    ap.add_argument("--reference-episodes", type=int, default=None, help="data.reference_episodes (preset's)")
    ap.add_argument("--learners", default=",".join(D3RLPY_LEARNERS), help="d3rlpy learners: cql,iql,td3bc,bc")
    ap.add_argument("--steps", type=int, default=5000, help="gradient steps, both sides")
    ap.add_argument("--hidden-dim", type=int, default=128)
    ap.add_argument("--hidden-layers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--seeds", default="0,1", help="training and evaluation seeds")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per seed")
    ap.add_argument("--threads", type=int, default=1, help="torch threads, both sides")
    ap.add_argument("--ours", default="", help="our learners to run at the same budget, e.g. bc,iql,cql")
    ap.add_argument("--ours-results", type=Path, default=None, help="our learners' rows from a file instead")
    ap.add_argument(
        "--merge",
        type=Path,
        action="append",
        default=[],
        help="an earlier run's --out file (same budget) whose datasets and rows join this table; repeatable",
    )
    ap.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR, help="datasets, policies, our runs")
    ap.add_argument("--out", type=Path, default=None, help="the full JSON (default <workdir>/anchor-results.json)")
    ap.add_argument("--build-d3rlpy", action="store_true", help="build var/d3rlpy-venv if it is absent")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    learners = _names(args.learners)
    bad = [x for x in learners if x not in D3RLPY_LEARNERS]
    if bad:
        ap.error(f"--learners: unknown {bad[0]!r}; known: {', '.join(D3RLPY_LEARNERS)}")
    seeds = _ints(args.seeds)
    hidden = [args.hidden_dim] * args.hidden_layers
    python = anchor_python()
    if python is None and args.build_d3rlpy:
        python = build_d3rlpy()
    if python is None and learners and _names(args.qualities):
        msg = (
            f"not available: {D3RLPY_VENV} absent or without minari (bash bench/setup_d3rlpy.sh builds it, "
            "or adds minari to one built before)"
        )
        print(f"d3rlpy side: {msg}", file=sys.stderr)
        out: dict[str, Any] = {"d3rlpy": msg}
        print(json.dumps(out))
        return out

    from higoc.config.minari_root import ROOT_ENV
    from higoc.data.datasets import load_dataset
    from higoc.envs.evaluation import normalized_score

    workdir = Path(args.workdir)
    minari_root = workdir / "minari"
    os.environ[ROOT_ENV] = str(minari_root)  # ours read the exports through data.behaviour minari
    data_overrides: dict[str, Any] = {}
    if args.data_episodes is not None:
        data_overrides["episodes"] = args.data_episodes
    if args.reference_episodes is not None:
        data_overrides["reference_episodes"] = args.reference_episodes
    rows: list[dict[str, Any]] = []
    datasets: dict[str, dict[str, Any]] = {}
    runs: list[dict[str, Any]] = []
    for quality in _names(args.qualities):
        cfg = dataset_config(args.task, quality, args.behaviour, args.preset, data_overrides)
        key = cfg.dataset_key()
        t0 = time.perf_counter()
        path = ensure_dataset(cfg, workdir)
        ds = load_dataset(path)
        m = ds.meta
        export = export_for_d3rlpy(ds, minari_root, anchor_dataset_id(cfg), key)
        ours_cfg = minari_config(cfg, export["dataset_id"])
        name = f"{args.task} {quality}"
        datasets[name] = {
            "dataset_key": key,
            "path": str(path),
            "behaviour_source": m.behaviour_source,
            "behaviour": m.behaviour,
            "transitions": ds.num_transitions,
            "episodes": ds.num_episodes,
            "random_return": m.random_return,
            "expert_return": m.expert_return,
            "reference_episodes": m.reference_episodes,
            "behaviour_return": m.behaviour_return,
            "behaviour_ns": normalized_score(m.behaviour_return, m.random_return, m.expert_return),
            "behaviour_collision_rate": m.behaviour_collision_rate,
            "expert": m.references()["expert"],
            "export": export,
            "prepare_s": round(time.perf_counter() - t0, 1),
        }
        print(
            f"{name}: {ds.num_transitions} transitions, behaviour NS {datasets[name]['behaviour_ns']:.1f}",
            file=sys.stderr,
        )
        for seed in seeds:
            for learner in learners:
                assert python is not None
                policy = (
                    workdir
                    / "d3rlpy"
                    / f"policy-{key}-{learner}-s{seed}-{args.steps}x{args.hidden_layers}x{args.hidden_dim}.pt"
                )
                trained = train_d3rlpy(
                    python,
                    export,
                    learner,
                    policy,
                    args.steps,
                    args.batch_size,
                    hidden,
                    seed,
                    args.threads,
                )
                t1 = time.perf_counter()
                res = evaluate_agent(TorchScriptAgent.load(policy), args.task, m, args.episodes, seed)
                row = _row("d3rlpy", D3RLPY_LEARNERS[learner], cfg, seed, res)
                row["train_s"] = round(float(trained["seconds"]), 1)
                row["eval_s"] = round(time.perf_counter() - t1, 1)
                rows.append(row)
                runs.append(trained)
                print(
                    f"  d3rlpy {D3RLPY_LEARNERS[learner]:<6} seed {seed}: NS {row['normalized_score']:.1f}, collision "
                    f"{row['collision_rate']:.2f} (train {row['train_s']} s, {trained['steps_per_s']:.0f} steps/s)",
                    file=sys.stderr,
                )
            for algo in _names(args.ours):
                row = run_ours(
                    algo,
                    ours_cfg,
                    seed,
                    args.steps,
                    args.hidden_dim,
                    args.hidden_layers,
                    args.batch_size,
                    args.episodes,
                    workdir,
                    row_cfg=cfg,
                )
                rows.append(row)
                print(
                    f"  higoc  {row['learner']:<6} seed {seed}: NS {row['normalized_score']:.1f}, collision "
                    f"{row['collision_rate']:.2f} ({row['train_s']} s with its evaluation)",
                    file=sys.stderr,
                )
    settings = {
        "task": args.task,
        "behaviour": args.behaviour,
        "preset": args.preset,
        "steps": args.steps,
        "hidden": hidden,
        "batch_size": args.batch_size,
        "episodes": args.episodes,
        "threads": args.threads,
    }
    for earlier in args.merge:
        merged = merge_results(json.loads(Path(earlier).read_text(encoding="utf-8")), settings, datasets, rows)
        runs += merged["d3rlpy_runs"]
    if args.ours_results is not None:
        wanted = {(args.task, name.split(" ", 1)[1], args.behaviour) for name in datasets}
        rows += [r for r in read_results(args.ours_results) if (r["task"], r["quality"], r["behaviour"]) in wanted]
    summary = summary_rows(rows)
    verdicts = []
    for name, d in datasets.items():
        task, quality = name.split(" ", 1)
        mine = [r for r in rows if r["task"] == task and r["quality"] == quality]
        verdicts.append(verdict(task, quality, mine, d["random_return"], d["expert_return"]))
    print(render_table(summary, datasets))
    for v in verdicts:
        print(v["line"])
    out = {
        "settings": {**settings, "seeds": seeds, "d3rlpy_learners": learners, "ours": _names(args.ours)},
        "d3rlpy_version": runs[0]["d3rlpy_version"] if runs else None,
        "datasets": datasets,
        "summary": summary,
        "verdicts": verdicts,
        "d3rlpy_runs": runs,
        "rows": rows,
    }
    out_path = args.out or workdir / "anchor-results.json"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(out, indent=1), encoding="utf-8")
    print(json.dumps({"summary": summary, "verdicts": [v["line"] for v in verdicts], "out": str(out_path)}))
    return out


if __name__ == "__main__":
    main()
