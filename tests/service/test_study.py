"""A study moves between machines (service/study.py, `higoc study save | load | tables`): a
small real store with finished, running and queued runs, their curves and stage records, and
artifact files on disk, saved to a bundle and loaded into fresh stores (SQLite files; PostgreSQL
when HIGOC_TEST_POSTGRES_URL is set)."""

from __future__ import annotations

import gzip
import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from higoc.artifacts import packed_path, store_artifact_path
from higoc.config import ExperimentConfig
from service import records, tables
from service.queue import Metric, RunQueue, RunResult
from service.status import RunStatus
from service.store import Artifact, ArtifactUse, MetricRow, Result, Run, Sweep, make_engine, upgrade
from service.study import StudyConflict, StudyError, bundle_tables, load_study, read_manifest, save_study
from service.sweep_records import create_sweep
from service.sweeps import expand
from workers.cli import app

from .conftest import pg_schema

MODELS = (Sweep, Run, Result, MetricRow, Artifact, ArtifactUse)
SCORES = {0: 60.0, 1: 75.0}  # seed -> normalized score of the two finished runs


@dataclass
class Source:
    engine: Engine
    root: Path
    sweep_id: int
    run_ids: list[int]  # seeds 0..3: succeeded, succeeded, running (leased), queued
    cfgs: dict[int, ExperimentConfig]


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def make_source(tmp: Path, idempotency_key: str | None = None) -> Source:
    """A store as a dispatcher leaves it mid-study: HiGoC on SAC data, 4 seeds; seeds 0 and 1
    finished (results, curves, all four stages recorded and their files written), seed 2 leased
    with a checkpoint of its policy beside where the policy will be, seed 3 still queued."""
    url = f"sqlite:///{tmp / 'source.db'}"
    upgrade(url)
    engine = make_engine(url)
    root = tmp / "source-artifacts"
    base = {"task": "roundabout", "preset": "smoke", "quality": "medium", "algo": "higoc", "label": "HiGoC"}
    base["data"] = {"behaviour": "sac"}
    cells = expand(base, {"seed": [0, 1, 2, 3]}, 10)
    request = {"name": "study", "base": base, "grid": {"seed": [0, 1, 2, 3]}}
    sweep_id, ids, _ = create_sweep(engine, "study", request, cells, idempotency_key)
    queue = RunQueue(engine)
    claimed = queue.claim("source-dispatcher", 600, limit=3, sweep_id=sweep_id)
    assert [c.id for c in claimed] == ids[:3]
    cfgs = {rid: cell.config for rid, cell in zip(ids, cells, strict=True)}
    behaviour = cfgs[ids[0]].behaviour_key()
    assert behaviour is not None
    _write(root / "behaviour" / f"{behaviour}.pt", b"sac run " + os.urandom(2000))
    _write(root / "behaviour" / f"{behaviour}.pt.lock", b"")  # a lock stays behind
    for seed, rid in enumerate(ids[:2]):
        keys = cfgs[rid].stage_keys()
        for kind, key in keys.items():
            assert key is not None
            path = store_artifact_path(root, kind, key)
            if not path.exists():
                _write(path, f"{kind} {key} ".encode() + os.urandom(3000))
                _write(path.with_name(path.name + ".metrics.json"), json.dumps([[f"{kind}/loss", 0, 1.0]]).encode())
                queue.record_artifact(kind, key, str(path), path.stat().st_size, rid)
            queue.mark_artifact_used(kind, key, rid)
        curve = [Metric(step, "curve/normalized_score", SCORES[seed] * step / 30) for step in (10, 20, 30)]
        curve += [Metric(step, "critic/loss", 10.0 / step + seed) for step in (10, 20, 30)]
        result = RunResult(SCORES[seed], SCORES[seed] / 2, 0.1, 0.0, 4, [SCORES[seed] / 2] * 4, {"seed": seed})
        assert queue.complete(rid, "source-dispatcher", result, curve)
    # seed 2: its dataset is shared with the others (recorded); its policy half trained
    running = cfgs[ids[2]].stage_keys()
    queue.mark_artifact_used("dataset", str(running["dataset"]), ids[2])
    policy = store_artifact_path(root, "policy", str(running["policy"]))
    _write(policy.with_name(policy.name + ".resume-step400.pt"), b"checkpoint " + os.urandom(1000))
    _write(root / "policy" / f".{policy.name}.x1y2.tmp", b"a torn temp file")  # never travels
    _write(root / "resume" / "policy" / str(running["policy"]) / "optimizer.pt", b"its optimiser " + os.urandom(500))
    finished = cfgs[ids[0]].policy_key()  # a finished policy's leftover checkpoint: stays with the policy
    _write(root / "resume" / "policy" / finished / "optimizer.pt", b"stale")
    return Source(engine, root, sweep_id, ids, cfgs)


