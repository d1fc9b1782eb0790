"""A study on disk (DESIGN.md "Long stages and studies"): sweeps, their runs, results, curves and
stage records, with the artifact files dear to rebuild, saved to a directory (a bundle) that
loads into any store (SQLite or PostgreSQL) and artifact root, so a study moves between machines
and docs print its tables straight from ``studies/<name>/``.

A bundle::

    manifest.json        format, format_version, the sweeps, row counts, weights, and every
                         file's sha256 and size (rows and artifacts)
    rows/<table>.jsonl.gz  sweeps, runs, results, metrics, artifacts, artifact_uses: one JSON
                         object per row, the source's ids kept, gzip'd (mtime 0: the same study
                         saves to the same bytes)
    artifacts/<kind>/... the files, as laid out under the artifact root: datasets, the SAC
                         behaviour runs (behaviour/; packed, their buffers as the actions, where
                         the run has its packed copy: higoc.artifacts.packed_path), evaluations, with --with-policies goal models
                         and policies, and every file beside an artifact whose name starts with its
                         key (its curve, checkpoints of an unfinished stage; resume/ likewise)

Loading is one transaction and never modifies or deletes a row of the target: a sweep already
there (the same idempotency key, or the same name, request and creation time) and its runs are
matched and kept as they are; anything that disagrees with what the target holds (a sweep's
idempotency key on another request, a finished run with another result, an artifact key whose
file has other bytes) is refused, naming it, before anything is written. Every file's sha256 is
checked against the manifest first; files are copied to temp names and renamed into place
before the commit. Runs unfinished in the source come in queued (a lease of another machine
means nothing here), so the dispatcher runs only them, reusing the imported stages.

Store and file code only: reads higoc.config for stage keys, no torch.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

from sqlalchemy import Engine, Table, insert, or_, select, text
from sqlalchemy.orm import Session

from higoc.artifacts import EXTENSIONS, RESULT_FIELDS, packed_path, store_artifact_path
from higoc.config import ExperimentConfig
from service.status import RunStatus
from service.store import (
    Artifact,
    ArtifactUse,
    Base,
    MetricRow,
    Result,
    Run,
    Sweep,
    UTCDateTime,
    db_now,
    utcnow,
    write_session,
)

FORMAT = "higoc-study"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
ROWS_DIR = "rows"
FILES_DIR = "artifacts"
BEHAVIOUR = "behaviour"  # <artifacts>/behaviour/<key>.pt: the SAC runs (higoc.pipeline.behaviour)
RESUME = "resume"  # <artifacts>/resume/...: checkpoints of stages, named by their keys
# the tables a bundle holds, in the order they load (each row's references come before it)
TABLES: tuple[str, ...] = ("sweeps", "runs", "results", "metrics", "artifacts", "artifact_uses")
DEFAULT_KINDS: frozenset[str] = frozenset({"dataset", BEHAVIOUR, "evaluation"})
MODEL_KINDS: frozenset[str] = frozenset({"goal_model", "policy"})
UNFINISHED: tuple[RunStatus, ...] = (RunStatus.QUEUED, RunStatus.RUNNING)
# one loader at a time on PostgreSQL (SQLite's BEGIN IMMEDIATE already serialises them): two
# loads of one bundle must not both find its sweep missing
LOAD_LOCK_KEY = 0x6869676F6373  # "higocs"
_CHUNK = 1 << 20


class StudyError(ValueError):
    """A bundle that cannot be saved or loaded: unreadable, of another format, a file whose
    bytes are not the manifest's, a sweep that does not exist."""


class StudyConflict(StudyError):
    """The bundle disagrees with what the target store or artifact root already holds."""


@dataclass(frozen=True)
class SavedStudy:
    path: Path
    sweeps: list[int]
    rows: dict[str, int]  # table -> rows written
    weights: dict[str, int]  # "rows" and each artifact kind -> bytes in the bundle
    files: int  # artifact files

    @property
    def total_bytes(self) -> int:
        return sum(self.weights.values())


@dataclass
class LoadedStudy:
    sweep_ids: dict[int, int] = field(default_factory=dict)  # source id -> target id
    run_ids: dict[int, int] = field(default_factory=dict)
    added: dict[str, int] = field(default_factory=lambda: dict.fromkeys(TABLES, 0))  # rows inserted
    files_written: int = 0
    bytes_written: int = 0
    requeued: list[int] = field(default_factory=list)  # target ids of runs unfinished in the source

    @property
    def nothing_added(self) -> bool:
        return not any(self.added.values()) and self.files_written == 0


# -- rows as JSON --------------------------------------------------------------------------


def _table(model: type[Base]) -> Table:
    table = model.__table__
    assert isinstance(table, Table)
    return table


