"""`higoc run CONFIG [--set field=value ...]`: train and evaluate one config locally, without the
service, and print the result as one JSON object on the last line.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import typer

from higoc.artifacts import RESULT_SCALARS
from higoc.config import ExperimentConfig, set_dotted


def load_config_file(path: Path) -> dict[str, Any]:
    """A config as a dict from a .yaml/.yml/.json file; ValueError naming the file otherwise."""
    import yaml

    if not path.is_file():
        raise ValueError(f"config: no such file {path}")
    text = path.read_text(encoding="utf-8")
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            data = json.loads(text)
        elif suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        else:
            raise ValueError(f"config: {path} must end in .yaml, .yml or .json")
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"config: {path} does not parse ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"config: {path} must hold one object (a mapping of fields)")
    return data


def apply_overrides(values: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``field=value`` strings (dotted fields; values parsed as YAML: 3, 0.5, true, cvae)."""
    import yaml

    out = dict(values)
    for item in overrides:
        field, sep, raw = item.partition("=")
        if not sep or not field.strip():
            raise ValueError(f"--set: {item!r} must look like field=value (e.g. policy.steps=2000)")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ValueError(f"--set {field}: value {raw!r} does not parse ({exc})") from exc
        set_dotted(out, field.strip(), value)
    return out


def _json_number(x: Any) -> Any:
    return None if isinstance(x, float) and not math.isfinite(x) else x


def register(app: typer.Typer) -> None:
    """Add `higoc run` to the top-level app."""

    @app.command("run")
    def run(
        config: Path = typer.Argument(..., help="experiment config, .yaml or .json"),
        set_: list[str] = typer.Option([], "--set", help="override a field: --set policy.steps=2000"),
        workdir: Path | None = typer.Option(None, "--workdir", help="default ./var/runs/<config_hash>"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bars on stderr"),
    ) -> None:
        """Train and evaluate one config locally; the last line is the result as JSON. Stopped
        (SIGTERM, a kill), the same command with the same --workdir resumes its policy stage."""
        from pydantic import ValidationError

        try:
            cfg = ExperimentConfig.model_validate(apply_overrides(load_config_file(config), set_))
        except ValidationError as exc:
            msgs = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'config'}: {e['msg']}" for e in exc.errors())
            typer.echo(f"invalid config: {msgs}", err=True)
            raise typer.Exit(2) from None
        except ValueError as exc:
            typer.echo(f"invalid config: {exc}", err=True)
            raise typer.Exit(2) from None

        from higoc.pipeline import Diverged, run_local
        from higoc.pipeline.resume import StageInterrupted

        wd = workdir if workdir is not None else Path("var") / "runs" / cfg.config_hash()
        typer.echo(f"run {cfg.config_hash()} ({cfg.algo} on {cfg.task}, preset {cfg.preset}) in {wd}", err=True)
        try:
            result = run_local(cfg, wd, progress=progress)
        except Diverged as exc:
            typer.echo(json.dumps({"error": str(exc), "diverged_at_step": exc.step}))
            raise typer.Exit(1) from None
        except StageInterrupted as exc:
            typer.echo(
                f"stopped by SIGTERM after step {exc.step}; its checkpoint is in {wd}: "
                "the same command with the same --workdir resumes it",
                err=True,
            )
            raise typer.Exit(128 + 15) from None
        typer.echo(f"stage wall times (s): {json.dumps(result.get('stage_times_s', {}))}", err=True)
        typer.echo(json.dumps({k: _json_number(result[k]) for k in RESULT_SCALARS}))
