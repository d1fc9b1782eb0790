"""Hostile input over the real API: every answer a 4xx that names the field, never a 5xx, and
nothing stored. Deep nesting, lone surrogates, budgets that would never end, integers past the
database's columns."""

from __future__ import annotations

import csv
import io
import re
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi import FastAPI

from .conftest import Server


def _name() -> str:
    return f"h-{uuid.uuid4().hex[:8]}"


def _post_raw(api: httpx.Client, body: str) -> httpx.Response:
    return api.post(
        "/sweeps", content=body.encode("utf-8", "surrogatepass"), headers={"Content-Type": "application/json"}
    )


def _nested(depth: int) -> str:
    """{"a": {"a": ... 1 ...}} as JSON text (json.dumps itself stops near 1,000 levels)."""
    return '{"a": ' * depth + "1" + "}" * depth


@pytest.mark.parametrize("where", ["base", "grid"])
@pytest.mark.parametrize("depth", [17, 260, 2000, 9000])
def test_deep_nesting_is_refused_with_the_field(api: httpx.Client, where: str, depth: int) -> None:
    if where == "base":
        body = f'{{"name": "{_name()}", "base": {{"task": "roundabout", "policy": {_nested(depth)}}}, "grid": {{}}}}'
    else:
        body = f'{{"name": "{_name()}", "base": {{"task": "roundabout"}}, "grid": {{"policy": [{_nested(depth)}]}}}}'
    before = api.get("/sweeps").json()["total"]
    resp = _post_raw(api, body)
    assert resp.status_code == 422, resp.text[:300]
    assert "nest" in resp.text and "16 levels" in resp.text
    if depth < 1000:  # parsed, then refused by the schema: the field is named
        assert resp.json()["detail"][0]["loc"][:2] == ["body", where]
    assert api.get("/sweeps").json()["total"] == before


def test_nesting_a_config_needs_is_accepted(api: httpx.Client) -> None:
    body = {
        "name": _name(),
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": [{"policy": {"steps": 5, "metrics_every": 5}, "seed": [0, 1]}],
    }
    resp = api.post("/sweeps", json=body)
    assert resp.status_code == 201, resp.text


@pytest.mark.parametrize(
    "body",
    [
        '{"name": "x\\ud800y", "base": {"task": "roundabout", "preset": "smoke"}, "grid": {"seed": [0]}}',
        '{"name": "ok", "base": {"task": "roundabout", "label": "\\udfff"}, "grid": {"seed": [0]}}',
        '{"name": "ok", "base": {"task": "roundabout"}, "grid": {"label": ["a", "\\ud83d"]}}',
        '{"name": "ok", "base": {"task": "roundabout", "\\ud800": 1}, "grid": {}}',
        '{"name": "ok", "base": {"task": "roundabout"}, "grid": {}, "\\ud800": 1}',
    ],
)
def test_lone_surrogate_in_a_string_is_refused(api: httpx.Client, body: str) -> None:
    resp = _post_raw(api, body)
    assert resp.status_code == 422, resp.text[:300]
    assert any(w in resp.text for w in ("surrogate", "unicode")), resp.text
    resp.json()  # the answer itself is valid UTF-8 JSON


def test_endless_budgets_are_refused(api: httpx.Client) -> None:
    for field in ("policy.steps", "goal_model_train.steps", "data.episodes", "evaluation.episodes"):
        body = {"name": _name(), "base": {"task": "roundabout", "preset": "smoke"}, "grid": {field: [9007199254740991]}}
        resp = api.post("/sweeps", json=body)
        assert resp.status_code == 422, (field, resp.text[:300])
        assert field.split(".")[-1] in resp.text and "less than or equal" in resp.text


@pytest.mark.parametrize(
    "path",
    [
        "/runs/2147483648",
        "/sweeps/2147483648",
        "/runs?offset=2147483648",
        "/runs?sweep_id=2147483648",
        "/runs/9223372036854775808",
    ],
)
def test_ids_past_the_integer_columns_are_refused(api: httpx.Client, path: str) -> None:
    """PostgreSQL's INTEGER columns end at 2**31 - 1: refused by the API on every database."""
    resp = api.get(path)
    assert resp.status_code == 422, resp.text[:300]
    assert "less than or equal to 2147483647" in resp.text
    assert api.get(
        path.replace("2147483648", "2147483647").replace("9223372036854775808", "2147483647")
    ).status_code in (200, 404)