def _encode(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.isoformat()
    if isinstance(value, RunStatus):
        return value.value
    return value


def _row_json(row: Mapping[str, Any], skip: tuple[str, ...] = ()) -> dict[str, Any]:
    return {k: _encode(v) for k, v in row.items() if k not in skip}


def _column_values(model: type[Base], row: Mapping[str, Any], skip: tuple[str, ...] = ("id",)) -> dict[str, Any]:
    """A bundle row as the values of an insert: the model's columns only, dates parsed."""
    out: dict[str, Any] = {}
    for col in _table(model).columns:
        if col.key in skip or col.key not in row:
            continue
        value = row[col.key]
        if value is not None and isinstance(col.type, UTCDateTime):
            value = datetime.fromisoformat(value)
        out[col.key] = value
    return out


def _jsonl_gz(rows: Iterable[Mapping[str, Any]]) -> bytes:
    buf = io.BytesIO()
    # mtime 0 and no file name: the same rows give the same bytes (a study kept in git)
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0) as gz:
        for row in rows:
            gz.write(json.dumps(row, sort_keys=True, separators=(",", ":")).encode("utf-8") + b"\n")
    return buf.getvalue()


def _read_jsonl_gz(data: bytes, name: str) -> list[dict[str, Any]]:
    try:
        lines = gzip.decompress(data).decode("utf-8").splitlines()
        rows = [json.loads(line) for line in lines if line]
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StudyError(f"{name}: unreadable ({exc})") from exc
    if not all(isinstance(r, dict) for r in rows):
        raise StudyError(f"{name}: every line must be a JSON object")
    return rows


