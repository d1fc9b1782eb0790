"""`higoc collect`: record a dataset from a behaviour policy (stage 1, by hand); `higoc data
inspect PATH`: what a dataset file holds (its header and coverage figures); `higoc data export
PATH --minari ID`: a dataset written as a Minari dataset (higoc.data.minari_io).

Heavy imports (highway-env, gymnasium-robotics) stay inside the command body, so the `higoc`
script starts without them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from higoc.config import BEHAVIOURS, TASKS


def collect(
    task: Annotated[str, typer.Option(help=f"task: one of {', '.join(TASKS)}")],
    quality: Annotated[str, typer.Option(help="behaviour policy: expert | medium | random")] = "expert",
    behaviour: Annotated[
        str,
        typer.Option(
            help="where the behaviour comes from: scripted (start to goal) | diverse | play (mazes: undirected, "
            "higoc.envs.undirected)"
        ),
    ] = "scripted",
    episodes: Annotated[int, typer.Option(min=1, help="episodes to record")] = 300,
    episode_steps: Annotated[
        int, typer.Option(min=1, help="steps of each undirected trajectory (diverse, play; D4RL's 1000)")
    ] = 1000,
    seed: Annotated[int, typer.Option(min=0, help="collection seed")] = 0,
    reference_episodes: Annotated[
        int, typer.Option(min=1, help="episodes of the random and expert policies for the reference scores")
    ] = 50,
    out: Annotated[
        Optional[Path], typer.Option(help="output .npz (default: data/<task>-<quality>-<episodes>-s<seed>.npz)")
    ] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
) -> None:
    """Run a behaviour policy on a task and write a versioned dataset file."""
    if task not in TASKS:
        raise typer.BadParameter(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}", param_hint="--task")
    if quality not in ("expert", "medium", "random"):
        raise typer.BadParameter(f"must be expert, medium or random, got {quality!r}", param_hint="--quality")
    if TASKS[task] == "antmaze":
        raise typer.BadParameter(
            f"{task} has no scripted behaviour: its data is the goal-reaching ant's on the maze's waypoints "
            "(docs/antmaze.md), a config's dataset stage; train the ant with `higoc behaviour train "
            "examples/behaviour/ant-goal-sac.json --artifacts DIR`, then `higoc run` or a sweep builds the dataset",
            param_hint="--task",
        )
    allowed = BEHAVIOURS[TASKS[task]]
    if behaviour not in allowed or behaviour == "sac":
        usable = ", ".join(b for b in allowed if b != "sac")
        raise typer.BadParameter(f"{task} collects {usable}, got {behaviour!r}", param_hint="--behaviour")
    if behaviour != "scripted" and quality == "random":
        raise typer.BadParameter("undirected data is expert or medium", param_hint="--quality")
    from higoc.data.datasets import collect_dataset, save_dataset

    kind = "" if behaviour == "scripted" else f"{behaviour}-"
    path = out if out is not None else Path("data") / f"{task}-{kind}{quality}-{episodes}-s{seed}.npz"
    ds = collect_dataset(
        task,
        quality,
        episodes,
        seed,
        reference_episodes,
        progress=progress,
        behaviour=behaviour,
        episode_steps=episode_steps,
    )
    save_dataset(ds, path)
    m = ds.meta
    typer.echo(f"wrote {path} ({ds.num_transitions} transitions, {m.episodes} episodes)")
    typer.echo(
        f"behaviour {m.quality}: mean return {m.behaviour_return:.3f}, "
        f"collision rate {m.behaviour_collision_rate:.3f}, success rate {m.behaviour_success_rate:.3f}"
    )
    typer.echo(
        f"reference ({m.reference_episodes} episodes): random {m.random_return:.3f}, expert {m.expert_return:.3f}"
    )
    if m.goal_reached_fraction is not None and m.start_near_start_fraction is not None:
        typer.echo(
            f"coverage: {m.goal_reached_fraction:.3f} of episodes reach the task's goal, "
            f"{m.start_near_start_fraction:.3f} start within one cell of its start"
        )


data_app = typer.Typer(no_args_is_help=True, help="Look into dataset files.")


@data_app.command("inspect")
def inspect(
    path: Annotated[Path, typer.Argument(help="a dataset .npz (higoc collect, or a run's dataset artifact)")],
    neighbours: Annotated[int, typer.Option(min=1, help="k of the action spread's nearest neighbours")] = 10,
    samples: Annotated[int, typer.Option(min=1, help="states the action spread is averaged over")] = 1000,
    seed: Annotated[int, typer.Option(min=0, help="seed of the action spread's sample of states")] = 0,
) -> None:
    """Print a dataset's header (task, behaviour, returns, NS against its own references) and
    what it covers (higoc.data.coverage: action spread among nearby states, positions visited)."""
    import numpy as np

    from higoc.data.coverage import RANDOM_ACTION_SPREAD, action_spread, position_coverage
    from higoc.data.datasets import DatasetError, load_dataset
    from higoc.envs.evaluation import normalized_score
    from higoc.envs.tasks import task_info

    try:
        ds = load_dataset(path)
    except DatasetError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    m = ds.meta
    kind = task_info(m.task).kind
    refs = m.references()
    try:
        ns = f"{normalized_score(m.behaviour_return, m.random_return, m.expert_return):.1f}"
    except ValueError:
        ns = "undefined (equal references)"
    if refs["behaviour_ns"] is None and ns[0] != "u":
        ns = "undefined (the data's rewards are not the task's: a Minari dataset of its env's own reward)"
    k = min(neighbours, ds.num_transitions - 1)
    spread = action_spread(ds.observations, ds.actions, np.random.default_rng(seed), k=k, samples=samples)
    per_dim = ", ".join(f"{v:.3f}" for v in spread)
    free = _maze_free_cells(m.task) if kind in ("maze", "antmaze") else None
    cov = position_coverage(ds.observations, kind, free)
    if kind in ("maze", "antmaze"):
        coverage = (
            f"{cov.cells} cells of {cov.cell_size:g} x {cov.cell_size:g} maze cells over the point's x, y "
            f"({cov.area:g} maze cells' area, {100 * (cov.free_share or 0.0):.1f} % of the maze's {free} free cells)"
        )
    else:
        coverage = (
            f"{cov.cells} cells of {cov.cell_size:g} m x {cov.cell_size:g} m over the ego's x, y ({cov.area:g} m^2)"
        )
    rows = [
        ("dataset", str(path)),
        ("task", m.task),
        ("quality", m.quality),
        ("behaviour", m.behaviour),
        ("episodes", str(ds.num_episodes)),
        ("transitions", str(ds.num_transitions)),
        ("seed", str(m.seed)),
        ("behaviour return", f"{m.behaviour_return:.3f}"),
        ("behaviour NS", f"{ns}  (100 * (return - random) / (expert - random), this dataset's references)"),
        ("collision rate", f"{m.behaviour_collision_rate:.3f}"),
        ("success rate", f"{m.behaviour_success_rate:.3f}"),
        (
            "action spread",
            f"{spread.mean():.3f}  (per action dimension {per_dim}: the std of the actions of a state's {k} nearest "
            f"neighbours, over {min(samples, ds.num_transitions)} states; one action per state 0, uniform random "
            f"actions {RANDOM_ACTION_SPREAD:.3f})",
        ),
        ("coverage", coverage),
        ("reference episodes", str(m.reference_episodes)),
        ("random return", f"{m.random_return:.3f}  ({refs['random']})"),
        ("expert return", f"{m.expert_return:.3f}  ({refs['expert']})"),
        ("observation", m.observation or "not recorded"),
        ("format version", str(m.format_version)),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        typer.echo(f"{name:<{width}}  {value}")


def stage_key_of(path: Path) -> str | None:
    """The dataset stage key a dataset artifact's name carries: ``dataset-<key>.npz`` (a `higoc
    run` workdir) or ``dataset/<key>.npz`` (the service's artifact root); None for other names
    (a `higoc collect` file)."""
    import re

    m = re.fullmatch(r"(?:dataset-)?([0-9a-f]{32})\.npz", path.name)
    if m is None or (not path.name.startswith("dataset-") and path.parent.name != "dataset"):
        return None
    return m.group(1)


@data_app.command("export")
def export(
    path: Annotated[Path, typer.Argument(help="a dataset .npz (higoc collect, or a run's dataset artifact)")],
    minari: Annotated[
        str, typer.Option("--minari", help="the Minari dataset id to write, (namespace/)name-v<version>")
    ],
    root: Annotated[
        Optional[Path],
        typer.Option(help="the Minari root to write into (default: $MINARI_DATASETS_PATH, else ~/.minari/datasets)"),
    ] = None,
    stage_key: Annotated[
        Optional[str],
        typer.Option(help="the dataset's stage key for its metadata (default: read from an artifact's file name)"),
    ] = None,
) -> None:
    """Write a dataset (SAC, scripted or undirected data alike) as a Minari dataset: flat Box
    observations, [-1, 1] actions, collisions in infos/collision, ref_min_score / ref_max_score
    = its random and expert returns, and a higoc metadata entry (task, task version, stage key,
    the dataset's header and references). Every reader of a Minari dataset's episodes trains on
    it (d3rlpy through its arrays: it has no env spec for get_minari to recover); data.behaviour
    "minari" reads it back (higoc.data.minari_io). Never overwrites an id."""
    from higoc.config.minari_root import MinariDatasetError, minari_root
    from higoc.data.datasets import DatasetError, load_dataset
    from higoc.data.minari_io import export_minari

    key = stage_key if stage_key is not None else stage_key_of(path)
    if key is not None and not (len(key) == 32 and all(c in "0123456789abcdef" for c in key)):
        raise typer.BadParameter(f"must be a stage key (32 hex digits), got {key!r}", param_hint="--stage-key")
    try:
        ds = load_dataset(path)
        dest = export_minari(ds, minari, root, key)
    except (DatasetError, MinariDatasetError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    m = ds.meta
    where = root if root is not None else minari_root()
    typer.echo(
        f"wrote Minari dataset {minari} at {dest} ({ds.num_episodes} episodes, {ds.num_transitions} steps; "
        f"{m.task} {m.quality}, {m.behaviour_source} behaviour; stage key {key or 'not known'})"
    )
    typer.echo(
        f"ref_min_score {m.random_return:.3f} (random), ref_max_score {m.expert_return:.3f} (expert); "
        f"read it with data.behaviour minari, data.minari_dataset {minari} (MINARI_DATASETS_PATH={where})"
    )


def _maze_free_cells(task: str) -> int:
    """Free (non-wall) cells of a maze task's map (PointMaze or AntMaze)."""
    from higoc.envs.mazes import MazeBase
    from higoc.envs.tasks import make_task

    env = make_task(task)
    try:
        assert isinstance(env, MazeBase)
        return len(env.free_cells())
    finally:
        env.close()


behaviour_app = typer.Typer(
    help="the SAC behaviour runs behind data.behaviour 'sac' and the antmaze data's goal-reaching ant",
    no_args_is_help=True,
)


@behaviour_app.command("train")
def behaviour_train(
    config: Annotated[
        Path,
        typer.Argument(
            help="an experiment config (.yaml or .json) with data.behaviour sac, or of an antmaze task (its ant)"
        ),
    ],
    set_: Annotated[list[str], typer.Option("--set", help="override a field: --set data.sac.env_steps=1000000")] = [],  # noqa: B006
    artifacts: Annotated[
        Path,
        typer.Option(
            help="the service's artifact root (HIGOC_ARTIFACTS): the run goes where its dataset stage reads it"
        ),
    ] = Path("var/artifacts"),
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
) -> None:
    """Train (or resume) the SAC run a config's datasets are recorded from, at the path the
    service's dataset stage reads it (<artifacts>/behaviour/<behaviour key>.pt), ahead of the
    study that needs it: a sweep's dataset stages then find it built. Resumable like the stage
    itself; stopped by SIGTERM, the same command carries on. For an antmaze config it is the
    goal-reaching ant's run (on ant-goal), the same for every maze and behaviour."""
    from higoc.artifacts import store_artifact_path
    from higoc.cli.run import apply_overrides, load_config_file
    from higoc.config import ExperimentConfig
    from higoc.pipeline.behaviour import behaviour_path, load_or_train_run
    from higoc.pipeline.resume import StageInterrupted

    try:
        cfg = ExperimentConfig.model_validate(apply_overrides(load_config_file(config), set_))
    except ValueError as exc:
        typer.echo(f"invalid config: {exc}", err=True)
        raise typer.Exit(2) from None
    run_of = cfg.behaviour_run()
    if run_of is None:
        typer.echo(
            "data.behaviour: must be 'sac', or the task an antmaze (its goal-reaching ant): only SAC runs "
            "are trained ahead",
            err=True,
        )
        raise typer.Exit(2)
    path = behaviour_path(cfg, store_artifact_path(artifacts, "dataset", cfg.dataset_key()))
    typer.echo(f"SAC run {cfg.behaviour_key()} on {run_of[0]} (seed {run_of[1]}) at {path}", err=True)
    import logging
    import sys

    # the run's own notes (a packed checkpoint's replay) on stderr
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        run = load_or_train_run(cfg, path, progress=progress)
    except StageInterrupted as exc:
        typer.echo(f"stopped by SIGTERM after env step {exc.step}; the same command resumes it", err=True)
        raise typer.Exit(128 + 15) from None
    typer.echo(f"done: {len(run.curve)} checkpoints, {run.settings.env_steps} env steps, at {path}", err=True)
    if cfg.task_kind == "antmaze":  # the goal-reaching ant: the checkpoint the data uses, and the bar
        from higoc.envs.ant import BAR_SUCCESS_RATE
        from higoc.pipeline.behaviour import goal_reacher

        assert cfg.data is not None and cfg.data.sac is not None
        index, meets = goal_reacher(run, cfg.data.sac.expert_window)
        point = run.curve[index]
        typer.echo(
            f"the data's ant: the checkpoint at {point.env_steps} env steps, within 2 m of the goal in "
            f"{100 * point.success_rate:.0f} % of {run.settings.checkpoint_episodes} episodes, flipped in "
            f"{100 * point.collision_rate:.0f} %: "
            + ("meets the bar" if meets else f"does not meet the bar ({100 * BAR_SUCCESS_RATE:.0f} %, no flips)"),
            err=True,
        )


@behaviour_app.command("pack")
def behaviour_pack(
    config: Annotated[Path, typer.Argument(help="the experiment config the run is trained for")],
    out: Annotated[Path, typer.Option(help="folder to write the packed file to (a study's, say)")],
    set_: Annotated[list[str], typer.Option("--set", help="override a field, as for train")] = [],  # noqa: B006
    artifacts: Annotated[Path, typer.Option(help="the artifact root the run lives in")] = Path("var/artifacts"),
) -> None:
    """Pack a SAC run, or the resumable checkpoint of one still training, to carry it to another
    machine: its replay buffer is kept as the actions alone (some 8 bytes an env step at
    roundabout, where the buffer is 300) with the whole buffer's sha256. `higoc behaviour unpack`
    lays it into a store there, where `train` carries on from it (rebuilding the buffer by
    stepping the env through the actions, 1 to 3 ms an env step at roundabout, checked against the digest)."""
    from higoc.artifacts import store_artifact_path
    from higoc.cli.run import apply_overrides, load_config_file
    from higoc.config import ExperimentConfig
    from higoc.pipeline.behaviour import behaviour_path, pack_behaviour

    try:
        cfg = ExperimentConfig.model_validate(apply_overrides(load_config_file(config), set_))
    except ValueError as exc:
        typer.echo(f"invalid config: {exc}", err=True)
        raise typer.Exit(2) from None
    if cfg.behaviour_key() is None:
        typer.echo("data.behaviour: must be 'sac' (only SAC runs are packed)", err=True)
        raise typer.Exit(2)
    path = behaviour_path(cfg, store_artifact_path(artifacts, "dataset", cfg.dataset_key()))
    try:
        packed = pack_behaviour(path, out)
    except FileNotFoundError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(1) from None
    what = "run" if packed.finished else "resumable checkpoint"
    size = packed.path.stat().st_size / 2**20
    typer.echo(
        f"packed the {what} of SAC run {packed.key} ({packed.env_steps:,} env steps) to {packed.path} ({size:.1f} MiB)"
    )


@behaviour_app.command("unpack")
def behaviour_unpack(
    packed: Annotated[list[Path], typer.Argument(help="files `higoc behaviour pack` wrote")],
    artifacts: Annotated[Path, typer.Option(help="the artifact root to lay them into")] = Path("var/artifacts"),
) -> None:
    """Lay packed SAC runs or checkpoints into a store's artifact root, where a dataset stage or
    `higoc behaviour train` finds them: a checkpoint as it is (the run rebuilds its buffer when it
    resumes), a finished run replayed into the whole run and checked against its digest. A store
    that already holds the run, or a checkpoint as far along, keeps its own."""
    from higoc.algos.sac import SACReplayError
    from higoc.pipeline.behaviour import unpack_behaviour

    for file in packed:
        try:
            placed = unpack_behaviour(file, artifacts / "behaviour")
        except (FileNotFoundError, SACReplayError, ValueError) as exc:
            typer.echo(f"{file}: {exc}", err=True)
            raise typer.Exit(1) from None
        what = "run" if placed.finished else "resumable checkpoint"
        if placed.placed:
            typer.echo(f"{file}: the {what} of SAC run {placed.key} ({placed.env_steps:,} env steps) at {placed.path}")
        else:
            typer.echo(f"{file}: kept the store's {what} of SAC run {placed.key} ({placed.env_steps:,} env steps)")


@behaviour_app.command("show")
def behaviour_show(
    config: Annotated[Path, typer.Argument(help="the experiment config the run was trained for")],
    set_: Annotated[list[str], typer.Option("--set", help="override a field, as for train")] = [],  # noqa: B006
    artifacts: Annotated[Path, typer.Option(help="the artifact root the run lives in")] = Path("var/artifacts"),
    plot: Annotated[Path | None, typer.Option(help="draw the curves to this PNG, SVG or PDF")] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the curve and the rules' choice as JSON")
    ] = None,
) -> None:
    """A SAC run's curve: every checkpoint's env steps, deterministic return and collision rate,
    and where the rules put the expert and the medium checkpoint (with the config's rules). Read
    from the finished run or, while it trains, from its resumable checkpoint (the curve so far)."""
    from higoc.artifacts import store_artifact_path
    from higoc.cli.run import apply_overrides, load_config_file
    from higoc.config import ExperimentConfig
    from higoc.pipeline.behaviour import behaviour_path, resume_path
    from higoc.viz.behaviour import plot_sac_curve, read_sac_curve

    try:
        cfg = ExperimentConfig.model_validate(apply_overrides(load_config_file(config), set_))
    except ValueError as exc:
        typer.echo(f"invalid config: {exc}", err=True)
        raise typer.Exit(2) from None
    key = cfg.behaviour_key()
    if key is None or cfg.data is None or cfg.data.sac is None:
        typer.echo("data.behaviour: must be 'sac' (only SAC runs have a curve)", err=True)
        raise typer.Exit(2)
    path = behaviour_path(cfg, store_artifact_path(artifacts, "dataset", cfg.dataset_key()))
    try:
        curve = read_sac_curve(path, resume_path(path), key, cfg.data.sac)
    except FileNotFoundError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(1) from None
    state = "finished" if curve.finished else "running (from its resumable checkpoint)"
    typer.echo(f"SAC run {key} on {curve.task}: {state}, {curve.env_steps_done:,} of {curve.env_steps:,} env steps")
    typer.echo(f"random policy return {curve.random_return:.2f} on the checkpoints' episodes")
    typer.echo(f"{'env steps':>10} {'return':>8} {'collisions':>10} {'hours':>6}")
    for i, (st, r, c, w) in enumerate(
        zip(curve.steps, curve.returns, curve.collision_rates, curve.wall_s, strict=True)
    ):
        mark = " expert" if i == curve.expert else (" medium" if i == curve.medium else "")
        typer.echo(f"{st:>10,} {r:>8.2f} {c:>10.2f} {w / 3600:>6.2f}{mark}")
    typer.echo(
        f"expert: checkpoint {curve.expert} ({curve.steps[curve.expert]:,} steps); curve flattened: "
        f"{'yes' if curve.converged else 'no'}; medium: checkpoint {curve.medium} "
        f"({curve.steps[curve.medium]:,} steps, {'in' if curve.medium_in_band else 'outside'} the band)"
    )
    if json_out is not None:
        import json

        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(curve.to_dict(), indent=1) + "\n")
        typer.echo(f"wrote {json_out}", err=True)
    if plot is not None:
        typer.echo(f"wrote {plot_sac_curve(curve, plot)}", err=True)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the top-level app."""
    app.command("collect")(collect)
    app.add_typer(data_app, name="data")
    app.add_typer(behaviour_app, name="behaviour")
