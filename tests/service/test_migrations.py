"""Alembic migrations: upgrade from an empty database to head and downgrade to base, on
SQLite and PostgreSQL; `higoc db upgrade` from any working directory."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import inspect, text
from typer.testing import CliRunner

from service.store import Base, current_revision, downgrade, make_engine, upgrade

TABLES = {"sweeps", "runs", "results", "metrics", "artifacts", "artifact_uses"}


def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_upgrade_from_empty_and_downgrade_to_base(db_url: str) -> None:
    # db_url arrives migrated; take it down to base first, then up again
    assert current_revision(db_url) == "0002"
    assert _tables(db_url) == TABLES == set(Base.metadata.tables)
    downgrade(db_url, "base")
    assert _tables(db_url) == set()
    assert current_revision(db_url) is None
    upgrade(db_url)
    upgrade(db_url)  # idempotent at head
    assert _tables(db_url) == TABLES
    engine = make_engine(db_url)
    try:
        cols = {c["name"] for c in inspect(engine).get_columns("runs")}
        assert {"lease_owner", "lease_expires_at", "run_after", "cancel_requested", "group_key"} <= cols
        uniques = {tuple(u["column_names"]) for u in inspect(engine).get_unique_constraints("results")}
        assert ("run_id",) in uniques
    finally:
        engine.dispose()


def test_sqlite_pragmas(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'nested' / 'dir' / 'p.db'}"  # the directory is created
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
            assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
            assert conn.execute(text("PRAGMA busy_timeout")).scalar() == 30000
    finally:
        engine.dispose()


def test_db_upgrade_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from workers.cli import app

    db = tmp_path / "cli.db"
    monkeypatch.chdir(tmp_path)  # migrations are found from any working directory
    monkeypatch.setenv("HIGOC_DATABASE_URL", f"sqlite:///{db}")
    result = CliRunner().invoke(app, ["db", "upgrade"])
    assert result.exit_code == 0, result.output
    assert "revision 0002" in result.output
    assert _tables(f"sqlite:///{db}") == TABLES


def test_concurrent_upgrades_of_a_fresh_database_both_succeed(db_url: str) -> None:
    # the API and every dispatcher upgrade at start; on a fresh database they must not race
    # to create the same tables (PostgreSQL: an advisory lock; SQLite: BEGIN IMMEDIATE)
    import threading

    downgrade(db_url, "base")
    assert _tables(db_url) == set()
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def go() -> None:
        try:
            start.wait()
            upgrade(db_url)
        except BaseException as exc:  # noqa: BLE001 - the test reports any failure
            errors.append(exc)

    threads = [threading.Thread(target=go) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert errors == []
    assert _tables(db_url) == TABLES and current_revision(db_url) == "0002"
