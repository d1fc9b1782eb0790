"""The service's `higoc` commands: sweep submit/show and table talk to the real uvicorn;
`higoc api` refuses a non-loopback address without a token."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from service.cli import is_loopback
from workers.cli import app

from .conftest import TOKEN, Server


@pytest.fixture()
def cli_env(server: Server, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIGOC_URL", server.url)
    monkeypatch.setenv("HIGOC_API_TOKEN", TOKEN)


def test_submit_show_table(cli_env: None, tmp_path: Path) -> None:
    sweep = {
        "name": "cli",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": [{"algo": "higoc", "horizon": [1, 3], "seed": [0, 1]}, {"algo": "cql", "seed": 0}],
    }
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(sweep))
    runner = CliRunner()
    out = runner.invoke(app, ["sweep", "submit", str(path), "--idempotency-key", "cli-once"])
    assert out.exit_code == 0, out.output
    first = json.loads(out.output.strip().splitlines()[-1])
    assert first["runs"] == 5
    again = runner.invoke(app, ["sweep", "submit", str(path), "--idempotency-key", "cli-once"])
    assert json.loads(again.output.strip().splitlines()[-1]) == first

    shown = runner.invoke(app, ["sweep", "show", str(first["id"])])
    assert shown.exit_code == 0 and "5 runs" in shown.output and "queued     5" in shown.output

    table = runner.invoke(
        app, ["table", str(first["id"]), "--rows", "horizon", "--cols", "label", "--format", "markdown"]
    )
    assert table.exit_code == 0, table.output
    assert "| horizon | higoc | cql |" in table.output and "| 1 | - | - |" in table.output
    latex = runner.invoke(app, ["table", str(first["id"]), "--format", "latex"])
    assert "\\begin{tabular}" in latex.output


def test_client_errors_are_readable(cli_env: None, tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "bad", "base": {"task": "roundabout"}, "grid": {"horizon": 0}}))
    out = CliRunner().invoke(app, ["sweep", "submit", str(bad)])
    assert out.exit_code == 1
    assert "HTTP 422" in out.output and "grid.horizon" in out.output and "greater than or equal to 1" in out.output
    missing = CliRunner().invoke(app, ["sweep", "show", "987654"])
    assert missing.exit_code == 1 and "HTTP 404" in missing.output
    txt = tmp_path / "sweep.txt"
    txt.write_text("{}")
    assert "expected a .json, .yaml" in CliRunner().invoke(app, ["sweep", "submit", str(txt)]).output


def test_token_needed_from_cli(server: Server, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HIGOC_URL", server.url)
    monkeypatch.delenv("HIGOC_API_TOKEN", raising=False)
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"name": "x", "base": {"task": "roundabout"}}))
    out = CliRunner().invoke(app, ["sweep", "submit", str(path)])
    assert out.exit_code == 1 and "HTTP 401" in out.output


def test_api_refuses_public_address_without_token(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("HIGOC_API_TOKEN", raising=False)
    monkeypatch.setenv("HIGOC_DATABASE_URL", f"sqlite:///{tmp_path / 'x.db'}")
    out = CliRunner().invoke(app, ["api", "--host", "0.0.0.0", "--port", "0"])
    assert out.exit_code == 1
    assert "refusing to listen on non-loopback address '0.0.0.0' without HIGOC_API_TOKEN" in out.output
    assert not (tmp_path / "x.db").exists()  # refused before touching anything
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.1.2.3") and not is_loopback("::")


def test_database_url_is_shown_without_its_password() -> None:
    from service.settings import Settings, redact_url

    url = "postgresql+psycopg://higoc:s3cret-pw@127.0.0.1:5432/higoc"
    shown = Settings(database_url=url).database_shown
    assert "s3cret-pw" not in shown and shown == "postgresql+psycopg://higoc:***@127.0.0.1:5432/higoc"
    assert redact_url("sqlite:///./var/higoc.db") == "sqlite:///./var/higoc.db"
