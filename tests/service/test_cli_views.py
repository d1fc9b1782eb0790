"""The CLI covers what the API does: sweep list/cancel/retry, runs list/show/cancel, compare,
export and plot, against the real uvicorn and a finished sweep."""

from __future__ import annotations

import csv
import struct
import uuid
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.queue import RunQueue
from service.store import make_engine
from workers.cli import app

from .conftest import FINISHED_SCORES, TOKEN, Server, finish_sweep, own_data_seed, write_progress


@pytest.fixture()
def cli_env(server: Server, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIGOC_URL", server.url)
    monkeypatch.setenv("HIGOC_API_TOKEN", TOKEN)


@pytest.fixture(scope="module")
def finished(server: Server) -> int:
    engine = make_engine(server.db_url)
    try:
        with server.client() as c:
            return finish_sweep(c, RunQueue(engine), f"cli-views-{uuid.uuid4().hex[:6]}")
    finally:
        engine.dispose()


def _run(*args: str) -> str:
    out = CliRunner().invoke(app, list(args))
    assert out.exit_code == 0, out.output
    return out.output


def _submit(n: int) -> int:
    import json

    path = Path(f"/tmp/higoc-cli-{uuid.uuid4().hex}.json")
    path.write_text(
        json.dumps(
            {"name": "cli-cancel", "base": {"task": "roundabout", "preset": "smoke"}, "grid": {"seed": list(range(n))}}
        )
    )
    try:
        return int(json.loads(_run("sweep", "submit", str(path)).strip().splitlines()[-1])["id"])
    finally:
        path.unlink()


def test_sweep_list_cancel_retry(cli_env: None, finished: int) -> None:
    listed = _run("sweep", "list", "--limit", "1000")
    (line,) = [ln for ln in listed.splitlines() if ln.split()[:1] == [str(finished)] and "cli-views-" in ln]
    assert line.split()[3:10] == ["0", "12", "0", "0", "11", "0", "1"]  # priority, runs, queued .. cancelled
    sweep_id = _submit(3)
    assert f"sweep {sweep_id}: 3 queued runs cancelled, 0 running runs flagged" in _run(
        "sweep", "cancel", str(sweep_id)
    )
    assert f"sweep {sweep_id}: 3 runs queued again" in _run("sweep", "retry", str(sweep_id))
    out = CliRunner().invoke(app, ["sweep", "cancel", "987654"])
    assert out.exit_code == 1 and "HTTP 404" in out.output


def test_runs_list_show_cancel(cli_env: None, finished: int, server_queue: RunQueue) -> None:
    out = _run("runs", "list", "--sweep", str(finished), "--status", "succeeded", "--where", "label=CQL")
    assert out.splitlines()[-1] == "5 of 5 runs"
    assert all(" CQL " in ln for ln in out.splitlines()[1:-1])
    bad = CliRunner().invoke(app, ["runs", "list", "--where", "policy.steps=3"])
    assert bad.exit_code == 1 and "FIELD=VALUE" in bad.output

    first = int(out.splitlines()[1].split()[0])
    key = uuid.uuid4().hex
    server_queue.record_artifact("dataset", key, "/tmp/d.npz", 10, None)
    server_queue.mark_artifact_used("dataset", key, first)
    shown = _run("runs", "show", str(first))
    assert f"run {first} (sweep {finished}): succeeded, attempt 1 of 3" in shown
    assert "result: normalized_score 40.00" in shown and f"artifact dataset     {key}  reused" in shown
    assert "curve critic/loss: 3 points" in shown and '"label": "CQL"' in shown

    sweep_id = _submit(1)
    (run_line,) = _run("runs", "list", "--sweep", str(sweep_id)).splitlines()[1:-1]
    run_id = run_line.split()[0]
    assert f"run {run_id}: cancelled" in _run("runs", "cancel", run_id)
    again = CliRunner().invoke(app, ["runs", "cancel", run_id])
    assert again.exit_code == 1 and "HTTP 409" in again.output


def test_runs_list_has_metric_columns_and_sorts_by_them(cli_env: None, finished: int) -> None:
    out = _run("runs", "list", "--sweep", str(finished), "--sort=-ns")
    head, *rows, last = out.splitlines()
    assert head.split()[-5:] == ["NS", "coll", "offrd", "succ", "progress"]
    assert last == "12 of 12 runs"
    scores = [float(ln.split()[10]) for ln in rows if ln.split()[2] == "succeeded"]
    assert scores == sorted(FINISHED_SCORES.values(), reverse=True)  # best first
    assert rows[-1].split()[2] == "cancelled" and rows[-1].split()[10] == "-"  # no result: last
    # collision 0.1 as recorded; off-road "-": these results were recorded without it
    assert rows[0].split()[11:14] == ["0.10", "-", "0.00"]
    up = [
        float(ln.split()[10])
        for ln in _run("runs", "list", "--sweep", str(finished), "--sort", "ns").splitlines()[1:-2]
    ]
    assert up == sorted(FINISHED_SCORES.values())
    labels = [
        ln.split()[6] for ln in _run("runs", "list", "--sweep", str(finished), "--sort", "label").splitlines()[1:-1]
    ]
    assert labels == ["CQL"] * 6 + ["HiGoC"] * 6
    bad = CliRunner().invoke(app, ["runs", "list", "--sort", "nope"])
    assert bad.exit_code == 1 and "--sort 'nope'" in bad.output


def test_runs_show_and_sweep_show_print_a_running_stages_progress(
    cli_env: None, server: Server, server_queue: RunQueue
) -> None:
    body = {
        "name": "cli-progress",
        "base": {"task": "roundabout", "preset": "smoke", "data": {"seed": own_data_seed()}},
        "grid": {"seed": [0, 1]},
    }
    sweep_id = int(server.client().post("/sweeps", json=body).json()["id"])
    owner = f"cli-progress-{uuid.uuid4().hex}"
    a, b = server_queue.claim(owner, 600, limit=2, sweep_id=sweep_id)
    write_progress(server.artifacts, a.config, step=1200, steps=3000, steps_per_s=25.0, eta_s=300.0)
    shown = _run("runs", "show", str(a.id))
    assert "progress: policy 1200/3000 steps (40 %), 25 steps/s, about 5 min left" in shown
    assert "roundabout" in shown.splitlines()[1] and "seed 0" in shown.splitlines()[1]  # what the run is
    assert "progress:" not in _run("runs", "show", str(b.id))  # no file: nothing to say
    sweep = _run("sweep", "show", str(sweep_id))
    assert f"run {a.id}: policy 1200/3000 steps (40 %)" in sweep and f"run {b.id}:" not in sweep
    listed = _run("runs", "list", "--sweep", str(sweep_id))
    (line,) = [ln for ln in listed.splitlines() if ln.split()[:1] == [str(a.id)]]
    assert line.endswith("about 5 min left")
    # the demo's progress line is the same
    import httpx

    from workers.demo import progress_lines

    with httpx.Client(base_url=server.url + "/api/v1") as c:
        assert progress_lines(c, sweep_id) == [
            f"run {a.id}: policy 1200/3000 steps (40 %), 25 steps/s, about 5 min left"
        ]

    # finished: each episode's end as a strip, off-road beside the collisions
    from service.queue import RunResult

    extra = {
        "crashes": [True, True, False, False],
        "successes": [False, False, True, False],
        "off_roads": [False, True, False, False],
    }
    assert server_queue.complete(b.id, owner, RunResult(10.0, 1.0, 0.5, 0.25, 4, [0.0] * 4, extra=extra))
    shown = _run("runs", "show", str(b.id))
    assert "collision_rate 0.500 (off_road_rate 0.250)" in shown
    assert "episodes: xo+.  (x crash, o off-road, + success, . time up)" in shown


def test_compare_and_iqm(cli_env: None, finished: int) -> None:
    out = _run("compare", str(finished), "3", "1", "--field", "horizon", "--reps", "2000")
    assert "3 - 1 on normalized_score, paired over 3 seeds in 1 cell (HiGoC): +11.00" in out
    assert "(n = 3); P(improvement) 1.00; n = 3: too few seeds to call" in out
    assert "per seed: 0: +10.00, 1: +11.00, 2: +12.00" in out
    iqms = _run("compare", str(finished), "--reps", "500")
    (higoc,) = [ln for ln in iqms.splitlines() if ln.startswith("HiGoC")]
    assert higoc.split()[1] == "75.25"
    one = CliRunner().invoke(app, ["compare", str(finished), "HiGoC"])
    assert one.exit_code == 1 and "give both A and B" in one.output


def test_table_over_a_group_field_and_export(cli_env: None, finished: int, tmp_path: Path) -> None:
    table = _run("table", str(finished), "--rows", "policy.steps", "--cols", "label")
    assert "| policy.steps | HiGoC | CQL |" in table and "| 20 | - | 50.0 ± 10.0 (n=3) |" in table
    path = tmp_path / "runs.csv"
    assert "wrote 12 runs" in _run("export", str(finished), "--out", str(path))
    with path.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and {"policy.steps", "status", "normalized_score", "final:critic/loss"} <= set(rows[0])
    import pandas as pd

    frame = pd.read_csv(path)
    assert frame.shape[0] == 12 and frame["normalized_score"].notna().sum() == 11
    bad = CliRunner().invoke(app, ["export", str(finished), "--out", str(tmp_path / "x.xlsx")])
    assert bad.exit_code == 1 and "csv or parquet" in bad.output
    parquet = CliRunner().invoke(app, ["export", str(finished), "--out", str(tmp_path / "runs.parquet")])
    try:
        import pyarrow  # noqa: F401
    except ImportError:  # not a dependency: the command says what it needs
        assert parquet.exit_code == 1 and "Parquet needs pandas and pyarrow" in parquet.output
    else:
        assert parquet.exit_code == 0 and pd.read_parquet(tmp_path / "runs.parquet").shape[0] == 12


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def test_plot_curves_and_bars(cli_env: None, finished: int, tmp_path: Path) -> None:
    png = tmp_path / "curves.png"
    assert "wrote" in _run("plot", str(finished), "--out", str(png))
    assert _png_size(png) == (1280, 800)  # 6.4 x 4 inches at 200 dpi
    assert png.stat().st_size > 20_000

    svg = tmp_path / "curves.svg"
    _run("plot", str(finished), "--out", str(svg), "--group-by", "label,horizon", "--metric", "critic/loss")
    text = svg.read_text()
    for label in ("gradient steps", "critic/loss", "label=HiGoC, horizon=3 (n=3)", "label=CQL, horizon=- (n=3)"):
        assert label in text, label

    bars = tmp_path / "bars.svg"
    _run("plot", str(finished), "--out", str(bars), "--kind", "bars", "--rows", "policy.steps", "--interval", "ci")
    text = bars.read_text()
    for label in ("policy.steps", "normalized_score", "HiGoC", "CQL", "95 % bootstrap interval"):
        assert label in text, label

    pdf = tmp_path / "bars.pdf"
    _run("plot", str(finished), "--out", str(pdf), "--kind", "bars", "--rows", "horizon")
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 5_000

    bad = CliRunner().invoke(app, ["plot", str(finished), "--out", str(tmp_path / "x.jpg")])
    assert bad.exit_code == 1 and ".png, .svg or .pdf" in bad.output
    bad = CliRunner().invoke(app, ["plot", str(finished), "--out", str(png), "--group-by", "nope"])
    assert bad.exit_code == 1 and "HTTP 422" in bad.output and "group_by" in bad.output