def table_text(engine: Engine, sweep_id: int, metric: str = "normalized_score") -> str:
    runs = records.table_rows(engine, sweep_id, metric, ["quality", "horizon", "label", tables.PRECISION_FIELD])
    out = tables.render(tables.build_table(runs, metric, ["quality", "horizon"], ["label"], "std"), "markdown", 2)
    assert isinstance(out, str)
    return out


def counts(engine: Engine) -> dict[str, int]:
    with Session(engine) as s:
        return {m.__tablename__: int(s.scalar(select(func.count()).select_from(m)) or 0) for m in MODELS}


def files_under(root: Path) -> dict[str, bytes]:
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def fresh_store(tmp: Path, name: str) -> Engine:
    url = f"sqlite:///{tmp / f'{name}.db'}"
    upgrade(url)
    return make_engine(url)


@pytest.fixture()
def source(tmp_path: Path) -> Source:
    src = make_source(tmp_path)
    yield src
    src.engine.dispose()


def test_round_trip_gives_the_same_tables_curves_and_files(source: Source, tmp_path: Path) -> None:
    bundle = tmp_path / "studies" / "small"
    saved = save_study(source.engine, source.root, bundle, [source.sweep_id])
    manifest = read_manifest(bundle)
    assert bundle.stat().st_mode & 0o055  # readable by others, as the folders beside it
    assert manifest["format_version"] == 1 and manifest["rows"]["runs"] == 4
    assert set(saved.weights) == {"rows", "dataset", "behaviour", "evaluation", "policy"}
    assert saved.total_bytes == sum(e["size"] for e in manifest["files"].values())
    names = set(manifest["files"])
    assert not any(n.endswith((".lock", ".tmp")) for n in names)
    # without --with-policies: the finished policies and goal models stay, the checkpoint travels
    assert [n for n in names if n.startswith("artifacts/policy/")] == [
        f"artifacts/policy/{source.cfgs[source.run_ids[2]].policy_key()}.pt.resume-step400.pt"
    ]
    assert not any(n.startswith("artifacts/goal_model/") for n in names)
    running_policy = source.cfgs[source.run_ids[2]].policy_key()
    assert f"artifacts/resume/policy/{running_policy}/optimizer.pt" in names
    assert not any(source.cfgs[source.run_ids[0]].policy_key() in n for n in names)

    target = fresh_store(tmp_path, "target")
    target_root = tmp_path / "target-artifacts"
    loaded = load_study(target, target_root, bundle)
    tid = loaded.sweep_ids[source.sweep_id]
    assert table_text(target, tid) == table_text(source.engine, source.sweep_id)
    assert "67.50 ± 10.61" in table_text(target, tid)  # seeds 0 and 1: 60 and 75
    for name in ("curve/normalized_score", "critic/loss"):
        src_points = records.curve_points(source.engine, source.sweep_id, name)
        got = records.curve_points(target, tid, name)
        assert got == {loaded.run_ids[rid]: pts for rid, pts in src_points.items()}
        assert len(got) == 2
    # every bundled file landed where the target's dispatcher looks, byte for byte
    src_files, got_files = files_under(source.root), files_under(target_root)
    carried = {n.removeprefix("artifacts/") for n in names if n.startswith("artifacts/")}
    for rel in carried:
        assert got_files[rel] == src_files[rel]
    assert set(got_files) == carried
    # the stage records point at the target's root; the runs' uses are kept
    with Session(target) as s:
        paths = {(a.kind, a.key): a.path for a in s.scalars(select(Artifact))}
        assert len(paths) == 7  # one dataset shared by the seeds, two of each other stage (a SAC run has none)
        for (kind, key), path in paths.items():
            assert path == str(store_artifact_path(target_root.resolve(), kind, key))
        assert s.scalar(select(func.count()).select_from(ArtifactUse)) == 9
    # the tables straight from the bundle, no service: the same table
    (only,) = bundle_tables(bundle, ["quality", "horizon"], ["label"], digits=2)
    assert only.sweep_id == source.sweep_id and only.table == table_text(source.engine, source.sweep_id)


