"""A running run's stage progress in the run API (GET /runs/{id}, GET /runs), read from the
progress file its stage writes beside the artifact under the service's artifact root, and the
result's scores and per-episode outcomes that GET /runs and GET /runs/{id} carry; against the
real uvicorn and a real store."""

from __future__ import annotations

import uuid
from typing import Any

import httpx

from service.progress import STALE_AFTER_S
from service.queue import RunQueue, RunResult

from .conftest import Server, own_data_seed, write_progress


def _claimed(api: httpx.Client, queue: RunQueue, n: int) -> tuple[list[dict[str, Any]], str]:
    """``n`` running runs; the last on data of its own (another data seed, so another dataset key)."""
    grid = [{"seed": list(range(n - 1))}, {"seed": n - 1, "data.seed": own_data_seed()}]
    base = {"task": "roundabout", "preset": "smoke", "data": {"seed": own_data_seed()}}
    body = {"name": f"progress-{uuid.uuid4().hex[:6]}", "base": base, "grid": grid}
    created = api.post("/sweeps", json=body).json()
    owner = f"progress-{uuid.uuid4().hex}"
    assert len(queue.claim(owner, 600, limit=n, sweep_id=created["id"])) == n
    return [api.get(f"/runs/{i}").json() for i in created["run_ids"]], owner


def test_a_running_runs_fresh_progress_file_is_in_the_run_api(
    api: httpx.Client, server: Server, server_queue: RunQueue
) -> None:
    (a, b, c), owner = _claimed(api, server_queue, 3)
    assert a["status"] == "running" and a["progress"] is None  # no file yet
    write_progress(server.artifacts, a["config"], step=1200, steps=3000, eta_s=72.0, resumed_at=[0, 400])
    write_progress(server.artifacts, b["config"], age_s=STALE_AFTER_S + 60)  # a killed attempt's leftover
    # a stage before the policy (any kind that writes one) is found by the run's stage keys;
    # with a fresh file for a later stage too, the later one is what runs now
    write_progress(server.artifacts, c["config"], kind="dataset", step=10, steps=40, steps_per_s=None, eta_s=None)

    p = api.get(f"/runs/{a['id']}").json()["progress"]
    assert p is not None
    assert (p["stage"], p["step"], p["steps"], p["loop"]) == ("policy", 1200, 3000, 1)
    assert p["fraction"] == 0.4 and p["steps_per_s"] == 25.0 and p["resumed_at"] == [0, 400]
    assert 60.0 < p["eta_s"] <= 72.0 and 0.0 <= p["age_s"] < 30.0  # the time left now, not at the write
    assert api.get(f"/runs/{b['id']}").json()["progress"] is None  # stale: not shown
    pc = api.get(f"/runs/{c['id']}").json()["progress"]
    assert pc["stage"] == "dataset" and pc["eta_s"] is None and pc["fraction"] == 0.25

    listed = {r["id"]: r for r in api.get("/runs", params={"sweep_id": a["sweep_id"]}).json()["items"]}
    assert listed[a["id"]]["progress"]["step"] == 1200 and listed[b["id"]]["progress"] is None

    # a and b share their dataset: while it is built, b (its policy file stale) shows it, and
    # a, whose own policy stage reports too, shows the stage furthest along
    write_progress(server.artifacts, a["config"], kind="dataset", step=5, steps=50)
    assert api.get(f"/runs/{b['id']}").json()["progress"]["stage"] == "dataset"
    assert api.get(f"/runs/{a['id']}").json()["progress"]["stage"] == "policy"

    # finished: no stage at work, whatever file is left beside the artifact
    assert server_queue.complete(a["id"], owner, RunResult(50.0, 1.0, 0.0, 0.0, 2, [1.0, 1.0]))
    assert api.get(f"/runs/{a['id']}").json()["progress"] is None


def test_runs_carry_their_scores_off_road_apart_and_each_episodes_outcome(
    api: httpx.Client, server_queue: RunQueue
) -> None:
    (a, b), owner = _claimed(api, server_queue, 2)
    extra = {
        "crashes": [True, True, False, False],
        "successes": [False, False, True, False],
        "off_roads": [False, True, False, False],
        "off_road_rate": 0.25,
    }
    assert server_queue.complete(a["id"], owner, RunResult(42.0, 3.0, 0.5, 0.25, 4, [1.0] * 4, extra=extra))
    assert server_queue.complete(b["id"], owner, RunResult(7.0, 1.0, 1.0, 0.0, 2, [0.0, 0.0]))  # an older result

    listed = {r["id"]: r for r in api.get("/runs", params={"sweep_id": a["sweep_id"]}).json()["items"]}
    ra, rb = listed[a["id"]], listed[b["id"]]
    assert (ra["normalized_score"], ra["collision_rate"], ra["off_road_rate"], ra["success_rate"]) == (
        42.0,
        0.5,
        0.25,
        0.25,
    )
    assert (rb["normalized_score"], rb["off_road_rate"]) == (7.0, None)  # recorded without off_roads
    res = api.get(f"/runs/{a['id']}").json()["result"]
    assert res["outcomes"] == ["crash", "off_road", "success", "time_up"] and res["off_road_rate"] == 0.25
    assert api.get(f"/runs/{b['id']}").json()["result"]["outcomes"] is None
    queued = api.post(
        "/sweeps", json={"name": f"q-{uuid.uuid4().hex[:6]}", "base": {"task": "roundabout", "preset": "smoke"}}
    ).json()
    r = api.get(f"/runs/{queued['run_ids'][0]}").json()
    assert r["normalized_score"] is None and r["progress"] is None and r["result"] is None
