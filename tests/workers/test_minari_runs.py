"""Runs on a Minari dataset written here from gymnasium-robotics' real PointMaze (nothing is
downloaded): smoke-sized CQL, HiGoC and IQL through `higoc run` and through the service (the
real API under uvicorn, the dispatcher on the session's local Ray); what the service cannot read
is refused at the door, and files changed under a queued run fail it without building anything.

The datasets lie in the session's Minari root (tests/conftest.py sets MINARI_DATASETS_PATH before
Ray starts, so its workers read the same root)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import h5py
import pytest
from minari_support import Episode, record_pointmaze
from workers_support import FAST, REPO, Api, drain

from higoc.artifacts import read_evaluation
from higoc.data.datasets import load_dataset
from workers.dispatcher import Dispatcher

pytestmark = pytest.mark.usefixtures("ray_session")

ROOT = Path(os.environ["MINARI_DATASETS_PATH"])
# smoke-sized stages: seconds each on the loaded 2-core machine
TINY: dict[str, Any] = {
    "preset": "smoke",
    "policy": {"steps": 10},
    "goal_model_train": {"steps": 10},
    "evaluation": {"episodes": 1},
}


@pytest.fixture(scope="module")
def umaze() -> str:
    """Two expert episodes to the goal and one cut short, on PointMaze_UMaze-v3."""
    dataset_id = f"tests/runs-{uuid.uuid4().hex[:8]}/umaze-v0"
    record_pointmaze(dataset_id, ROOT, [Episode(300), Episode(300), Episode(40, end="cut")])
    return dataset_id


def _data(dataset_id: str) -> dict[str, Any]:
    return {"behaviour": "minari", "minari_dataset": dataset_id, "reference_episodes": 1}


def test_cql_higoc_and_iql_train_on_it_through_higoc_run(umaze: str, tmp_path: Path) -> None:
    cfg = tmp_path / "minari.json"
    cfg.write_text(json.dumps({**TINY, "data": _data(umaze)}))
    wd = tmp_path / "wd"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for algo in ("cql", "higoc", "iql"):
        proc = subprocess.run(
            [sys.executable, "-m", "workers.cli", "run", str(cfg), "--set", f"algo={algo}"]
            + ["--workdir", str(wd), "--no-progress"],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert f"({algo} on pointmaze-umaze, preset smoke)" in proc.stderr  # the task from the dataset
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        assert result["episodes"] == 1 and 0.0 <= result["success_rate"] <= 1.0
    (dataset,) = wd.glob("dataset-*.npz")  # built once, read by all three
    meta = load_dataset(dataset).meta
    assert meta.behaviour_source == "minari" and meta.source["minari_dataset"] == umaze and meta.episodes == 3
    evaluations = [read_evaluation(p) for p in wd.glob("evaluation-*.json")]
    assert len(evaluations) == 3
    for ev in evaluations:
        refs = ev["references"]
        assert refs["minari_dataset"] == umaze and refs["references_from"] == "measured"
        assert refs["random_return"] == meta.random_return and "no ref_min_score" in refs["expert"]


def _sweep(name: str, dataset_id: str, algos: list[str], **data: Any) -> dict[str, Any]:
    base = {**TINY, "data": {**_data(dataset_id), **data}}
    return {"name": name, "base": base, "grid": [{"algo": a} for a in algos]}


def _artifacts(c: Any) -> Counter[str]:
    return Counter(a["kind"] for a in c.get("/artifacts", params={"limit": 1000}).json()["items"])


def test_the_service_trains_them_and_refuses_what_it_cannot_read(api: Api, umaze: str) -> None:
    dispatcher = Dispatcher(api.store.queue, api.store.artifacts, FAST)
    opened = f"tests/runs-{uuid.uuid4().hex[:8]}/open-v0"
    record_pointmaze(opened, ROOT, [Episode(5)], env_id="PointMaze_Open-v3")
    with api.client() as c:
        # refused at the door, nothing stored: a dataset not on this machine, one of no task
        for dataset_id, words in (
            ("D4RL/antmaze/umaze-v1", ["`minari download D4RL/antmaze/umaze-v1`", str(ROOT)]),
            (opened, ["'PointMaze_Open-v3'", "no task for", "known tasks: ", "intersection", "pointmaze-umaze"]),
        ):
            resp = c.post("/sweeps", json=_sweep("refused", dataset_id, ["cql"]))
            assert resp.status_code == 422, resp.text
            assert all(w in resp.text for w in words), resp.text
        assert c.get("/sweeps").json()["total"] == 0 and c.get("/runs").json()["total"] == 0

        created = c.post("/sweeps", json=_sweep("minari", umaze, ["cql", "higoc", "iql"]))
        assert created.status_code == 201, created.text
        ids = created.json()["run_ids"]
        runs = drain(dispatcher, api.store, ids, timeout_s=300)
        assert {r.status for r in runs.values()} == {"succeeded"}, [r.error for r in runs.values()]
        stored = c.get(f"/runs/{ids[0]}").json()["config"]["data"]
        assert stored["minari_dataset"] == umaze and len(stored["minari_hash"]) == 32 and stored["episodes"] == 3
        for run_id in ids:
            refs = c.get(f"/runs/{run_id}").json()["result"]["extra"]["references"]
            assert refs["minari_dataset"] == umaze and refs["references_from"] == "measured"
        table = c.get(f"/sweeps/{created.json()['id']}/table", params={"format": "markdown"})
        assert (
            table.status_code == 200
            and f"Minari dataset {umaze}" in table.text
            and "measured on the task" in table.text
        )
        assert _artifacts(c)["dataset"] == 1

        # the files change under a queued run whose dataset stage is not built yet (the first two
        # episodes: another key): it fails naming the change, nothing is built; the same sweep
        # submitted again resolves the new files, a new dataset key, and trains. (A dataset stage
        # built before the change is reused: its artifact holds the data its key names.)
        queued = c.post("/sweeps", json=_sweep("stale", umaze, ["bc"], episodes=2))
        assert queued.status_code == 201, queued.text
        with h5py.File(ROOT / umaze / "data" / "main_data.hdf5", "r+") as f:
            f["episode_2"]["rewards"][0] = 5.0
        before = _artifacts(c)
        (stale,) = drain(dispatcher, api.store, queued.json()["run_ids"], timeout_s=120).values()
        assert stale.status == "failed" and "changed since" in (stale.error or "") and umaze in (stale.error or "")
        assert _artifacts(c) == before
        again = c.post("/sweeps", json=_sweep("stale-again", umaze, ["bc"], episodes=2))
        assert again.status_code == 201, again.text
        (fresh,) = drain(dispatcher, api.store, again.json()["run_ids"], timeout_s=120).values()
        assert fresh.status == "succeeded", fresh.error
        assert _artifacts(c)["dataset"] == 2
