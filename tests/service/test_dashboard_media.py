"""What was drawn of a run, end to end: a run of the service whose stages are real artifacts
under the artifact root, `higoc render RUN_ID` and `higoc plot value-map RUN_ID` (the CLI,
reading the run from the store) write into its media folder, the API lists and serves those
files (and nothing else), and the run page shows the GIF and the value map in headless
Chromium."""

from __future__ import annotations

import io
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from PIL import Image
from typer.testing import CliRunner

from higoc.config import ExperimentConfig
from higoc.pipeline import run_local
from service.queue import RunQueue, RunResult
from service.store import make_engine
from workers.cli import app

from .conftest import TOKEN, Server, run_with_media, running_api
from .test_dashboard import _open, browser, page  # noqa: F401  (fixtures)
from .test_media_safety import SVG_FORM

EXT = {"dataset": ".npz", "goal_model": ".pt", "policy": ".pt", "evaluation": ".json"}


@pytest.fixture(scope="module")
def media_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Path]]:
    db = tmp_path_factory.mktemp("media-api") / "higoc.db"
    with running_api(db, TOKEN) as srv:
        yield srv, db.parent / "artifacts"


def _evaluated_run(server: Server, root: Path, work: Path) -> tuple[int, ExperimentConfig]:
    """A one-run sweep, its stages built by run_local and laid out as the dispatcher lays them."""
    body = {
        "name": f"media-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "algo": "higoc", "preset": "smoke", "evaluation": {"episodes": 2}},
        "grid": {"seed": [0]},
    }
    with server.client() as c:
        resp = c.post("/sweeps", json=body)
        assert resp.status_code == 201, resp.text
        sweep_id = resp.json()["id"]
    engine = make_engine(server.db_url)
    try:
        queue = RunQueue(engine)
        (claimed,) = queue.claim("media-test", 600, limit=1, sweep_id=sweep_id)
        cfg = ExperimentConfig.model_validate(claimed.config)
        res = run_local(cfg, work, progress=False)
        for kind, key in cfg.stage_keys().items():
            assert key is not None
            dst = root / kind / f"{key}{EXT[kind]}"
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(work / f"{kind}-{key}{EXT[kind]}", dst)
            queue.record_artifact(kind, key, str(dst), dst.stat().st_size, claimed.id)
            queue.mark_artifact_used(kind, key, claimed.id)
        result = RunResult(
            res["normalized_score"], res["mean_return"], res["collision_rate"], res["success_rate"], 2, res["returns"]
        )
        assert queue.complete(claimed.id, "media-test", result, [])
        return claimed.id, cfg
    finally:
        engine.dispose()


