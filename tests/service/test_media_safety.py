"""The run media routes tried as a hostile user would (issue 35), against a real uvicorn on
127.0.0.1 over real files and real symlinks under its artifact root: a media folder that is a
link, a file swapped with a link by a racing thread, names with a final newline, files that
vanish while the folder is listed, and the headers that keep an SVG from acting as a page."""

from __future__ import annotations

import os
import threading
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from .conftest import TOKEN, Server, run_with_media, running_api

MEDIA_CSP = "default-src 'none'; style-src 'unsafe-inline'; sandbox; form-action 'none'; frame-ancestors 'none'"
INSIDE = b"\x89PNG\r\n\x1a\n inside the artifact root"
OUTSIDE = b"the secret outside the artifact root"
# an SVG with a form that posts to the service: the attack of issue 35, opened on its own
SVG_FORM = (
    '<svg xmlns="http://www.w3.org/2000/svg" width="120" height="80" viewBox="0 0 120 80">'
    '<rect width="120" height="80" fill="#1f77b4"/>'
    '<foreignObject width="120" height="80"><form xmlns="http://www.w3.org/1999/xhtml" method="post" '
    'action="/api/v1/sweeps/1/cancel"><button id="go">go</button></form></foreignObject></svg>'
)


@pytest.fixture(scope="module")
def media_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_api(tmp_path_factory.mktemp("media-safety") / "higoc.db", TOKEN) as srv:
        yield srv


def _anon(server: Server) -> httpx.Client:
    return httpx.Client(base_url=server.url + "/api/v1", timeout=30.0)


def test_a_linked_media_folder_is_refused_and_not_listed(media_api: Server, tmp_path: Path) -> None:
    run_id, _, folder = run_with_media(media_api)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.png").write_bytes(OUTSIDE)
    folder.parent.mkdir(parents=True, exist_ok=True)
    folder.symlink_to(outside, target_is_directory=True)
    with _anon(media_api) as c:
        listed = c.get(f"/runs/{run_id}/media")
        assert listed.status_code == 200 and listed.json()["items"] == [], listed.text
        got = c.get(f"/runs/{run_id}/media/secret.png")
        assert got.status_code == 404 and OUTSIDE not in got.content


def test_a_linked_media_root_is_refused(tmp_path: Path) -> None:
    """<artifacts>/media itself a link out of the root: neither listed nor served."""
    with running_api(tmp_path / "higoc.db", TOKEN) as srv:
        run_id, key, _ = run_with_media(srv)
        outside = tmp_path / "elsewhere"
        (outside / key).mkdir(parents=True)
        (outside / key / "secret.png").write_bytes(OUTSIDE)
        srv.artifacts.mkdir(parents=True, exist_ok=True)
        (srv.artifacts / "media").symlink_to(outside, target_is_directory=True)
        with _anon(srv) as c:
            assert c.get(f"/runs/{run_id}/media").json()["items"] == []
            got = c.get(f"/runs/{run_id}/media/secret.png")
            assert got.status_code == 404 and OUTSIDE not in got.content


def test_a_file_swapped_with_a_link_while_read_never_serves_the_outside_file(media_api: Server, tmp_path: Path) -> None:
    """A thread swaps value-map.png between a regular file and a link to a file outside the
    root by atomic renames while the route is read 300 times: each answer is the inside file or
    a 404, never the outside bytes (issue 35 saw 67 of 300 before)."""
    run_id, _, folder = run_with_media(media_api)
    folder.mkdir(parents=True)
    secret = tmp_path / "secret.png"
    secret.write_bytes(OUTSIDE)
    name = folder / "value-map.png"
    name.write_bytes(INSIDE)
    stop = threading.Event()
    swaps = 0

    def swap() -> None:
        nonlocal swaps
        regular, link = folder / ".regular.tmp", folder / ".link.tmp"
        while not stop.is_set() and swaps < 2_000_000:
            regular.write_bytes(INSIDE)
            os.replace(regular, name)
            link.symlink_to(secret)
            os.replace(link, name)
            swaps += 1

    thread = threading.Thread(target=swap, daemon=True)
    thread.start()
    seen: Counter[str] = Counter()
    try:
        with _anon(media_api) as c:
            for _ in range(300):
                r = c.get(f"/runs/{run_id}/media/value-map.png")
                if r.status_code == 200:
                    seen["outside" if r.content == OUTSIDE else "inside" if r.content == INSIDE else "other"] += 1
                else:
                    seen[str(r.status_code)] += 1
    finally:
        stop.set()
        thread.join(timeout=10)
    assert swaps > 100, swaps  # the race really ran
    assert seen["outside"] == 0 and seen["other"] == 0, seen
    assert seen["inside"] > 0 and set(seen) <= {"inside", "404"}, seen


def test_a_linked_file_and_non_files_are_refused(media_api: Server, tmp_path: Path) -> None:
    run_id, _, folder = run_with_media(media_api)
    folder.mkdir(parents=True)
    secret = tmp_path / "secret.png"
    secret.write_bytes(OUTSIDE)
    (folder / "linked.png").symlink_to(secret)
    (folder / "folder.png").mkdir()
    os.mkfifo(folder / "pipe.png")
    (folder / "ok.png").write_bytes(INSIDE)
    with _anon(media_api) as c:
        assert [m["name"] for m in c.get(f"/runs/{run_id}/media").json()["items"]] == ["ok.png"]
        for bad in ("linked.png", "folder.png", "pipe.png"):
            assert c.get(f"/runs/{run_id}/media/{bad}", timeout=10).status_code == 404, bad
        ok = c.get(f"/runs/{run_id}/media/ok.png")
        assert ok.status_code == 200 and ok.content == INSIDE and ok.headers["content-length"] == str(len(INSIDE))


