"""`higoc render RUN`: one evaluation episode of a run's policy as a GIF or MP4;
`higoc plot value-map RUN` and `higoc plot subgoals RUN [--against RUN2]`: the paper's
pictures of what it learned (higoc.viz).

RUN is a `higoc run` work directory (or its evaluation-<key>.json); the `higoc` script adds
the service's run ids (workers/cli.py passes a locator that reads the store). Without --out a
picture goes to the run's media folder, which the dashboard's run page shows. Heavy imports
stay inside the command bodies.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

if TYPE_CHECKING:
    from higoc.viz.runs import RunFiles

RunLocator = Callable[[str], "RunFiles"]
RunArg = Annotated[str, typer.Argument(help="a run: its id in the service, or a `higoc run` work directory")]


def local_locator(run: str) -> RunFiles:
    """RUN as a path: a `higoc run` work directory or its evaluation-<key>.json."""
    from higoc.viz.runs import RunNotFound, local_run

    if run.isdigit() and not Path(run).exists():
        raise RunNotFound(f"run {run}: a run id needs the service's store (the `higoc` script's locator)")
    return local_run(Path(run))


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=1)


def _plot_group(app: typer.Typer) -> typer.Typer:
    """The `plot` group the service layer registered, or a new one."""
    for group in app.registered_groups:
        if group.name == "plot" and group.typer_instance is not None:
            return group.typer_instance
    plot_app = typer.Typer(no_args_is_help=True, help="Pictures of one run.")
    app.add_typer(plot_app, name="plot")
    return plot_app


def register(app: typer.Typer, locate: RunLocator | None = None) -> None:
    """Add `higoc render` to the app and value-map and subgoals to its `plot` group."""
    find = locate or local_locator

    def resolve(run: str) -> RunFiles:
        from higoc.viz.runs import RunNotFound

        try:
            return find(run)
        except RunNotFound as exc:
            _fail(str(exc))
            raise  # unreachable: _fail exits

    @app.command("render")
    def render(
        run: RunArg,
        episode: Annotated[int, typer.Option(min=0, help="evaluation episode (0-based), re-run from its seed")] = 0,
        out: Annotated[
            Optional[Path], typer.Option("--out", "-o", help="F.gif or F.mp4 (default: the run's media folder)")
        ] = None,
        progress: Annotated[bool, typer.Option(help="progress bar over the episodes re-run")] = False,
    ) -> None:
        """One evaluation episode of a run's stored policy, drawn frame by frame.

        Re-run through the evaluation stage's own code (same seeds, same actions), so its return,
        length and outcome are the stored result's for that episode."""
        from higoc.viz.episode import render_episode, write_video
        from higoc.viz.runs import RunNotFound

        files = resolve(run)
        path = out or files.media_dir / f"episode-{episode}.gif"
        if path.suffix.lower() not in (".gif", ".mp4"):
            _fail(f"{path}: the file must end in .gif or .mp4")
        try:
            ep = render_episode(files, episode, progress=progress)
            write_video(ep, path)
        except (RunNotFound, ValueError) as exc:
            _fail(str(exc))
        end = "off road" if ep.off_road else "collision" if ep.crashed else "success" if ep.success else "time up"
        typer.echo(f"episode {episode}: return {ep.ret:.3f} over {ep.length} steps, {end}")
        stored = _stored_episode(files, episode)
        if stored is not None:
            typer.echo(f"stored result of episode {episode}: {stored}")
        typer.echo(f"wrote {path} ({len(ep.frames)} frames, {path.stat().st_size} bytes)")

    plot_app = _plot_group(app)

    @plot_app.command("value-map")
    def value_map(
        run: RunArg,
        out: Annotated[
            Optional[Path], typer.Option("--out", "-o", help="F.png, F.svg or F.pdf (default: the run's media folder)")
        ] = None,
        index: Annotated[
            Optional[int], typer.Option(min=0, help="dataset transition t drawn (default: one picked by --seed)")
        ] = None,
        resolution: Annotated[int, typer.Option(min=5, max=400, help="grid points per axis")] = 61,
        seed: Annotated[int, typer.Option(min=0, help="picks the state when --index is not given")] = 0,
    ) -> None:
        """V(s, g) of a run's policy over goal positions, for a state of its dataset, with the
        data's s_{t+N} marked (maze: the whole maze; driving: around the car)."""
        import numpy as np

        from higoc.viz import figures
        from higoc.viz.runs import RunNotFound

        files = resolve(run)
        path = out or files.media_dir / "value-map.png"
        try:
            figures.check_format(path)
            vm = figures.value_map(files, index, resolution, seed)
            figures.plot_value_map(vm, path)
        except (RunNotFound, ValueError) as exc:
            _fail(str(exc))
        typer.echo(
            f"t = {vm.index}: peak of V at ({vm.peak[0]:.2f}, {vm.peak[1]:.2f}), "
            f"{vm.peak_distance:.2f} m from the data's s_(t+{vm.goal_period}); V there {vm.true_goal_value:.2f}, "
            f"max {float(np.nanmax(vm.values)):.2f}; rank correlation of V with the goal's distance "
            f"from s_t {vm.distance_correlation:+.2f}"
        )
        typer.echo(f"wrote {path} ({path.stat().st_size} bytes)")

    @plot_app.command("subgoals")
    def subgoals(
        run: RunArg,
        against: Annotated[
            Optional[str], typer.Option(help="another run whose goal model is drawn beside (e.g. its VAE)")
        ] = None,
        out: Annotated[
            Optional[Path], typer.Option("--out", "-o", help="F.png, F.svg or F.pdf (default: the run's media folder)")
        ] = None,
        samples: Annotated[int, typer.Option(min=1, max=1000, help="K sequences per goal model")] = 16,
        horizon: Annotated[
            Optional[int], typer.Option(min=1, max=50, help="H sub-goals per sequence (default: the run's)")
        ] = None,
        index: Annotated[Optional[int], typer.Option(min=0, help="dataset transition drawn from")] = None,
        seed: Annotated[int, typer.Option(min=0, help="latents' seed; picks the state without --index")] = 0,
    ) -> None:
        """K sampled sequences of H sub-goals from a run's goal model (and another run's), over the scene."""
        from higoc.viz import figures
        from higoc.viz.runs import RunNotFound

        files = resolve(run)
        other = resolve(against) if against is not None else None
        path = out or files.media_dir / "subgoals.png"
        h = horizon or files.cfg.horizon or 1
        n = files.cfg.goal_period or 1
        try:
            figures.check_format(path)
            if other is not None and other.cfg.task != files.cfg.task:
                raise ValueError(f"--against: a run on {other.cfg.task}, not {files.cfg.task}")
            shared = figures.shared_goal_model(files, other) if other is not None else None
            if shared is not None:
                typer.echo(
                    f"note: runs {run} and {against} share one goal model (goal_model stage {shared[:12]}): "
                    "both panels draw the same model; pick a run with another goal_model (or seed) to compare"
                )
            t, state, future = figures.state_for(files, index, h * n, seed)
            sets = [figures.sample_subgoals(r, state, samples, h, seed) for r in (files, other) if r is not None]
            title = f"{files.cfg.task}, t = {t}"
            if shared is not None:
                title += f"\nboth panels: one goal model (stage {shared[:12]}), shared by the two runs"
            figures.plot_subgoals(files.cfg.task, state, future, sets, path, title=title)
        except (RunNotFound, ValueError) as exc:
            _fail(str(exc))
        typer.echo(f"wrote {path} ({path.stat().st_size} bytes)")


def _stored_episode(files: RunFiles, episode: int) -> str | None:
    from higoc.viz.runs import RunNotFound

    try:
        res = files.stored_result()
    except RunNotFound:
        return None
    try:
        return (
            f"return {float(res['returns'][episode]):.3f} over {int(res['lengths'][episode])} steps, "
            f"crashed {bool(res['crashes'][episode])}, success {bool(res['successes'][episode])}"
        )
    except (KeyError, IndexError, TypeError, ValueError):
        return None