def test_the_run_page_shows_what_the_cli_drew(
    media_server: tuple[Server, Path],
    page: Any,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    server, root = media_server
    run_id, cfg = _evaluated_run(server, root, tmp_path / "work")
    anon = httpx.Client(base_url=server.url + "/api/v1", timeout=30.0)
    listed = anon.get(f"/runs/{run_id}/media").json()
    assert listed["items"] == [] and listed["evaluation_key"] == cfg.evaluation_key()
    assert "higoc render" in listed["how"]

    # the CLI finds the run in the store (HIGOC_DATABASE_URL) and its media folder under HIGOC_ARTIFACTS
    monkeypatch.setenv("HIGOC_DATABASE_URL", server.db_url)
    monkeypatch.setenv("HIGOC_ARTIFACTS", str(root))
    drawn = CliRunner().invoke(app, ["render", str(run_id), "--episode", "1"])
    assert drawn.exit_code == 0, drawn.output
    res = CliRunner().invoke(app, ["plot", "value-map", str(run_id), "--resolution", "21"])
    assert res.exit_code == 0, res.output
    bad = CliRunner().invoke(app, ["render", "999999"])
    assert bad.exit_code == 1 and "not in the store" in bad.output

    listed = anon.get(f"/runs/{run_id}/media").json()["items"]
    assert [m["name"] for m in listed] == ["episode-1.gif", "value-map.png"]
    gif = httpx.get(server.url + listed[0]["url"], timeout=30.0)
    assert gif.status_code == 200 and gif.headers["content-type"] == "image/gif"
    # the episode drawn is the stored result's episode 1: its return, one frame per step
    stored = anon.get(f"/runs/{run_id}").json()["result"]
    assert f"return {stored['returns'][1]:.3f} over" in drawn.output.splitlines()[0]
    with Image.open(io.BytesIO(gif.content)) as im:
        assert f"over {im.n_frames} steps" in drawn.output.splitlines()[0]
    for name in ("..%2Fhigoc.db", "episode-1.txt", "nothing.png"):
        assert anon.get(f"/runs/{run_id}/media/{name}").status_code == 404, name

    _open(page, f"{server.url}/ui/runs/{run_id}")
    imgs = page.locator("#run-media img")
    assert imgs.count() == 2
    # both pictures loaded and decoded by the browser (a broken image has naturalWidth 0)
    widths = page.evaluate("() => [...document.querySelectorAll('#run-media img')].map((i) => i.naturalWidth)")
    assert widths[0] == 600 and widths[1] > 300
    assert page.text_content("#run-media").count("episode-1.gif") == 1 and "value-map.png" in page.text_content(
        "#run-media"
    )
    anon.close()


def _png(width: int, height: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (width, height), (31, 119, 180)).save(buf, format="PNG")
    return buf.getvalue()


def test_the_run_page_shows_an_svg_sent_as_an_attachment_which_opened_alone_is_a_download(
    media_server: tuple[Server, Path],
    page: Any,  # noqa: F811
) -> None:
    """An SVG is sent with Content-Disposition: attachment and the sandboxing CSP: Chromium
    still draws it in the run page's <img> (the disposition governs navigation only), and its
    URL opened on its own is a download, not a page whose form posts to the service."""
    server, _ = media_server
    run_id, _, folder = run_with_media(server)
    folder.mkdir(parents=True)
    (folder / "value-map.svg").write_text(SVG_FORM.replace("/api/v1/sweeps/1/cancel", f"/api/v1/runs/{run_id}/cancel"))
    (folder / "subgoals.png").write_bytes(_png(64, 48))
    _open(page, f"{server.url}/ui/runs/{run_id}")
    page.wait_for_function("() => [...document.querySelectorAll('#run-media img')].every((i) => i.complete)")
    sizes = page.evaluate(
        "() => Object.fromEntries([...document.querySelectorAll('#run-media img')]"
        ".map((i) => [i.alt, [i.naturalWidth, i.naturalHeight]]))"
    )
    assert sizes == {"subgoals.png": [64, 48], "value-map.svg": [120, 80]}, sizes
    # drawn, not blank: the SVG's blue rectangle is on screen
    shot = Image.open(io.BytesIO(page.locator("#run-media figure[data-name='value-map.svg'] img").screenshot()))
    blue = sum(
        1
        for px in shot.convert("RGB").getdata()
        if all(abs(a - b) < 30 for a, b in zip(px, (31, 119, 180), strict=True))
    )
    assert blue > 0.8 * shot.width * shot.height, (blue, shot.size)

    from playwright.sync_api import Error as PlaywrightError

    with page.expect_download() as download:
        try:
            page.goto(f"{server.url}/api/v1/runs/{run_id}/media/value-map.svg")
        except PlaywrightError as exc:  # chromium ends the navigation as the download starts
            assert "Download is starting" in str(exc), exc
    assert download.value.suggested_filename == "value-map.svg"
    assert httpx.get(f"{server.url}/api/v1/runs/{run_id}", timeout=30).json()["status"] == "queued"


@pytest.mark.parametrize("failure", ["500", "network"])
def test_the_run_page_keeps_the_rest_when_the_media_listing_fails(
    media_server: tuple[Server, Path],
    page: Any,  # noqa: F811
    failure: str,
) -> None:
    """The listing answers a 500 (or the connection drops): the run page shows "no pictures"
    with the reason, and its config, artifacts and the rest as before."""
    server, _ = media_server
    run_id, _, folder = run_with_media(server)
    folder.mkdir(parents=True)
    (folder / "value-map.png").write_bytes(_png(8, 8))

    def fail(route: Any) -> None:
        if failure == "500":
            route.fulfill(status=500, content_type="application/json", body='{"detail": "listing failed"}')
        else:
            route.abort("connectionreset")

    page.route(f"**/api/v1/runs/{run_id}/media", fail)
    _open(page, f"{server.url}/ui/runs/{run_id}")
    assert page.locator("#run-media img").count() == 0
    shown = page.text_content("#run-media-none")
    assert shown is not None and shown.startswith("no pictures"), shown
    if failure == "500":
        assert "listing failed" in shown
    assert page.locator("#page-error").count() == 0
    assert '"task": "roundabout"' in (page.text_content("#run-config") or "")
    assert page.locator("#run-head").count() == 1 and page.locator("#run-info").count() == 1
