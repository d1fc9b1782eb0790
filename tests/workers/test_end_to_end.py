"""End to end with the real science: a sweep POSTed to the real API (uvicorn on 127.0.0.1)
is trained and evaluated by the dispatcher on the session's local Ray (smoke preset), and
the store holds one result per run, the learning curves and the deduplicated artifacts."""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest
from workers_support import Api, run_in_thread, wait_for

from workers.dispatcher import Dispatcher, DispatcherSettings

pytestmark = pytest.mark.usefixtures("ray_session")

SETTINGS = DispatcherSettings(lease_s=30.0, poll_s=0.2, reclaim_every_s=1.0, retry_base_s=0.5)


def sweep_done(c: Any, sweep_id: int) -> bool:
    counts = c.get(f"/sweeps/{sweep_id}").json()["counts"]
    return counts["queued"] == 0 and counts["running"] == 0


def artifact_counts(c: Any) -> Counter[str]:
    items = c.get("/artifacts", params={"limit": 1000}).json()["items"]
    return Counter(a["kind"] for a in items)


def test_sweep_over_http_runs_end_to_end_with_shared_stages(api: Api) -> None:
    dispatcher = Dispatcher(api.store.queue, api.store.artifacts, SETTINGS)
    stop, thread = run_in_thread(dispatcher)
    try:
        with api.client() as c:
            body = {
                "name": "e2e-2x2",
                "base": {"task": "roundabout", "preset": "smoke", "algo": "higoc"},
                "grid": {"horizon": [1, 3], "seed": [0, 1]},
            }
            created = c.post("/sweeps", json=body)
            assert created.status_code == 201, created.text
            sweep_id, run_ids = created.json()["id"], created.json()["run_ids"]
            assert len(run_ids) == 4
            wait_for(lambda: sweep_done(c, sweep_id), 240, "the 2x2 sweep")
            assert c.get(f"/sweeps/{sweep_id}").json()["counts"]["succeeded"] == 4

            for run_id in run_ids:
                run = c.get(f"/runs/{run_id}").json()
                assert run["status"] == "succeeded" and run["attempts"] == 1, run.get("error")
                result = run["result"]
                assert result["episodes"] == 2 and len(result["returns"]) == 2
                assert 0.0 <= result["collision_rate"] <= 1.0
                # curves of every stage of its chain, shared stages included
                assert any(n.startswith("goal_model/") for n in run["curve"]), sorted(run["curve"])
                assert any(n.startswith("critic/") for n in run["curve"]), sorted(run["curve"])
                assert any(n.startswith("eval/") for n in run["curve"]), sorted(run["curve"])

            # dedup: 4 runs, 1 dataset, a goal model and a policy per seed, 4 evaluations
            assert artifact_counts(c) == Counter(dataset=1, goal_model=2, policy=2, evaluation=4)
            policies = c.get("/artifacts", params={"kind": "policy"}).json()
            assert policies["total"] == 2
            assert sorted(len(p["used_by"]) for p in policies["items"]) == [2, 2]
            evaluations = c.get("/artifacts", params={"kind": "evaluation"}).json()
            assert evaluations["total"] == 4
            table = c.get(f"/sweeps/{sweep_id}/table", params={"format": "markdown"})
            assert table.status_code == 200 and "higoc" in table.text

            # a second sweep repeats those cells and adds CQL: only CQL's stages are built
            body2 = {
                "name": "e2e-again",
                "base": {"task": "roundabout", "preset": "smoke"},
                "grid": [{"algo": "higoc", "horizon": [1, 3], "seed": [0, 1]}, {"algo": "cql", "seed": 0}],
            }
            created2 = c.post("/sweeps", json=body2)
            assert created2.status_code == 201, created2.text
            sweep2 = created2.json()["id"]
            wait_for(lambda: sweep_done(c, sweep2), 120, "the second sweep")
            assert c.get(f"/sweeps/{sweep2}").json()["counts"]["succeeded"] == 5
            assert artifact_counts(c) == Counter(dataset=1, goal_model=2, policy=3, evaluation=5)
            first = {
                c.get(f"/runs/{i}").json()["config"]["seed"] * 10
                + c.get(f"/runs/{i}").json()["config"]["horizon"]: c.get(f"/runs/{i}").json()["result"][
                    "normalized_score"
                ]
                for i in run_ids
            }
            for run_id in created2.json()["run_ids"]:
                run = c.get(f"/runs/{run_id}").json()
                if run["config"]["algo"] == "higoc":
                    cell = run["config"]["seed"] * 10 + run["config"]["horizon"]
                    assert run["result"]["normalized_score"] == first[cell]  # reused, not re-run
                    assert run["result"]["extra"]["reused"] == ["dataset", "goal_model", "policy", "evaluation"]
                else:
                    assert run["result"]["extra"]["reused"] == ["dataset"]
    finally:
        stop.set()
        thread.join(timeout=30)
    assert dispatcher.counts["completed"] == 9
