"""A study saved while it runs (`higoc dispatcher --save DIR=ID`, workers/study_saver.py):
a real dispatcher process on the session's local Ray with the fast stand-in stages saves the
bundle at its start, at its interval and at its stop; a fresh store loaded from the last bundle
holds every result; a dispatcher on a store that never loaded the bundle refuses to overwrite it."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from worker_fakes import FakePipeline
from workers_support import FAKE_ARGS, FAST, Store, drain, smoke, start_dispatcher, stop, wait_for

from service.queue import RunQueue
from service.store import make_engine, upgrade
from service.study import StudyError, load_study, read_manifest, save_study
from workers.dispatcher import Dispatcher

pytestmark = pytest.mark.usefixtures("ray_session")


def manifest_results(bundle: Path) -> int:
    """The results in the bundle's manifest (-1 while a save swaps a new bundle into place)."""
    try:
        return int(read_manifest(bundle)["rows"]["results"])
    except StudyError:
        return -1


def sweep_of(store: Store, ids: list[int]) -> int:
    return int(store.runs(ids)[ids[0]].sweep_id or 0)


def test_a_running_dispatcher_saves_its_study_at_start_interval_and_stop(
    ray_session: Any, store: Store, tmp_path: Path
) -> None:
    ids = store.add_sweep([smoke(horizon=h, seed=s) for h in (1, 3) for s in (0, 1, 2)], name="saved")
    bundle = tmp_path / "studies" / "saved"
    args = [*FAKE_ARGS, "--save", f"{bundle}={sweep_of(store, ids)}", "--save-every", "1"]
    proc = start_dispatcher(store, "d.log", args, RAY_ADDRESS=ray_session.gcs_address, HIGOC_FAKE_DELAY="0.8")
    try:
        # the start's save: the sweep before anything finished
        wait_for(lambda: (bundle / "manifest.json").is_file(), 60, "the first save")
        # an interval's save while the sweep is still going: some results, not all
        wait_for(lambda: 0 < manifest_results(bundle) < len(ids), 90, "a save mid-sweep")
        wait_for(lambda: {r.status for r in store.runs(ids).values()} == {"succeeded"}, 120, "the sweep to finish")
    finally:
        assert stop(proc) == 0, (store.root / "d.log").read_text()[-3000:]
    log = (store.root / "d.log").read_text()
    assert log.count(f"saved sweeps {sweep_of(store, ids)} to {bundle}") >= 3, log[-3000:]
    # the stop's save holds every result, and a fresh store loaded from it has the same scores
    assert manifest_results(bundle) == len(ids)
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    upgrade(url)
    fresh = Store(url, RunQueue(make_engine(url)), tmp_path / "f-artifacts", tmp_path / "f-markers", tmp_path)
    loaded = load_study(fresh.engine(), fresh.artifacts, bundle)
    assert loaded.requeued == []
    theirs = fresh.results([loaded.run_ids[i] for i in ids])
    ours = store.results(ids)
    assert [theirs[loaded.run_ids[i]][0].normalized_score for i in ids] == [ours[i][0].normalized_score for i in ids]
    fresh.engine().dispose()


def test_a_store_that_never_loaded_the_bundle_cannot_overwrite_it(
    ray_session: Any, store: Store, tmp_path: Path
) -> None:
    ids = store.add_sweep([smoke(horizon=1, seed=s) for s in (0, 1)], name="day-one")
    sweep = sweep_of(store, ids)
    bundle = tmp_path / "bundle"
    drain(Dispatcher(store.queue, store.artifacts, FAST, pipeline=FakePipeline(str(store.markers), 0.05)), store, ids)
    save_study(store.engine(), store.artifacts, bundle, [sweep])
    before = (bundle / "manifest.json").read_bytes()

    # a fresh machine's store: the same sweep id, another study, nothing loaded
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    upgrade(url)
    empty = Store(url, RunQueue(make_engine(url)), tmp_path / "e-artifacts", tmp_path / "e-markers", tmp_path)
    empty.add_sweep([smoke(horizon=3, seed=0)], name="other")
    proc = start_dispatcher(
        empty,
        "refused.log",
        [*FAKE_ARGS, "--save", f"{bundle}={sweep}"],
        RAY_ADDRESS=ray_session.gcs_address,
        COLUMNS="400",  # the error's box unwrapped
    )
    code = proc.wait(timeout=120)
    log = (empty.root / "refused.log").read_text()
    assert code != 0, log[-2000:]
    assert "--save" in log and f"higoc study load {bundle}" in log, log[-2000:]
    assert (bundle / "manifest.json").read_bytes() == before  # the bundle is as it was
    # the same guard in save_study itself: a store with fewer results than the bundle
    assert [sw["name"] for sw in json.loads(before)["sweeps"]] == ["day-one"]
    with pytest.raises(StudyError, match="holds 2 results, the store 0"):
        store2_url = f"sqlite:///{tmp_path / 'behind.db'}"
        upgrade(store2_url)
        behind = Store(
            store2_url, RunQueue(make_engine(store2_url)), tmp_path / "b-artifacts", tmp_path / "b-markers", tmp_path
        )
        behind.add_sweep([smoke(horizon=1, seed=s) for s in (0, 1)], name="day-one")
        save_study(behind.engine(), behind.artifacts, bundle, [sweep], force=True, keep_progress=True)
    assert (bundle / "manifest.json").read_bytes() == before
    empty.engine().dispose()


@pytest.mark.parametrize(
    ("specs", "words"),
    [
        (["studies/t1"], "is not DIR=ID[,ID...]"),
        (["studies/t1=a,2"], "is not DIR=ID[,ID...]"),
        (["=3"], "is not DIR=ID[,ID...]"),
        (["studies/t1=0"], "is not DIR=ID[,ID...]"),
        (["studies/t1=1", "studies/t1=2"], "each bundle folder once"),
    ],
)
def test_a_save_option_that_does_not_parse_names_the_rule(specs: list[str], words: str) -> None:
    from workers.study_saver import SaveSettings

    with pytest.raises(ValueError, match=re.escape(words)):
        SaveSettings.of(specs, 60.0)
    ok = SaveSettings.of(["studies/t1=3,1,3", "studies/t3=2"], 60.0)
    assert ok is not None and [(str(b.out), b.sweeps) for b in ok.bundles] == [
        ("studies/t1", (1, 3)),
        ("studies/t3", (2,)),
    ]