# -- loose types: a boolean is not a number, a key appears once --------------------------------


@pytest.mark.parametrize(
    ("base", "where"),
    [
        ({"policy": {"steps": True}}, ["body", "base", "policy", "steps"]),
        ({"seed": True}, ["body", "base", "seed"]),
        ({"goal_model_train": {"lr": False}}, ["body", "base", "goal_model_train", "lr"]),
        ({"horizon": True}, ["body", "base", "horizon"]),
    ],
)
def test_a_boolean_is_not_a_number(api: httpx.Client, base: dict[str, object], where: list[str]) -> None:
    before = api.get("/sweeps").json()["total"]
    body = {"name": _name(), "base": {"task": "roundabout", "preset": "smoke", **base}, "grid": {}}
    resp = api.post("/sweeps", json=body)
    assert resp.status_code == 422, resp.text[:300]
    assert resp.json()["detail"][0]["loc"] == where and "not a boolean" in resp.text
    grid = {"name": _name(), "base": {"task": "roundabout", "preset": "smoke"}, "grid": {"seed": [0, True]}}
    resp = api.post("/sweeps", json=grid)
    assert resp.status_code == 422 and resp.json()["detail"][0]["loc"] == ["body", "grid", "seed"], resp.text
    assert api.get("/sweeps").json()["total"] == before


def test_numbers_stay_numbers_and_booleans_stay_booleans(api: httpx.Client) -> None:
    body = {
        "name": _name(),
        "base": {"task": "roundabout", "preset": "smoke", "goal_model_train": {"lr": 1}},
        "grid": {"policy.backup_entropy": [True], "seed": [3]},
    }
    resp = api.post("/sweeps", json=body)
    assert resp.status_code == 201, resp.text
    config = api.get(f"/runs/{resp.json()['run_ids'][0]}").json()["config"]
    assert config["goal_model_train"]["lr"] == 1.0 and config["policy"]["backup_entropy"] is True
    assert config["seed"] == 3


@pytest.mark.parametrize(
    ("body", "key"),
    [
        ('{"name": "%s", "base": {"task": "roundabout", "seed": 0, "seed": 1}, "grid": {}}', "seed"),
        ('{"name": "%s", "base": {"task": "roundabout", "policy": {"steps": 5, "steps": 7}}, "grid": {}}', "steps"),
        ('{"name": "%s", "name": "other", "base": {"task": "roundabout"}, "grid": {}}', "name"),
        ('{"name": "%s", "base": {"task": "roundabout"}, "grid": [{"seed": [0]}, {"seed": [1], "seed": [2]}]}', "seed"),
    ],
)
def test_duplicate_keys_are_refused_naming_the_key(api: httpx.Client, body: str, key: str) -> None:
    before = api.get("/sweeps").json()["total"]
    resp = _post_raw(api, body % _name())
    assert resp.status_code == 422, resp.text[:300]
    err = resp.json()["detail"][0]
    assert err["type"] == "json_duplicate_key" and err["loc"] == ["body", key] and repr(key) in err["msg"]
    assert api.get("/sweeps").json()["total"] == before


# -- output a reader can trust: CSV, Markdown and LaTeX from hostile labels --------------------

# a spreadsheet runs text that starts with = + - @ as a formula (OWASP, "CSV Injection")
FORMULA_LABELS = ("=1+2", "+SUM(A1)", "-3.5", "@cmd", '=HYPERLINK("https://evil.example","x")')
# every character LaTeX, Markdown and CSV treat specially
SPECIAL_LABEL = '\\ & % $ # _ { } ~ ^ | " , ; \\|'
HOSTILE_LABELS = (*FORMULA_LABELS, SPECIAL_LABEL, "plain")
ERROR_TEXT = "line one\r\nline two\rline three\n=not a formula"


