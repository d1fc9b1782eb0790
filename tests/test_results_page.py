"""docs/results.md prints its tables from the study bundles under studies/: the page equals what
`higoc study docs` prints from them now, so it cannot drift from its data."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from workers.cli import app

REPO = Path(__file__).resolve().parents[1]


def test_the_results_page_is_what_its_bundles_print(monkeypatch: pytest.MonkeyPatch) -> None:
    page = REPO / "docs" / "results.md"
    text = page.read_text(encoding="utf-8")
    assert "<!-- higoc study tables studies/" in text, "the page prints no table from a bundle"
    monkeypatch.chdir(REPO)
    res = CliRunner().invoke(app, ["study", "docs", str(page), "--check"])
    assert res.exit_code == 0, f"{res.output}: run `higoc study docs docs/results.md` after saving the study"
    assert page.read_text(encoding="utf-8") == text  # --check changes nothing