def test_with_policies_carries_the_models(source: Source, tmp_path: Path) -> None:
    saved = save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id], with_policies=True)
    names = set(read_manifest(tmp_path / "b")["files"])
    for rid in source.run_ids[:2]:
        keys = source.cfgs[rid].stage_keys()
        assert f"artifacts/policy/{keys['policy']}.pt" in names
        assert f"artifacts/goal_model/{keys['goal_model']}.pt" in names
    assert saved.weights["goal_model"] > 0


def test_saving_twice_gives_the_same_rows(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "a", [source.sweep_id])
    save_study(source.engine, source.root, tmp_path / "a", [source.sweep_id], force=True)
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    a, b = read_manifest(tmp_path / "a")["files"], read_manifest(tmp_path / "b")["files"]
    assert a == b  # gzip without a time stamp: the same study, the same bytes
    with pytest.raises(StudyError, match="--force"):
        save_study(source.engine, source.root, tmp_path / "a", [source.sweep_id])
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(StudyError, match="not a study bundle"):
        save_study(source.engine, source.root, tmp_path / "other", [source.sweep_id], force=True)
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"
    with pytest.raises(StudyError, match="sweep 999"):
        save_study(source.engine, source.root, tmp_path / "c", [999])


def test_loading_twice_adds_nothing(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    target = fresh_store(tmp_path, "target")
    first = load_study(target, tmp_path / "t", tmp_path / "b")
    assert first.added["runs"] == 4 and first.files_written > 0
    before, files = counts(target), files_under(tmp_path / "t")
    again = load_study(target, tmp_path / "t", tmp_path / "b")
    assert again.nothing_added, again.added
    assert counts(target) == before and files_under(tmp_path / "t") == files
    assert again.run_ids == first.run_ids and again.sweep_ids == first.sweep_ids


def test_run_ids_are_mapped_in_a_store_that_has_runs(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    target = fresh_store(tmp_path, "busy")
    cells = expand({"task": "roundabout", "preset": "smoke"}, {"seed": list(range(7))}, 10)
    create_sweep(target, "already here", {"name": "already here"}, cells, None)
    loaded = load_study(target, tmp_path / "t", tmp_path / "b")
    assert sorted(loaded.run_ids) == source.run_ids
    assert sorted(loaded.run_ids.values()) == [8, 9, 10, 11]
    with Session(target) as s:
        for src, tgt in loaded.run_ids.items():
            run = s.get(Run, tgt)
            assert run is not None and run.config_hash == source.cfgs[src].config_hash()
            assert run.config["seed"] == source.run_ids.index(src)
        assert s.scalar(select(func.count()).select_from(Run).where(Run.sweep_id == 1)) == 7


def test_unfinished_runs_come_in_queued(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    target = fresh_store(tmp_path, "target")
    loaded = load_study(target, tmp_path / "t", tmp_path / "b")
    ids = [loaded.run_ids[r] for r in source.run_ids]
    with Session(target) as s:
        runs = {r.id: r for r in s.scalars(select(Run))}
        assert [runs[i].status for i in ids] == [RunStatus.SUCCEEDED] * 2 + [RunStatus.QUEUED] * 2
        assert runs[ids[2]].lease_owner is None and runs[ids[2]].lease_expires_at is None
        assert runs[ids[2]].attempts == 0  # the attempt that was in flight on the other machine is not counted
        assert {r.run_id for r in s.scalars(select(Result))} == set(ids[:2])
    assert sorted(loaded.requeued) == ids[2:]
    claimed = RunQueue(target).claim("target-dispatcher", 60, limit=10)
    assert sorted(c.id for c in claimed) == ids[2:]
    # the source is untouched: its run is still leased to its own dispatcher
    with Session(source.engine) as s:
        assert s.get(Run, source.run_ids[2]).lease_owner == "source-dispatcher"  # type: ignore[union-attr]


def test_a_conflicting_stage_record_is_refused_and_nothing_imported(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    target = fresh_store(tmp_path, "target")
    root = tmp_path / "t"
    key = str(source.cfgs[source.run_ids[0]].dataset_key())
    other = store_artifact_path(root, "dataset", key)
    _write(other, b"another machine's dataset under the same key")
    RunQueue(target).record_artifact("dataset", key, str(other), other.stat().st_size, None)
    before, files = counts(target), files_under(root)
    with pytest.raises(StudyConflict, match=f"artifact dataset/{key}"):
        load_study(target, root, tmp_path / "b")
    assert counts(target) == before and files_under(root) == files
    assert not [p for p in root.rglob("*") if p.name.startswith(".")]  # no temp file left


def test_an_unrecorded_file_with_other_bytes_is_refused(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    target = fresh_store(tmp_path, "target")
    behaviour = source.cfgs[source.run_ids[0]].behaviour_key()
    _write(tmp_path / "t" / "behaviour" / f"{behaviour}.pt", b"a SAC run trained here")
    with pytest.raises(StudyConflict, match=f"behaviour run {behaviour}"):
        load_study(target, tmp_path / "t", tmp_path / "b")
    assert counts(target)["runs"] == 0 and counts(target)["sweeps"] == 0


def test_an_idempotency_key_on_another_request_is_refused(tmp_path: Path) -> None:
    src = make_source(tmp_path, idempotency_key="table1")
    try:
        save_study(src.engine, src.root, tmp_path / "b", [src.sweep_id])
    finally:
        src.engine.dispose()
    target = fresh_store(tmp_path, "target")
    cells = expand({"task": "roundabout", "preset": "smoke"}, {"seed": [0]}, 10)
    create_sweep(target, "mine", {"name": "mine"}, cells, "table1")
    before = counts(target)
    with pytest.raises(StudyConflict, match="idempotency key 'table1'"):
        load_study(target, tmp_path / "t", tmp_path / "b")
    assert counts(target) == before and not (tmp_path / "t").exists()


def test_a_run_that_finished_otherwise_is_refused(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    target = fresh_store(tmp_path, "target")
    loaded = load_study(target, tmp_path / "t", tmp_path / "b")
    with Session(target) as s, s.begin():  # the target's copy got another result (a test's edit)
        res = s.scalars(select(Result).where(Result.run_id == loaded.run_ids[source.run_ids[1]])).one()
        res.normalized_score = 1.0
    with pytest.raises(StudyConflict, match=f"run {source.run_ids[1]} of sweep .*normalized_score"):
        load_study(target, tmp_path / "t", tmp_path / "b")


def test_a_corrupted_artifact_is_refused_before_anything_is_written(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    key = source.cfgs[source.run_ids[0]].dataset_key()
    path = tmp_path / "b" / "artifacts" / "dataset" / f"{key}.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    target = fresh_store(tmp_path, "target")
    with pytest.raises(StudyError, match=f"artifacts/dataset/{key}.npz does not match the manifest"):
        load_study(target, tmp_path / "t", tmp_path / "b")
    assert counts(target) == dict.fromkeys(counts(target), 0)
    assert not (tmp_path / "t").exists()


def test_a_bundle_of_rows_edited_is_refused(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    rows = tmp_path / "b" / "rows" / "results.jsonl.gz"
    text = gzip.decompress(rows.read_bytes()).replace(b'"normalized_score":60.0', b'"normalized_score":99.0')
    rows.write_bytes(gzip.compress(text))
    with pytest.raises(StudyError, match="rows/results.jsonl.gz does not match"):
        bundle_tables(tmp_path / "b", ["quality"], ["label"])


def test_cli_save_load_tables(source: Source, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    runner = CliRunner()
    monkeypatch.setenv("HIGOC_DATABASE_URL", str(source.engine.url))
    monkeypatch.setenv("HIGOC_ARTIFACTS", str(source.root))
    saved = runner.invoke(app, ["study", "save", str(tmp_path / "b"), "--sweep", str(source.sweep_id)])
    assert saved.exit_code == 0, saved.output
    assert "dataset" in saved.output and "behaviour" in saved.output and "total" in saved.output
    total = read_manifest(tmp_path / "b")["files"]
    assert f"({len([n for n in total if n.startswith('artifacts/')])} artifact files)" in saved.output

    monkeypatch.setenv("HIGOC_DATABASE_URL", f"sqlite:///{tmp_path / 'new.db'}")
    monkeypatch.setenv("HIGOC_ARTIFACTS", str(tmp_path / "new-artifacts"))
    loaded = runner.invoke(app, ["study", "load", str(tmp_path / "b")])
    assert loaded.exit_code == 0, loaded.output
    first, last = source.run_ids[0], source.run_ids[-1]
    assert f"runs (bundle -> store): {first}-{last} -> 1-4" in loaded.output
    assert "queued for the dispatcher: 2 runs (3, 4)" in loaded.output
    again = runner.invoke(app, ["study", "load", str(tmp_path / "b")])
    assert again.exit_code == 0 and "nothing added" in again.output

    out = runner.invoke(app, ["study", "tables", str(tmp_path / "b"), "--digits", "2"])
    assert out.exit_code == 0, out.output
    assert out.output.rstrip("\n") == table_text(source.engine, source.sweep_id).rstrip("\n")
    bad = runner.invoke(app, ["study", "tables", str(tmp_path / "b"), "--sweep", "77"])
    assert bad.exit_code == 1 and "sweep 77: not in the bundle" in bad.output


@pytest.mark.postgres
def test_sqlite_to_postgresql_and_back(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    with pg_schema(f"study_{uuid.uuid4().hex[:10]}") as url:
        pg = make_engine(url)
        try:
            loaded = load_study(pg, tmp_path / "pg-artifacts", tmp_path / "b")
            tid = loaded.sweep_ids[source.sweep_id]
            assert table_text(pg, tid) == table_text(source.engine, source.sweep_id)
            got = records.curve_points(pg, tid, "critic/loss")
            want = records.curve_points(source.engine, source.sweep_id, "critic/loss")
            assert got == {loaded.run_ids[r]: p for r, p in want.items()}
            before = counts(pg)
            assert load_study(pg, tmp_path / "pg-artifacts", tmp_path / "b").nothing_added
            assert counts(pg) == before
            # and back: PostgreSQL -> a bundle -> a fresh SQLite store, the same table
            save_study(pg, tmp_path / "pg-artifacts", tmp_path / "back", [tid])
            back = fresh_store(tmp_path, "back")
            again = load_study(back, tmp_path / "back-artifacts", tmp_path / "back")
            assert table_text(back, again.sweep_ids[tid]) == table_text(source.engine, source.sweep_id)
            back.dispose()
        finally:
            pg.dispose()


def _rows(bundle: Path, name: str) -> list[dict[str, Any]]:
    return [
        json.loads(line) for line in gzip.decompress((bundle / "rows" / f"{name}.jsonl.gz").read_bytes()).splitlines()
    ]


def test_the_bundle_keeps_the_source_ids(source: Source, tmp_path: Path) -> None:
    save_study(source.engine, source.root, tmp_path / "b", [source.sweep_id])
    assert [r["id"] for r in _rows(tmp_path / "b", "runs")] == source.run_ids
    assert {r["run_id"] for r in _rows(tmp_path / "b", "results")} == set(source.run_ids[:2])
    assert len(_rows(tmp_path / "b", "metrics")) == 12


def test_study_docs_prints_a_pages_tables_from_the_bundle(
    source: Source, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`higoc study docs PAGE`: the block under a `<!-- higoc study tables ARGS -->` marker is
    what that command prints; `--check` fails on a stale page and passes on a fresh one."""
    runner = CliRunner()
    monkeypatch.setenv("HIGOC_DATABASE_URL", str(source.engine.url))
    monkeypatch.setenv("HIGOC_ARTIFACTS", str(source.root))
    assert runner.invoke(app, ["study", "save", str(tmp_path / "b"), "--sweep", str(source.sweep_id)]).exit_code == 0
    monkeypatch.chdir(tmp_path)
    page = tmp_path / "results.md"
    page.write_text(
        "# Results\n\n<!-- higoc study tables b --digits 2 -->\n| an old | table |\n<!-- end higoc -->\n\nThe end.\n",
        encoding="utf-8",
    )
    stale = runner.invoke(app, ["study", "docs", str(page), "--check"])
    assert stale.exit_code == 1 and "stale" in stale.output
    assert "| an old | table |" in page.read_text(encoding="utf-8")
    assert runner.invoke(app, ["study", "docs", str(page)]).exit_code == 0
    text = page.read_text(encoding="utf-8")
    table = runner.invoke(app, ["study", "tables", "b", "--digits", "2"]).output.rstrip()
    assert text == f"# Results\n\n<!-- higoc study tables b --digits 2 -->\n{table}\n<!-- end higoc -->\n\nThe end.\n"
    assert table == table_text(source.engine, source.sweep_id).rstrip("\n")
    assert runner.invoke(app, ["study", "docs", str(page), "--check"]).exit_code == 0
    page.write_text("<!-- higoc study tables missing-bundle -->\nx\n<!-- end higoc -->\n", encoding="utf-8")
    broken = runner.invoke(app, ["study", "docs", str(page)])
    assert broken.exit_code == 1 and "missing-bundle" in broken.output


def test_a_sac_run_travels_packed_where_it_has_a_packed_copy(source: Source, tmp_path: Path) -> None:
    """A SAC run's file holds its whole replay buffer (300 MB at 1M env steps); where the run has
    its packed copy (the buffer as its actions, higoc.artifacts.packed_path), the bundle carries
    that instead, and of a run still training, its packed checkpoint instead of the whole one."""
    behaviour = source.cfgs[source.run_ids[0]].behaviour_key()
    folder = source.root / "behaviour"
    whole = folder / f"{behaviour}.pt"
    _write(packed_path(whole), b"packed run " + os.urandom(200))
    values = source.cfgs[source.run_ids[3]].to_dict()
    other = ExperimentConfig.model_validate({**values, "data": {**values["data"], "seed": 7}})
    training = other.behaviour_key()
    assert training is not None and training != behaviour
    resume = folder / f"{training}.pt.resume.pt"
    _write(resume, b"whole checkpoint " + os.urandom(5000))
    _write(packed_path(resume), b"packed checkpoint " + os.urandom(100))
    _write(folder / f"{training}.pt.progress.json", b"{}")
    # the sweep's queued run now on data recorded from the SAC run still training
    with Session(source.engine) as s, s.begin():
        run = s.get(Run, source.run_ids[3])
        assert run is not None
        run.config = other.to_dict()

    bundle = tmp_path / "b"
    save_study(source.engine, source.root, bundle, [source.sweep_id])
    names = {n.removeprefix("artifacts/behaviour/") for n in read_manifest(bundle)["files"] if "/behaviour/" in n}
    assert names == {
        f"{behaviour}.packed.pt",
        f"{training}.pt.resume.packed.pt",
        f"{training}.pt.progress.json",
    }
    target_root = tmp_path / "target-artifacts"
    load_study(fresh_store(tmp_path, "target"), target_root, bundle)
    assert (target_root / "behaviour" / f"{behaviour}.packed.pt").read_bytes() == packed_path(whole).read_bytes()
    assert (target_root / "behaviour" / f"{training}.pt.resume.packed.pt").read_bytes() == packed_path(
        resume
    ).read_bytes()
    assert not (target_root / "behaviour" / f"{behaviour}.pt").exists()