@pytest.fixture(scope="module")
def hostile_sweep(server: Server) -> tuple[int, int]:
    """A sweep whose labels are hostile, every run finished (one failed with an error of CR,
    LF and CRLF line breaks, one scoring the number -3.5): (sweep id, number of runs)."""
    from service.queue import RunQueue, RunResult
    from service.store import make_engine

    body = {
        "name": _name(),
        "base": {"task": "roundabout", "preset": "smoke", "algo": "cql"},
        "grid": {"label": list(HOSTILE_LABELS), "seed": [0, 1]},
    }
    engine = make_engine(server.db_url)
    try:
        with server.client() as c:
            resp = c.post("/sweeps", json=body)
            assert resp.status_code == 201, resp.text
            sweep_id, runs = int(resp.json()["id"]), int(resp.json()["runs"])
        queue = RunQueue(engine)
        owner = f"hostile-{uuid.uuid4().hex}"
        for i, claimed in enumerate(queue.claim(owner, 600, limit=100, sweep_id=sweep_id)):
            if claimed.config["label"] == "plain" and claimed.config["seed"] == 1:
                assert queue.fail(claimed.id, owner, ERROR_TEXT, retryable=False) is not None
                continue
            score = -3.5 if i == 0 else 10.0 * i
            assert queue.complete(claimed.id, owner, RunResult(score, score, 0.0, 0.0, 2, [score] * 2), [])
    finally:
        engine.dispose()
    return sweep_id, runs


@pytest.mark.parametrize("label", ["a\rb", "a\nb", "\tx", "a\x00b", "a\x1bb", "a\x85b", "a\u2028b"])
def test_control_characters_in_a_label_are_refused(api: httpx.Client, label: str) -> None:
    for body, loc in (
        ({"base": {"task": "roundabout", "label": label}, "grid": {}}, ["body", "base", "label"]),
        ({"base": {"task": "roundabout"}, "grid": {"label": ["ok", label]}}, ["body", "grid", "label"]),
    ):
        resp = api.post("/sweeps", json={"name": _name(), **body})
        assert resp.status_code == 422, resp.text[:300]
        err = resp.json()["detail"][0]
        assert err["loc"][: len(loc)] == loc and ("control characters" in err["msg"] or "NUL" in err["msg"]), err
    assert api.post("/sweeps", json={"name": f"a{label}b", "base": {"task": "roundabout"}}).status_code == 422