def test_a_name_with_a_final_newline_is_not_a_picture(media_api: Server) -> None:
    """`y.png\\n` in the folder: the listing leaves it out and the route answers 404 (the name
    pattern's `$` took the final newline, and then MEDIA_TYPES['.png\\n'] was a 500)."""
    run_id, _, folder = run_with_media(media_api)
    folder.mkdir(parents=True)
    (folder / "y.png\n").write_bytes(INSIDE)
    (folder / "a.png").write_bytes(INSIDE)
    with _anon(media_api) as c:
        listed = c.get(f"/runs/{run_id}/media")
        assert listed.status_code == 200, listed.text
        assert [m["name"] for m in listed.json()["items"]] == ["a.png"]
        for name in ("y.png%0A", "a.png%0A", "y.png%0D%0A"):
            assert c.get(f"/runs/{run_id}/media/{name}").status_code == 404, name


def test_files_that_vanish_while_listed_are_left_out(media_api: Server) -> None:
    """A thread creates and deletes pictures while the listing is read 150 times: every answer
    is a 200 listing files that exist or existed (issue 35: 6 of 150 were 500s)."""
    run_id, _, folder = run_with_media(media_api)
    folder.mkdir(parents=True)
    (folder / "value-map.png").write_bytes(INSIDE)
    stop = threading.Event()
    cycles = 0

    def churn() -> None:
        nonlocal cycles
        while not stop.is_set() and cycles < 1_000_000:
            for i in range(40):
                (folder / f"v-{i}.png").write_bytes(b"x")
            for i in range(40):
                (folder / f"v-{i}.png").unlink()
            cycles += 1

    thread = threading.Thread(target=churn, daemon=True)
    thread.start()
    codes: Counter[int] = Counter()
    try:
        with _anon(media_api) as c:
            for _ in range(150):
                r = c.get(f"/runs/{run_id}/media")
                codes[r.status_code] += 1
                if r.status_code == 200:
                    names = {m["name"] for m in r.json()["items"]}
                    assert "value-map.png" in names and names <= {"value-map.png", *(f"v-{i}.png" for i in range(40))}
    finally:
        stop.set()
        thread.join(timeout=10)
    assert cycles > 10, cycles
    assert codes == Counter({200: 150}), codes


def test_media_answers_are_pictures_not_pages(media_api: Server) -> None:
    """Every picture carries the sandboxing CSP and nosniff; an SVG (and a PDF, which a
    browser would open as a document) comes as an attachment, so opening its URL downloads it
    instead of showing a page whose form could post to the service."""
    run_id, _, folder = run_with_media(media_api)
    folder.mkdir(parents=True)
    (folder / "value-map.svg").write_text(SVG_FORM, encoding="utf-8")
    (folder / "value-map.png").write_bytes(INSIDE)
    (folder / "figure.pdf").write_bytes(b"%PDF-1.4\n%%EOF\n")
    with _anon(media_api) as c:
        for name, ctype, disposition in (
            ("value-map.svg", "image/svg+xml", "attachment"),
            ("figure.pdf", "application/pdf", "attachment"),
            ("value-map.png", "image/png", "inline"),
        ):
            r = c.get(f"/runs/{run_id}/media/{name}")
            assert r.status_code == 200, (name, r.text)
            assert r.headers["content-type"] == ctype
            assert r.headers["content-security-policy"] == MEDIA_CSP, name
            assert r.headers["x-content-type-options"] == "nosniff", name
            assert r.headers["content-disposition"] == f'{disposition}; filename="{name}"', name


def test_a_range_of_a_picture_is_served_from_the_descriptor(media_api: Server) -> None:
    """A <video> asks for ranges: one range is a 206 with its bytes; past the end a 416."""
    run_id, _, folder = run_with_media(media_api)
    folder.mkdir(parents=True)
    body = bytes(range(256)) * 1024  # 256 KiB: several chunks
    (folder / "episode-0.mp4").write_bytes(body)
    url = f"/runs/{run_id}/media/episode-0.mp4"
    with _anon(media_api) as c:
        full = c.get(url)
        assert full.status_code == 200 and full.content == body and full.headers["accept-ranges"] == "bytes"
        for spec, start, end in (("0-99", 0, 100), ("70000-", 70000, len(body)), ("-10", len(body) - 10, len(body))):
            part = c.get(url, headers={"Range": f"bytes={spec}"})
            assert part.status_code == 206, (spec, part.status_code)
            assert part.content == body[start:end], spec
            assert part.headers["content-range"] == f"bytes {start}-{end - 1}/{len(body)}", spec
        past = c.get(url, headers={"Range": f"bytes={len(body)}-"})
        assert past.status_code == 416 and past.headers["content-range"] == f"bytes */{len(body)}"
        # several ranges, or one that is not bytes: the whole file
        assert c.get(url, headers={"Range": "bytes=0-1,5-6"}).content == body
        assert c.get(url, headers={"Range": "lines=1-2"}).status_code == 200