def _sha256_file(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
            size += len(chunk)
    return h.hexdigest(), size


# -- which files travel ---------------------------------------------------------------------


@dataclass(frozen=True)
class _File:
    """One file of the bundle: where it lies in the source, its path under the artifact root
    (posix, relative), the stage it belongs to, and whether it is that stage's artifact itself
    (else a companion: its curve, a checkpoint)."""

    source: Path
    rel: str
    kind: str
    key: str
    main: bool


def _companions(folder: Path, keys: set[str]) -> dict[str, list[Path]]:
    """key -> the files under ``folder`` (any depth) one of whose path parts starts with the key:
    a stage's curve, checkpoints written beside it or in a folder of its own. Locks and temp
    files (hidden names) stay behind."""
    out: dict[str, list[Path]] = {}
    if not keys or not folder.is_dir():
        return out
    lengths = sorted({len(k) for k in keys})
    for dirpath, _, names in os.walk(folder):
        for name in names:
            path = Path(dirpath) / name
            parts = path.relative_to(folder).parts
            if name.startswith(".") or name.endswith((".lock", ".tmp")):
                continue
            for part in parts:
                hit = next((part[:n] for n in lengths if part[:n] in keys), None)
                if hit is not None:
                    out.setdefault(hit, []).append(path)
                    break
    for paths in out.values():
        paths.sort()
    return out


def _stage_keys(config: Mapping[str, Any]) -> tuple[dict[str, str | None], str | None]:
    """A stored config's stage keys and SAC behaviour key under the current code; none for a
    config this code no longer reads (its recorded artifacts still travel)."""
    try:
        cfg = ExperimentConfig.model_validate(dict(config))
        return cfg.stage_keys(), cfg.behaviour_key()
    except ValueError:
        return {}, None


def _plan_files(
    root: Path,
    artifacts: Sequence[Mapping[str, Any]],
    runs: Sequence[Mapping[str, Any]],
    kinds: frozenset[str],
) -> list[_File]:
    """The files a bundle carries: the recorded artifacts of ``kinds`` and their companions,
    the SAC behaviour runs the datasets were recorded from, and the companions (checkpoints)
    of every stage an unfinished run still has to build."""
    files: dict[str, _File] = {}

    def add(source: Path, folder: Path, kind: str, key: str, main: bool, under: str | None = None) -> None:
        rel = (PurePosixPath(under or kind) / PurePosixPath(*source.relative_to(folder).parts)).as_posix()
        if rel not in files:
            files[rel] = _File(source, rel, kind, key, main)

    wanted: dict[str, dict[str, Path]] = {}  # kind -> key -> folder whose companions travel
    recorded: set[tuple[str, str]] = set()
    for a in artifacts:
        recorded.add((a["kind"], a["key"]))
        if a["kind"] not in kinds:
            continue
        path = Path(a["path"])
        folder = path.parent
        if path.is_file():
            add(path, folder, a["kind"], a["key"], True)
        wanted.setdefault(a["kind"], {})[a["key"]] = folder
    for run in runs:
        stage_keys, behaviour = _stage_keys(run["config"])
        if behaviour is not None:
            folder = root / BEHAVIOUR
            main = folder / f"{behaviour}.pt"
            small = packed_path(main)  # the run with its buffer as its actions, where there is one
            if small.is_file():
                add(small, folder, BEHAVIOUR, behaviour, True)
            elif main.is_file():
                add(main, folder, BEHAVIOUR, behaviour, True)
            wanted.setdefault(BEHAVIOUR, {})[behaviour] = folder
        if run["status"] in UNFINISHED:
            for kind, key in stage_keys.items():
                if key is not None and (kind, key) not in recorded:
                    wanted.setdefault(kind, {})[key] = root / kind  # its checkpoints, if any
    for kind, by_key in wanted.items():
        folders: dict[Path, set[str]] = {}
        for key, folder in by_key.items():
            folders.setdefault(folder, set()).add(key)
        for folder, keys in folders.items():
            for key, paths in _companions(folder, keys).items():
                have = set(paths)
                for path in paths:
                    if kind == BEHAVIOUR and packed_path(path) in have:
                        continue  # a SAC run's file or checkpoint travels packed, not its buffer
                    add(path, folder, kind, key, False)
    # checkpoints kept in a resume/ folder of the root, under a part named by the stage's key
    kind_of = {key: kind for kind, by_key in wanted.items() for key in by_key}
    for key, paths in _companions(root / RESUME, set(kind_of)).items():
        for path in paths:
            add(path, root / RESUME, kind_of[key], key, False, under=RESUME)
    return sorted(files.values(), key=lambda f: f.rel)


# -- save -----------------------------------------------------------------------------------


def _read_rows(engine: Engine, sweep_ids: Sequence[int]) -> dict[str, list[dict[str, Any]]]:
    """The study's rows, read in one transaction (one snapshot of a store that may be running)."""
    bind = engine
    if engine.dialect.name == "postgresql":
        bind = engine.execution_options(isolation_level="REPEATABLE READ")
    sweeps_t, runs_t, results_t, metrics_t = _table(Sweep), _table(Run), _table(Result), _table(MetricRow)
    artifacts_t, uses_t = _table(Artifact), _table(ArtifactUse)
    with Session(bind) as s, s.begin():
        sweeps = [dict(r) for r in s.execute(select(sweeps_t).where(sweeps_t.c.id.in_(sweep_ids))).mappings()]
        missing = sorted(set(sweep_ids) - {int(r["id"]) for r in sweeps})
        if missing:
            raise StudyError(f"sweep {missing[0]}: no such sweep in the store")
        run_ids = select(runs_t.c.id).where(runs_t.c.sweep_id.in_(sweep_ids)).scalar_subquery()
        used = select(uses_t.c.artifact_id).where(uses_t.c.run_id.in_(run_ids)).scalar_subquery()

        def rows(table: Table, *where: Any) -> list[dict[str, Any]]:
            order = [table.c[c] for c in ("id", "artifact_id", "run_id") if c in table.c][:2]
            return [dict(r) for r in s.execute(select(table).where(*where).order_by(*order)).mappings()]

        return {
            "sweeps": sorted(sweeps, key=lambda r: int(r["id"])),
            "runs": rows(runs_t, runs_t.c.sweep_id.in_(sweep_ids)),
            "results": rows(results_t, results_t.c.run_id.in_(run_ids)),
            "metrics": rows(metrics_t, metrics_t.c.run_id.in_(run_ids)),
            "artifacts": rows(artifacts_t, or_(artifacts_t.c.id.in_(used), artifacts_t.c.built_by_run_id.in_(run_ids))),
            "artifact_uses": rows(uses_t, uses_t.c.run_id.in_(run_ids)),
        }


def save_study(
    engine: Engine,
    artifacts_root: str | Path,
    out_dir: str | Path,
    sweep_ids: Sequence[int],
    with_policies: bool = False,
    force: bool = False,
    keep_progress: bool = False,
) -> SavedStudy:
    """Write the sweeps ``sweep_ids`` of the store, with what a fresh machine needs to show the
    same tables and carry on, to the bundle ``out_dir`` (module docstring). ``with_policies``
    adds the goal models' and policies' files (their records always travel). The bundle is
    written beside ``out_dir`` and renamed into place; an existing bundle there is replaced
    only with ``force``, and a folder that is no bundle never. ``keep_progress`` (the saves of
    a running service) refuses to replace a bundle that the store has not caught up with: one
    holding a sweep the store lacks, or more results than the store holds for these sweeps
    (a fresh store that was never loaded from it, say)."""
    if not sweep_ids:
        raise StudyError("name at least one sweep (--sweep ID)")
    root = Path(artifacts_root).resolve()
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not (out / MANIFEST).is_file():
            raise StudyError(f"{out}: exists and is not a study bundle; choose another folder")
        if not force:
            raise StudyError(f"{out}: a study bundle is already there; pass --force to replace it")
    ids = sorted(set(int(i) for i in sweep_ids))
    tables = _read_rows(engine, ids)
    if keep_progress and (out / MANIFEST).is_file():
        _check_caught_up(read_manifest(out), tables, out)
    kinds = DEFAULT_KINDS | (MODEL_KINDS if with_policies else frozenset())
    files = _plan_files(root, tables["artifacts"], tables["runs"], kinds)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # a folder like any other (mkdtemp's is private): studies/ is shared
    try:
        manifest_files: dict[str, dict[str, Any]] = {}
        weights: dict[str, int] = {}
        hashes: dict[str, str] = {}  # rel -> sha256 of the artifact files copied
        for f in files:
            dest = tmp / FILES_DIR / f.rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            digest, size = _copy_hashing(f.source, dest)
            rel = f"{FILES_DIR}/{f.rel}"
            manifest_files[rel] = {"sha256": digest, "size": size, "kind": f.kind, "stage": f.key, "main": f.main}
            hashes[f.rel] = digest
            weights[f.kind] = weights.get(f.kind, 0) + size
        for a in tables["artifacts"]:
            art_rel = _artifact_rel(a)
            a["file"] = art_rel if art_rel in hashes else None
            a["sha256"] = hashes.get(art_rel) if art_rel is not None else None
        (tmp / ROWS_DIR).mkdir()
        counts: dict[str, int] = {}
        for name in TABLES:
            skip = ("id",) if name == "metrics" else ()
            data = _jsonl_gz(_row_json(r, skip) for r in tables[name])
            rel = f"{ROWS_DIR}/{name}.jsonl.gz"
            (tmp / rel).write_bytes(data)
            manifest_files[rel] = {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data), "kind": "rows"}
            weights["rows"] = weights.get("rows", 0) + len(data)
            counts[name] = len(tables[name])
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "created_at": utcnow().isoformat(),
            "source": {"database": engine.dialect.name, "artifacts": str(root)},
            "with_policies": with_policies,
            "sweeps": [
                {
                    "id": int(sw["id"]),
                    "name": sw["name"],
                    "runs": sum(r["sweep_id"] == sw["id"] for r in tables["runs"]),
                }
                for sw in tables["sweeps"]
            ],
            "rows": counts,
            "weights": dict(sorted(weights.items())),
            "files": dict(sorted(manifest_files.items())),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return SavedStudy(out, ids, counts, dict(sorted(weights.items())), len(files))