def test_export_csv_reads_back_exactly_the_runs_written(
    api: httpx.Client, hostile_sweep: tuple[int, int], server: Server, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import pandas as pd

    sweep_id, runs = hostile_sweep
    resp = api.get(f"/sweeps/{sweep_id}/export")
    stored = api.get(f"/sweeps/{sweep_id}/export", params={"format": "json"}).json()
    frame = pd.read_csv(io.StringIO(resp.text))
    assert frame.shape[0] == runs == len(stored)
    assert frame["run_id"].dtype.kind == "i" and list(frame["run_id"]) == [r["run_id"] for r in stored]
    rows = list(csv.DictReader(io.StringIO(resp.text, newline="")))
    assert [int(r["run_id"]) for r in rows] == [r["run_id"] for r in stored]
    for row, run in zip(rows, stored, strict=True):
        label = run["label"]
        assert row["label"] == ("'" + label if label[0] in "=+-@" else label)
        assert row["error"] == (run["error"] or "")  # CR, LF and CRLF inside the field, intact
        if run["normalized_score"] is not None:
            assert float(row["normalized_score"]) == run["normalized_score"]  # -3.5 stays a number
    assert any(run["error"] and "\r" in run["error"] for run in stored)
    assert -3.5 in set(frame["normalized_score"])
    assert not any(str(v).startswith(("=", "+", "-", "@", "\t", "\r")) for v in frame["label"])

    # the CLI writes the same file and counts runs, not lines
    monkeypatch.setenv("HIGOC_URL", server.url)
    monkeypatch.setenv("HIGOC_API_TOKEN", server.token)
    from typer.testing import CliRunner

    from workers.cli import app

    out = CliRunner().invoke(app, ["export", str(sweep_id), "--out", str(tmp_path / "runs.csv")])
    assert out.exit_code == 0, out.output
    assert f"wrote {runs} runs" in out.output
    assert pd.read_csv(tmp_path / "runs.csv").shape[0] == runs
    assert (tmp_path / "runs.csv").read_bytes() == resp.content


def test_table_csv_neutralises_formulas_and_keeps_numbers(api: httpx.Client, hostile_sweep: tuple[int, int]) -> None:
    import pandas as pd

    sweep_id, _ = hostile_sweep
    text = api.get(f"/sweeps/{sweep_id}/table", params={"rows": "label", "cols": "seed", "format": "csv"}).text
    frame = pd.read_csv(io.StringIO(text), keep_default_na=False)
    assert frame.shape[0] == len(HOSTILE_LABELS) * 2
    labels = set(frame["label"])
    assert labels == {("'" + v if v[0] in "=+-@" else v) for v in HOSTILE_LABELS}
    means = [float(m) for m in frame["normalized_score_mean"] if m != ""]
    assert -3.5 in means


def _md_cells(line: str) -> list[str]:
    """A GFM table row split at its unescaped pipes."""
    cells, cur, i = [], "", 0
    while i < len(line):
        ch = line[i]
        if ch == "\\" and i + 1 < len(line):
            cur += line[i : i + 2]
            i += 2
            continue
        if ch == "|":
            cells.append(cur)
            cur = ""
        else:
            cur += ch
        i += 1
    cells.append(cur)
    return cells[1:-1]  # the leading and trailing pipe


def _check_markdown(text: str, columns: int) -> None:
    table = text.split("\n\n")[0].splitlines()
    assert all(len(_md_cells(line)) == columns for line in table), table


def _check_latex(text: str, columns: int) -> None:
    assert "\n\n" not in text and "\r" not in text
    body = text.split("\\toprule\n", 1)[1].split("\\bottomrule", 1)[0]
    for line in body.splitlines():
        if line != "\\midrule":
            assert len(re.findall(r"(?<!\\)&", line)) == columns - 1, line
            assert line.endswith(" \\\\")


def test_markdown_and_latex_tables_keep_their_shape(api: httpx.Client, hostile_sweep: tuple[int, int]) -> None:
    sweep_id, _ = hostile_sweep
    for rows, cols, columns in (("label", "seed", 3), ("seed", "label", 1 + len(HOSTILE_LABELS))):
        params = {"rows": rows, "cols": cols}
        md = api.get(f"/sweeps/{sweep_id}/table", params={**params, "format": "markdown"}).text
        _check_markdown(md, columns)
        assert SPECIAL_LABEL.replace("\\", "\\\\").replace("|", "\\|") in md
        tex = api.get(f"/sweeps/{sweep_id}/table", params={**params, "format": "latex"}).text
        _check_latex(tex, columns)


def test_tables_of_labels_with_line_breaks_stay_one_line_per_row() -> None:
    """Labels stored before control characters were refused may still hold line breaks."""
    from service.tables import build_table, latex_escape, to_latex, to_markdown

    labels = ["a\n\nb", "c\r\nd|e", "f\rg", SPECIAL_LABEL]
    t = build_table([{"label": v, "seed": 0, "x": 1.0} for v in labels], "x", ["label"], ["seed"])
    md = to_markdown(t, 1)
    _check_markdown(md, 2)
    assert md.count("\n") == 2 + len(labels) + 2  # head, rule, rows, blank, note
    _check_latex(to_latex(t, 1), 2)
    assert latex_escape(SPECIAL_LABEL).count("\\textbackslash{}") == 2
    for ch in "&%$#_{}":
        assert f"\\{ch}" in latex_escape(SPECIAL_LABEL)


# -- a busy store says so ----------------------------------------------------------------------


def test_a_write_while_another_process_holds_the_lock_is_a_503(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Another connection holds SQLite's write lock (BEGIN IMMEDIATE, as a migration or a
    stuck dispatcher would): a write waits HIGOC_BUSY_TIMEOUT_S, then answers 503 with
    Retry-After, logged as a busy store; reads go on (WAL); once the lock is gone, writes do."""
    import sqlite3
    import time

    from .conftest import TOKEN, running_api

    body = {"name": _name(), "base": {"task": "roundabout", "preset": "smoke"}, "grid": {"seed": [0]}}
    with running_api(tmp_path / "higoc.db", TOKEN, busy_timeout_s=0.3) as srv, srv.client() as c:
        holder = sqlite3.connect(tmp_path / "higoc.db", isolation_level=None)
        try:
            holder.execute("BEGIN IMMEDIATE")
            t0 = time.monotonic()
            with caplog.at_level("WARNING", logger="service"):
                resp = c.post("/sweeps", json=body)
            waited = time.monotonic() - t0
            assert resp.status_code == 503, resp.text[:300]
            assert resp.headers["Retry-After"] == "1" and "busy" in resp.json()["detail"]
            assert waited < 5.0
            assert any("busy store" in r.getMessage() for r in caplog.records)
            assert c.get("/sweeps").status_code == 200
        finally:
            holder.rollback()
            holder.close()
        assert c.post("/sweeps", json=body).status_code == 201
        assert c.get("/sweeps").json()["total"] == 1


# -- Host: only the service's own names, token or not -------------------------------------------


@pytest.mark.parametrize("host", ["attacker.example", "attacker.example:8000", "127.0.0.1.attacker.example", ""])
@pytest.mark.parametrize("path", ["/api/v1/sweeps", "/api/v1/sweeps/", "/healthz", "/ui/", "/docs", "/openapi.json"])
def test_a_foreign_host_is_refused_on_every_route(server: Server, host: str, path: str) -> None:
    """DNS rebinding: a page whose name resolves to 127.0.0.1 reads nothing, even with a token
    set on the service (reads need none); the trailing-slash redirect echoes no foreign Host."""
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        resp = c.get(path, headers={"Host": host})
        assert resp.status_code == 400, (path, host, resp.status_code)
        assert "location" not in resp.headers and "this service's names" in resp.text
        assert (
            c.post("/api/v1/sweeps", headers={"Host": host, "Authorization": f"Bearer {server.token}"}).status_code
            == 400
        )


@pytest.mark.parametrize(
    "host", ["127.0.0.1", "localhost:8000", "LOCALHOST.", "[::1]:9", "[::1]", "127.1.2.3", "localhost:65535"]
)
def test_loopback_names_are_served(server: Server, host: str) -> None:
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        assert c.get("/api/v1/sweeps", headers={"Host": host}).status_code == 200
        redirect = c.get("/api/v1/sweeps/", headers={"Host": host})
        assert redirect.status_code == 307 and redirect.headers["location"].split("/")[2] == host


BAD_HOSTS = [
    "127.0.0.1:1@evil.example",  # issue 35: the text before the first colon was all the guard read
    "localhost:@evil.example",
    "[::1]evil.example",
    "localhost:80/evil",
    "localhost:8000:9",
    "127.0.0.1:",
    "127.0.0.1:99999",
    "127.0.0.1:+80",
    "[::1",
    "[evil.example]",
    "[::1]:80x",
    "127.0.0.1 :80",
    "user@localhost",
    "localhost?x",
    "localhost#x",
]


@pytest.mark.parametrize("host", BAD_HOSTS)
def test_a_host_that_is_not_host_and_port_is_refused(server: Server, host: str) -> None:
    """The Host header is RFC 3986's host and optional port only: a bracketed IPv6 address,
    an IPv4 address or a name, then ``:`` and digits; anything else is a 400, for reads and
    for writes, token or not."""
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        resp = c.get("/api/v1/sweeps", headers={"Host": host})
        assert resp.status_code == 400, (host, resp.status_code)
        assert "this service's names" in resp.text
        write = c.post(
            "/api/v1/sweeps",
            json={"name": _name(), "base": {"task": "roundabout"}, "grid": {}},
            headers={"Host": host, "Authorization": f"Bearer {server.token}"},
        )
        assert write.status_code == 400, (host, write.status_code)


# -- bounded reads: the work of one request, and how many run at once ---------------------------


def test_a_comparison_of_a_big_sweep_stays_in_bounded_memory() -> None:
    """2 labels x 2,500 seeds at the most reps the work cap allows (20M / 7,500 = 2,666): the
    bootstrap is drawn in blocks. Before, the paired difference alone held a (reps, seeds)
    index array and its gather at once: 100 MB here, 4 GB at 100,000 reps."""
    import tracemalloc

    from service import analysis
    from service.settings import Settings

    seeds = 2500
    rng = np.random.default_rng(0)
    rows = [
        {"label": label, "seed": s, "group_key": label, "normalized_score": float(rng.normal(50 + 5 * i, 10))}
        for i, label in enumerate(("A", "B"))
        for s in range(seeds)
    ]
    reps = Settings().max_bootstrap_work // analysis.resampled_runs(rows, "label", "normalized_score", ("A", "B"))
    tracemalloc.start()
    try:
        out = analysis.compare(rows, "label", "A", "B", "normalized_score", reps, 0.95)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert out["difference"]["seeds"] == seeds and out["difference"]["high"] < 0
    assert peak < 64 * 2**20, f"peak {peak / 2**20:.1f} MiB"


@pytest.fixture(scope="module")
def capped_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, FastAPI, int]]:
    """The API with a tiny bootstrap-work cap and one heavy read at a time, over a finished
    sweep: (server, its app, the sweep id)."""
    from service.queue import RunQueue
    from service.store import make_engine

    from .conftest import TOKEN, finish_sweep, running_api

    apps: list[FastAPI] = []
    db = tmp_path_factory.mktemp("capped") / "higoc.db"
    with running_api(db, TOKEN, apps.append, max_bootstrap_work=10_000, max_heavy_reads=1) as srv:
        engine = make_engine(srv.db_url)
        try:
            with srv.client() as c:
                sweep_id = finish_sweep(c, RunQueue(engine), _name())
        finally:
            engine.dispose()
        yield srv, apps[0], sweep_id


def test_the_work_of_one_read_is_capped(capped_server: tuple[Server, FastAPI, int]) -> None:
    srv, _, sweep_id = capped_server
    with srv.client(token=None) as c:
        # H = 3 and H = 1 (HiGoC) 3 runs each: 6 resampled, plus at most 3 common seeds
        h = {"field": "horizon", "a": "3", "b": "1"}
        for path, params, ok in (
            ("compare", {**h, "reps": 1200}, {**h, "reps": 1100}),
            ("iqm", {"reps": 1000}, {"reps": 900}),
        ):
            resp = c.get(f"/sweeps/{sweep_id}/{path}", params=params)
            assert resp.status_code == 422, resp.text[:300]
            err = resp.json()["detail"][0]
            assert err["loc"] == ["query", "reps"] and "HIGOC_MAX_BOOTSTRAP_WORK" in err["msg"]
            assert err["type"] == "too_much_work" and err["max_bootstrap_work"] == 10_000
            assert c.get(f"/sweeps/{sweep_id}/{path}", params=ok).status_code == 200
        too_many = c.get(f"/sweeps/{sweep_id}/iqm", params={"reps": 100_001})
        assert too_many.status_code == 422 and too_many.json()["detail"][0]["loc"] == ["query", "reps"]


def test_heavy_reads_past_the_limit_get_a_503(capped_server: tuple[Server, FastAPI, int]) -> None:
    srv, app, sweep_id = capped_server
    gate = app.state.heavy_reads
    assert gate.acquire(timeout=5)  # the one slot, as a long comparison would hold it
    try:
        with srv.client(token=None) as c:
            for path, params in (("compare", {"a": "HiGoC", "b": "CQL", "reps": 100}), ("iqm", {"reps": 100})):
                resp = c.get(f"/sweeps/{sweep_id}/{path}", params=params)
                assert resp.status_code == 503, resp.text[:300]
                assert resp.headers["Retry-After"] == "2" and "HIGOC_MAX_HEAVY_READS" in resp.text
            assert c.get(f"/sweeps/{sweep_id}/table").status_code == 200  # other reads go on
    finally:
        gate.release()
    with srv.client(token=None) as c:
        assert c.get(f"/sweeps/{sweep_id}/iqm", params={"reps": 100}).status_code == 200
