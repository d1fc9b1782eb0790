"""Science commands of the `higoc` script: `higoc collect` (data) and `higoc run` (one config)."""

from __future__ import annotations

import typer

from higoc import commands_data, commands_run


def register(app: typer.Typer) -> None:
    """Add this layer's commands to the top-level app (workers/cli.py)."""
    commands_data.register(app)
    commands_run.register(app)