def _check_caught_up(manifest: Mapping[str, Any], tables: Mapping[str, list[dict[str, Any]]], out: Path) -> None:
    """StudyError unless the store's rows (``tables``) hold all that the bundle at ``out`` does:
    each of its sweeps (id and name) and at least as many results."""
    have = {(int(sw["id"]), str(sw["name"])) for sw in tables["sweeps"]}
    for sw in manifest.get("sweeps", []):
        if (int(sw["id"]), str(sw["name"])) not in have:
            raise StudyError(
                f"{out}: the bundle there holds sweep {sw['id']} ({sw['name']!r}), which this save leaves out "
                f"or the store lacks; load it first (higoc study load {out}) or save to another folder"
            )
    theirs, ours = int(manifest.get("rows", {}).get("results", 0)), len(tables["results"])
    if theirs > ours:
        raise StudyError(
            f"{out}: the bundle there holds {theirs} results, the store {ours} of these sweeps; "
            f"load it first (higoc study load {out}) or save to another folder"
        )


def _artifact_rel(a: Mapping[str, Any]) -> str | None:
    """An artifact record's file under the artifact root (``<kind>/<name>``)."""
    if a["kind"] not in EXTENSIONS:
        return None
    return f"{a['kind']}/{Path(a['path']).name}"


