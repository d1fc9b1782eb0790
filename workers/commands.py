"""Worker commands of the `higoc` script: dispatcher, serve, demo.

Heavy imports (ray, torch, uvicorn) stay inside the command bodies so `higoc --help` and
`higoc api` start without them.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

if TYPE_CHECKING:
    from workers.study_saver import SaveSettings

NumCpus = Annotated[
    Optional[int],
    typer.Option("--num-cpus", min=1, help="CPUs of the local Ray (default: HIGOC_NUM_CPUS, then all)"),
]
LeaseS = Annotated[float, typer.Option("--lease", min=1.0, help="run lease in seconds; renewed every third")]
SaveSpecs = Annotated[
    Optional[list[str]],
    typer.Option(
        "--save",
        help="DIR=ID[,ID...]: save these sweeps to the study bundle DIR at the start, every --save-every "
        "seconds and at the stop (what `higoc study save` writes; a fresh machine carries on with "
        "`higoc study load DIR`); repeatable, a bundle each",
    ),
]
SaveEvery = Annotated[float, typer.Option("--save-every", help="seconds between the saves of --save")]


def _save_settings(specs: Optional[list[str]], every: float) -> SaveSettings | None:
    from workers.study_saver import SaveSettings

    try:
        return SaveSettings.of(specs, every)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None


def register(app: typer.Typer) -> None:
    """Add this layer's commands to the top-level app (workers/cli.py)."""

    @app.command("dispatcher")
    def dispatcher(
        num_cpus: NumCpus = None,
        lease: LeaseS = 60.0,
        max_runs: Annotated[
            Optional[int], typer.Option(min=1, help="most runs held at once (default: 2 per Ray CPU)")
        ] = None,
        retry_base: Annotated[
            float, typer.Option(min=0.0, help="backoff of a failed run's first retry, seconds")
        ] = 5.0,
        pipeline: Annotated[
            Optional[str], typer.Option(help="module:attribute of a Pipeline (default: higoc.pipeline)")
        ] = None,
        log_level: Annotated[str, typer.Option(help="debug | info | warning")] = "info",
        save: SaveSpecs = None,
        save_every: SaveEvery = 1800.0,
    ) -> None:
        """Run queued runs on Ray (RAY_ADDRESS, or a local loopback Ray) until SIGTERM/SIGINT."""
        from workers.serve import run_dispatcher, setup_logging

        saving = _save_settings(save, save_every)
        setup_logging(log_level)
        try:
            run_dispatcher(num_cpus, lease, max_runs, pipeline, retry_base, save=saving)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None

    @app.command("serve")
    def serve(
        host: Annotated[str, typer.Option(help="address to listen on")] = "127.0.0.1",
        port: Annotated[int, typer.Option(min=1, max=65535)] = 8000,
        num_cpus: NumCpus = None,
        lease: LeaseS = 60.0,
        log_level: Annotated[str, typer.Option(help="debug | info | warning")] = "info",
        save: SaveSpecs = None,
        save_every: SaveEvery = 1800.0,
    ) -> None:
        """API, dispatcher and a local Ray on this machine, in one command; Ctrl-C stops all."""
        from workers.serve import run_serve, setup_logging

        saving = _save_settings(save, save_every)
        setup_logging(log_level)
        try:
            run_serve(host, port, num_cpus, lease, log_level, save=saving)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None

    @app.command("demo")
    def demo(
        sweep: Annotated[Optional[Path], typer.Option(help="sweep file (default: examples/demo-sweep.json)")] = None,
        port: Annotated[int, typer.Option(min=0, max=65535, help="0: any free port")] = 8000,
        num_cpus: NumCpus = None,
        timeout: Annotated[float, typer.Option(min=1.0, help="give up after this many seconds")] = 3600.0,
    ) -> None:
        """A small real ablation on the roundabout, end to end: serve, submit, watch, tables."""
        from workers.demo import run_demo

        raise typer.Exit(run_demo(sweep, port, num_cpus, timeout))
