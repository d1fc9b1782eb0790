"""Service commands of the `higoc` script: api, db upgrade, sweep submit/show, table."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this layer's commands to the top-level app (workers/cli.py)."""