def _copy_hashing(source: Path, dest: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    size = 0
    with open(source, "rb") as src, open(dest, "wb") as dst:
        while chunk := src.read(_CHUNK):
            h.update(chunk)
            dst.write(chunk)
            size += len(chunk)
        dst.flush()
        os.fsync(dst.fileno())
    return h.hexdigest(), size


def _swap_into_place(tmp: Path, out: Path) -> None:
    if out.exists():
        old = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.old")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


# -- read a bundle --------------------------------------------------------------------------


def read_manifest(bundle: str | Path) -> dict[str, Any]:
    path = Path(bundle) / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise StudyError(f"{path}: not a study bundle ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise StudyError(f"{path}: not a study bundle (format {FORMAT!r} expected)")
    version = manifest.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise StudyError(f"{path}: format_version {version!r}; this code reads up to {FORMAT_VERSION}")
    if not isinstance(manifest.get("files"), dict):
        raise StudyError(f"{path}: no files listed")
    for rel in manifest["files"]:
        _safe_rel(rel, path)
    return manifest


def _safe_rel(rel: str, where: Path) -> PurePosixPath:
    """A path the manifest names, refused when it could leave the bundle or the artifact root."""
    p = PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts or not p.parts or "\\" in rel:
        raise StudyError(f"{where}: unsafe path {rel!r} in the manifest")
    return p


def verify_bundle(bundle: str | Path, manifest: Mapping[str, Any], only: Iterable[str] | None = None) -> None:
    """Every file the manifest lists (or those of ``only``) is there with its size and sha256;
    StudyError naming the first that is not."""
    bundle = Path(bundle)
    names = list(manifest["files"]) if only is None else list(only)
    for rel in names:
        entry = manifest["files"].get(rel)
        if entry is None:
            raise StudyError(f"{bundle}: {rel} is not in the manifest")
        path = bundle / rel
        try:
            digest, size = _sha256_file(path)
        except OSError as exc:
            raise StudyError(f"{bundle}: {rel} unreadable ({exc})") from exc
        if size != entry.get("size") or digest != entry.get("sha256"):
            raise StudyError(
                f"{bundle}: {rel} does not match the manifest (sha256 {digest[:12]}..., {size} bytes; "
                f"manifest {str(entry.get('sha256'))[:12]}..., {entry.get('size')} bytes): refusing to load"
            )


def read_rows(bundle: str | Path, manifest: Mapping[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """The bundle's rows per table (the files already checked against the manifest)."""
    bundle = Path(bundle)
    out: dict[str, list[dict[str, Any]]] = {}
    for name in TABLES:
        rel = f"{ROWS_DIR}/{name}.jsonl.gz"
        if rel not in manifest["files"]:
            raise StudyError(f"{bundle}: {rel} missing from the manifest")
        out[name] = _read_jsonl_gz((bundle / rel).read_bytes(), rel)
    return out


# -- load -----------------------------------------------------------------------------------


@dataclass
class _Copy:
    """A bundle file to write under the target root: first to ``tmp``, then renamed to ``dest``."""

    source: Path
    dest: Path
    sha256: str
    size: int
    tmp: Path | None = None
    placed: bool = False


def _target_hash(path: Path) -> str | None:
    try:
        return _sha256_file(path)[0]
    except OSError:
        return None


def _result_differs(bundle: Mapping[str, Any], have: Result) -> str | None:
    """The first of a result's fields (higoc.artifacts.RESULT_FIELDS) where the two differ."""
    return next((name for name in RESULT_FIELDS if bundle.get(name) != getattr(have, name)), None)


class _Loader:
    """One load: the plan and the inserts, inside the caller's transaction."""

    def __init__(self, s: Session, root: Path, bundle: Path, manifest: Mapping[str, Any], copy_files: bool) -> None:
        self.s = s
        self.root = root
        self.bundle = bundle
        self.manifest = manifest
        self.copy_files = copy_files
        self.out = LoadedStudy()
        self.copies: dict[Path, _Copy] = {}
        self.new_runs: set[int] = set()  # source ids of runs inserted now
        self.artifact_ids: dict[int, int] = {}  # source artifact id -> target id
        self.existing_stages: set[tuple[str, str]] = set()  # (kind, key) the target already recorded

    def load(self, rows: Mapping[str, list[dict[str, Any]]]) -> LoadedStudy:
        now = db_now(self.s)
        for sw in rows["sweeps"]:
            self._sweep(sw)
        results = {int(r["run_id"]): r for r in rows["results"]}
        for run in rows["runs"]:
            self._run(run, results.get(int(run["id"])), now)
        for res in rows["results"]:
            if int(res["run_id"]) in self.new_runs:
                values = _column_values(Result, res)
                values["run_id"] = self.out.run_ids[int(res["run_id"])]
                self.s.execute(insert(Result), [values])
                self.out.added["results"] += 1
        metrics = []
        for m in rows["metrics"]:
            if int(m["run_id"]) in self.new_runs:
                values = _column_values(MetricRow, m)
                values["run_id"] = self.out.run_ids[int(m["run_id"])]
                metrics.append(values)
        if metrics:
            self.s.execute(insert(MetricRow), metrics)
            self.out.added["metrics"] += len(metrics)
        for a in rows["artifacts"]:
            self._artifact(a)
        for use in rows["artifact_uses"]:
            self._use(use)
        if self.copy_files:
            self._plan_loose_files()
        return self.out

    def _sweep(self, sw: Mapping[str, Any]) -> None:
        src = int(sw["id"])
        key = sw.get("idempotency_key")
        created = datetime.fromisoformat(sw["created_at"])
        if key is not None:
            found = self.s.scalars(select(Sweep).where(Sweep.idempotency_key == key)).one_or_none()
            if found is not None and (found.request_hash != sw["request_hash"] or found.name != sw["name"]):
                raise StudyConflict(
                    f"sweep {src} ({sw['name']!r}): idempotency key {key!r} is sweep {found.id} "
                    f"({found.name!r}) in the store, with a different request"
                )
        else:
            found = self.s.scalars(
                select(Sweep)
                .where(
                    Sweep.idempotency_key.is_(None),
                    Sweep.name == sw["name"],
                    Sweep.request_hash == sw["request_hash"],
                    Sweep.created_at == created,
                )
                .order_by(Sweep.id)
                .limit(1)
            ).one_or_none()
        if found is not None:
            self.out.sweep_ids[src] = found.id
            return
        values = _column_values(Sweep, sw)
        new_id = self.s.execute(insert(Sweep).returning(Sweep.id), [values]).scalar_one()
        self.out.sweep_ids[src] = int(new_id)
        self.out.added["sweeps"] += 1

    def _run(self, run: Mapping[str, Any], result: Mapping[str, Any] | None, now: datetime) -> None:
        src = int(run["id"])
        sweep_id = self.out.sweep_ids[int(run["sweep_id"])]
        found = self.s.scalars(
            select(Run).where(Run.sweep_id == sweep_id, Run.config_hash == run["config_hash"])
        ).one_or_none()
        if found is not None:
            self._check_same_run(src, run, result, found)
            self.out.run_ids[src] = found.id
            return
        values = _column_values(Run, run)
        values.update(sweep_id=sweep_id, lease_owner=None, lease_expires_at=None)  # no lease of another machine
        status = RunStatus(run["status"])
        if status in UNFINISHED:
            values["run_after"] = now
            if status == RunStatus.RUNNING:
                if run.get("cancel_requested"):  # what its dispatcher would have done on release
                    values.update(status=RunStatus.CANCELLED, finished_at=now)
                else:  # its attempt in flight never finished: not counted (RunQueue.release)
                    values.update(status=RunStatus.QUEUED, attempts=max(int(run["attempts"]) - 1, 0))
        new_id = int(self.s.execute(insert(Run).returning(Run.id), [values]).scalar_one())
        self.out.run_ids[src] = new_id
        self.new_runs.add(src)
        self.out.added["runs"] += 1
        if values["status"] == RunStatus.QUEUED:
            self.out.requeued.append(new_id)

    def _check_same_run(self, src: int, run: Mapping[str, Any], result: Mapping[str, Any] | None, found: Run) -> None:
        """A run the target already has: fine when the bundle knows no more than the target
        (the same result, or none yet); refused when the two finished differently."""
        name = f"run {src} of sweep {run['sweep_id']} (config {run['config_hash'][:12]}, store run {found.id})"
        if result is None:
            return
        have = self.s.scalars(select(Result).where(Result.run_id == found.id)).one_or_none()
        if have is None:
            raise StudyConflict(
                f"{name}: succeeded in the bundle with a result, {found.status} without one in the store"
            )
        differs = _result_differs(result, have)
        if differs is not None:
            raise StudyConflict(f"{name}: its result's {differs} differs from the store's")

    def _artifact(self, a: Mapping[str, Any]) -> None:
        kind, key = a["kind"], a["key"]
        file_rel = a.get("file")
        found = self.s.scalars(select(Artifact).where(Artifact.kind == kind, Artifact.key == key)).one_or_none()
        if found is not None:
            self.existing_stages.add((kind, key))
            self.artifact_ids[int(a["id"])] = found.id
            if file_rel is None:
                return  # a record alone: nothing to compare, the target's stands
            have = _target_hash(Path(found.path))
            if have is not None and have != a["sha256"]:
                raise StudyConflict(
                    f"artifact {kind}/{key}: the store's file {found.path} has other bytes than the bundle's "
                    f"(sha256 {have[:12]}... against {str(a['sha256'])[:12]}...)"
                )
            canonical = self.root / PurePosixPath(file_rel)
            if have is None and self.copy_files and Path(found.path).resolve() == canonical.resolve():
                self._copy(file_rel, canonical)  # the record is there, its file was lost: put it back
            return
        if file_rel is not None:
            dest = self.root / PurePosixPath(file_rel)
            if self.copy_files:
                self._place_main(file_rel, dest, f"artifact {kind}/{key}")
        else:
            dest = store_artifact_path(self.root, kind, key) if kind in EXTENSIONS else self.root / kind / key
        values = _column_values(Artifact, a)
        values["path"] = str(dest)
        by = a.get("built_by_run_id")
        values["built_by_run_id"] = self.out.run_ids.get(int(by)) if by is not None else None
        new_id = int(self.s.execute(insert(Artifact).returning(Artifact.id), [values]).scalar_one())
        self.artifact_ids[int(a["id"])] = new_id
        self.out.added["artifacts"] += 1

    def _use(self, use: Mapping[str, Any]) -> None:
        art = self.artifact_ids.get(int(use["artifact_id"]))
        run = self.out.run_ids.get(int(use["run_id"]))
        if art is None or run is None:
            return
        if self.s.get(ArtifactUse, (art, run)) is not None:
            return
        values = _column_values(ArtifactUse, use, skip=())
        values.update(artifact_id=art, run_id=run)
        self.s.execute(insert(ArtifactUse), [values])
        self.out.added["artifact_uses"] += 1

    def _place_main(self, file_rel: str, dest: Path, what: str) -> None:
        """A stage's own file: copied when absent, left when the same bytes are there, refused
        when other bytes are (never overwritten)."""
        entry = self.manifest["files"][f"{FILES_DIR}/{file_rel}"]
        have = _target_hash(dest)
        if have is None:
            self._copy(file_rel, dest)
        elif have != entry["sha256"]:
            raise StudyConflict(
                f"{what}: {dest} is already there with other bytes (sha256 {have[:12]}... against the "
                f"bundle's {entry['sha256'][:12]}...)"
            )

    def _plan_loose_files(self) -> None:
        """The files no record names: SAC behaviour runs (as a stage's own file) and the
        companions (curves, checkpoints), copied only where the target has none and has not
        recorded their stage already (its checkpoints there are its own, maybe further on)."""
        for rel, entry in self.manifest["files"].items():
            if not rel.startswith(f"{FILES_DIR}/") or entry.get("kind") == "rows":
                continue
            file_rel = rel[len(FILES_DIR) + 1 :]
            dest = self.root / PurePosixPath(file_rel)
            if dest in self.copies:
                continue
            stage = (str(entry.get("kind")), str(entry.get("stage")))
            if entry.get("main"):
                if stage[0] == BEHAVIOUR:
                    self._place_main(file_rel, dest, f"behaviour run {stage[1]}")
                continue  # a recorded artifact's file: placed (or not) with its record
            if stage in self.existing_stages or dest.exists():
                continue
            self._copy(file_rel, dest)

    def _copy(self, file_rel: str, dest: Path) -> None:
        entry = self.manifest["files"][f"{FILES_DIR}/{file_rel}"]
        self.copies[dest] = _Copy(
            self.bundle / FILES_DIR / PurePosixPath(file_rel), dest, entry["sha256"], entry["size"]
        )


def _write_temps(copies: Iterable[_Copy]) -> None:
    """Copy each file to a temp name beside its destination, checking its bytes again."""
    for c in copies:
        c.dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{c.dest.name}.", suffix=".tmp", dir=c.dest.parent)
        os.close(fd)
        c.tmp = Path(tmp)
        digest, size = _copy_hashing(c.source, c.tmp)
        if digest != c.sha256 or size != c.size:
            raise StudyError(f"{c.source}: changed while it was loaded (sha256 {digest[:12]}...)")


def _place(copies: Iterable[_Copy]) -> None:
    for c in copies:
        assert c.tmp is not None
        if c.dest.exists():  # appeared since the plan (a build here): keep it, never overwrite
            raise StudyConflict(f"{c.dest}: appeared while the study was loaded; load again")
        os.replace(c.tmp, c.dest)
        c.placed = True


def _undo(copies: Iterable[_Copy]) -> None:
    for c in copies:
        for path in (c.tmp, c.dest if c.placed else None):
            if path is not None:
                try:
                    os.unlink(path)
                except FileNotFoundError:
                    pass


def load_study(
    engine: Engine, artifacts_root: str | Path, bundle_dir: str | Path, copy_files: bool = True
) -> LoadedStudy:
    """Import the bundle ``bundle_dir`` into the store and, with ``copy_files``, its files into
    ``artifacts_root``: all of it or nothing (module docstring). Loading a bundle again adds
    nothing. StudyError before anything is written for a file that is not the manifest's;
    StudyConflict, naming the key, for what disagrees with the target."""
    bundle = Path(bundle_dir)
    manifest = read_manifest(bundle)
    rows_files = [f"{ROWS_DIR}/{name}.jsonl.gz" for name in TABLES]
    verify_bundle(bundle, manifest, None if copy_files else [r for r in rows_files if r in manifest["files"]])
    rows = read_rows(bundle, manifest)
    root = Path(artifacts_root).resolve()
    copies: list[_Copy] = []
    try:
        with write_session(engine) as s:
            if s.get_bind().dialect.name == "postgresql":
                s.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": LOAD_LOCK_KEY})
            loader = _Loader(s, root, bundle, manifest, copy_files)
            out = loader.load(rows)
            copies = list(loader.copies.values())
            _write_temps(copies)
            _place(copies)
            s.flush()
    except BaseException:
        _undo(copies)
        raise
    out.files_written = len(copies)
    out.bytes_written = sum(c.size for c in copies)
    return out


# -- tables straight from a bundle ------------------------------------------------------------


@dataclass(frozen=True)
class BundleTable:
    sweep_id: int  # the source's id, as the bundle keeps it
    name: str
    table: str | dict[str, Any]  # tables.render's output


@contextmanager
def _bundle_store(
    bundle_dir: str | Path, sweeps: Sequence[int]
) -> Iterator[tuple[Engine, LoadedStudy, dict[int, str]]]:
    """The bundle loaded into a temporary SQLite store (no artifacts copied): its engine, the
    load's id maps and the bundle's sweeps (source id -> name). StudyError for a sweep id the
    bundle lacks."""
    from service.store import make_engine, upgrade

    manifest = read_manifest(bundle_dir)
    known = {int(sw["id"]): str(sw["name"]) for sw in manifest.get("sweeps", [])}
    unknown = [i for i in sweeps if i not in known]
    if unknown:
        raise StudyError(f"sweep {unknown[0]}: not in the bundle (it holds {', '.join(map(str, known)) or 'none'})")
    with tempfile.TemporaryDirectory(prefix="higoc-study-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'study.db'}"
        upgrade(url)
        engine = make_engine(url)
        try:
            yield engine, load_study(engine, Path(tmp) / "artifacts", bundle_dir, copy_files=False), known
        finally:
            engine.dispose()


def bundle_tables(
    bundle_dir: str | Path,
    rows: Sequence[str],
    cols: Sequence[str],
    metric: str = "normalized_score",
    fmt: str = "markdown",
    digits: int | None = None,
    interval: str = "std",
    mix_precisions: bool = False,
    sweeps: Sequence[int] = (),
) -> list[BundleTable]:
    """The ablation table of each sweep of a bundle (or of ``sweeps``, source ids), computed as
    `GET /sweeps/{id}/table` computes it, from the bundle loaded into a temporary SQLite store:
    no service, no artifacts copied."""
    from service import records, tables

    with _bundle_store(bundle_dir, sweeps) as (engine, loaded, known):
        out = []
        for src in sweeps or sorted(known):
            runs = records.table_rows(engine, loaded.sweep_ids[src], metric, [*rows, *cols, tables.PRECISION_FIELD])
            mixed = tables.mixed_precisions(runs, metric, rows, cols)
            if mixed and not mix_precisions:
                raise StudyError(
                    f"sweep {src}: its runs computed in {' and '.join(mixed)} ({tables.PRECISION_FIELD}); "
                    f"put {tables.PRECISION_FIELD} in rows or cols, or pass --mix-precisions"
                )
            table = tables.build_table(runs, metric, list(rows), list(cols), interval)
            out.append(BundleTable(src, known[src], tables.render(table, fmt, digits)))
        return out


@dataclass(frozen=True)
class CellComparison:
    """a - b in one cell of a bundle's comparison (``cell``: the values of its ``by`` fields;
    None for the cells that pair, together): service.analysis.compare's output, or why there is none."""

    cell: tuple[Any, ...] | None
    result: dict[str, Any] | None
    missing: str | None  # "no HiGoC result yet", ... when result is None


def bundle_comparisons(
    bundle_dir: str | Path,
    field: str,
    a: str,
    b: str,
    by: Sequence[str],
    metric: str = "normalized_score",
    reps: int = 10_000,
    level: float = 0.95,
    sweeps: Sequence[int] = (),
) -> list[CellComparison]:
    """``a - b`` on ``metric`` in every cell of the ``by`` fields (their values over the runs of
    ``sweeps``, every sweep of the bundle by default, finished or not), as `GET /sweeps/{id}/
    compare` computes it (runs paired by seed within a cell; service.analysis.compare) over the
    seeds both sides have there, so each side's mean is over the runs that pair, and last
    over every cell together (a seed's difference averaged over the cells that pair it). The
    runs of several sweeps are pooled, so a variant in a sweep of its own (Table III's terminal
    value) compares with the runs of another. From the bundle loaded into a temporary store."""
    from service import analysis, records
    from service.fields import TABLE_FIELDS, ordered_keys

    with _bundle_store(bundle_dir, sweeps) as (engine, loaded, known):
        rows = [
            r
            for src in sweeps or sorted(known)
            for r in records.table_rows(engine, loaded.sweep_ids[src], metric, list(TABLE_FIELDS))
        ]

    def scored_seeds(runs: list[dict[str, Any]], value: str) -> set[int]:
        """The seeds of ``runs`` at ``field`` = value that have a result."""
        return {r["seed"] for r in runs if analysis.value_label(r.get(field)) == value and r.get(metric) is not None}

    def one(cell: tuple[Any, ...] | None, runs: list[dict[str, Any]]) -> CellComparison:
        lacking = [v for v in (a, b) if not scored_seeds(runs, v)]
        if lacking:
            return CellComparison(cell, None, f"no {' or '.join(lacking)} result yet")
        try:
            return CellComparison(cell, analysis.compare(runs, field, a, b, metric, reps, level), None)
        except ValueError as exc:  # nothing pairs yet, or the pairs span labels (analysis.compare)
            reason = str(exc) if str(exc).startswith("pool:") else f"no seed of {a} paired with one of {b} yet"
            return CellComparison(cell, None, reason)

    def paired_seeds_only(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """A cell's runs at the seeds both sides have a result for (so each side's mean is
        over the runs its difference pairs), or all of them while a side has none."""
        common = scored_seeds(runs, a) & scored_seeds(runs, b)
        return [r for r in runs if r["seed"] in common] if common else runs

    sides = [r for r in rows if analysis.value_label(r.get(field)) in (a, b)]
    keys = ordered_keys(tuple(r.get(f) for f in by) for r in sides)
    cells = {k: paired_seeds_only([r for r in sides if tuple(r.get(f) for f in by) == k]) for k in keys}
    out = [one(k, runs) for k, runs in cells.items()]
    return [*out, one(None, [r for runs in cells.values() for r in runs])]


def bundle_summary(bundle_dir: str | Path) -> dict[str, Any]:
    """What a bundle holds, from its manifest: sweeps, row counts, weights per kind."""
    m = read_manifest(bundle_dir)
    return {k: m.get(k) for k in ("format_version", "created_at", "sweeps", "rows", "weights", "with_policies")}
