"""The dashboard as a person uses it: the real uvicorn serves it, a real headless Chromium
(Debian's chromium package, driven by Playwright; no browser is downloaded) opens its pages,
and what the pages show is checked against the API's JSON: the ablation table cell by cell,
the charts drawn, the comparison, the run and queue pages, and the write buttons' token; that
labels reach the charts as text; and that /docs renders from this origin alone. A page may
not raise a script error nor trip its Content-Security-Policy."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from bench.dashboard_bench import CHROMIUM_ARGS
from service.queue import RunQueue
from service.store import make_engine

from .conftest import TOKEN, Server, finish_sweep

PLOTLY_BLUE = (31, 119, 180)  # the first trace's colour


def chromium_path() -> str:
    path = os.environ.get("HIGOC_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed under CI: .ci/run (make browser) must install it")
        pytest.skip("chromium is not installed (make browser: apt-get install chromium)")
    return path


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    exe = chromium_path()
    playwright = pytest.importorskip("playwright.sync_api")
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)  # a fresh profile
        try:
            yield b
        finally:
            b.close()


@pytest.fixture()
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    # chromium logs each thing the Content-Security-Policy refused ("Refused to execute ...")
    pg.on("console", lambda m: errors.append(m.text) if "Content Security Policy" in m.text else None)
    pg.on("dialog", lambda d: d.accept())
    try:
        yield pg
    finally:
        context.close()
    assert not errors, errors  # no script error on any page


def _finished(server: Server) -> int:
    engine = make_engine(server.db_url)
    try:
        with server.client() as c:
            return finish_sweep(c, RunQueue(engine), f"dash-{uuid.uuid4().hex[:6]}")
    finally:
        engine.dispose()


@pytest.fixture(scope="module")
def finished(server: Server) -> int:
    return _finished(server)


def _open(page: Any, url: str) -> None:
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']", timeout=20_000)


def _page_table(page: Any) -> dict[str, Any]:
    """The ablation table as the page shows it: headers, row labels and each cell's numbers."""
    return page.evaluate("""() => {
      const t = document.getElementById('ablation');
      const num = (s) => s === '' ? null : Number(s);
      return {
        head: [...t.querySelectorAll('thead th')].map((th) => th.textContent),
        rows: [...t.querySelectorAll('tbody tr')].map((tr) => ({
          labels: [...tr.querySelectorAll('th')].map((th) => th.textContent),
          cells: [...tr.querySelectorAll('td')].map((td) => td.dataset.missing ? null : {
            mean: Number(td.dataset.mean), std: num(td.dataset.std), n: Number(td.dataset.n),
            low: num(td.dataset.low), high: num(td.dataset.high), text: td.textContent}),
        })),
      };
    }""")


def _label(v: Any) -> str:
    return "-" if v is None else str(v)


def _assert_same_table(shown: dict[str, Any], js: dict[str, Any]) -> None:
    assert shown["head"] == [*js["rows"], *(", ".join(_label(v) for v in c) for c in js["col_values"])]
    assert [r["labels"] for r in shown["rows"]] == [[_label(v) for v in r] for r in js["row_values"]]
    for i, row in enumerate(shown["rows"]):
        for j, cell in enumerate(row["cells"]):
            want = js["cells"][i][j]
            if want is None:
                assert cell is None, (i, j, cell)
                continue
            assert cell is not None, (i, j)
            assert (cell["mean"], cell["std"], cell["n"]) == (want["mean"], want["std"], want["n"]), (i, j)
            iv = js["intervals"][i][j] if js.get("intervals") else None
            assert (cell["low"], cell["high"]) == ((iv[0], iv[1]) if iv else (None, None)), (i, j)


def test_the_api_process_loads_no_torch_ray_or_plotting_library() -> None:
    code = (
        "import sys, tempfile\n"
        "from fastapi.testclient import TestClient\n"
        "from service.app import create_app\n"
        "from service.settings import Settings\n"
        "d = tempfile.mkdtemp()\n"
        "with TestClient(create_app(Settings(database_url=f'sqlite:///{d}/x.db')), base_url='http://127.0.0.1') as c:\n"
        "    assert c.get('/ui').status_code == 200, c.get('/ui').text\n"
        "    js = c.get('/ui/static/plotly.min.js')\n"
        "    assert js.status_code == 200 and len(js.content) > 1_000_000, len(js.content)\n"
        "print(sorted(m for m in ('torch', 'ray', 'matplotlib', 'plotly', 'pandas') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_pages_send_no_script_from_elsewhere_and_refuse_framing(server: Server, finished: int) -> None:
    resp = httpx.get(f"{server.url}/ui/sweeps/{finished}")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/html")
    csp = resp.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp and resp.headers["x-frame-options"] == "DENY"
    assert "http://" not in resp.text and "https://" not in resp.text  # every asset is served from here
    assert TOKEN not in resp.text
    assert httpx.get(f"{server.url}/ui/sweeps/987654").status_code == 404
    assert httpx.get(f"{server.url}/ui/static/../app.py").status_code == 404
    assert httpx.get(f"{server.url}/", follow_redirects=False).headers["location"] == "/ui"


def test_sweep_page_table_equals_the_api_and_the_charts_draw(page: Any, server: Server, finished: int) -> None:
    _open(page, f"{server.url}/ui/sweeps/{finished}")
    api = server.client(token=None)
    default = api.get(f"/sweeps/{finished}/table", params={"rows": "quality,horizon", "cols": "label"}).json()
    _assert_same_table(_page_table(page), default)
    shown = _page_table(page)
    assert shown["rows"][0]["cells"][0]["text"] == "70.0 ± 10.0 (n=3)" and shown["rows"][0]["cells"][1] is None

    # a budget ablation: rows over a group field, and intervals in place of the std
    page.fill("#rows", "policy.steps")
    page.select_option("#interval", "ci")
    page.wait_for_function(
        "() => document.querySelector('#ablation th').textContent === 'policy.steps' "
        "&& document.querySelector('#ablation td[data-low]:not([data-low=\"\"])')"
    )
    ci = api.get(f"/sweeps/{finished}/table", params={"rows": "policy.steps", "cols": "label", "interval": "ci"}).json()
    _assert_same_table(_page_table(page), ci)
    page.fill("#rows", "policy.nope")
    page.click("#show-table")
    page.wait_for_selector("#table-error")
    assert "unknown field 'policy.nope'" in page.text_content("#table-error")

    # the learning-curve charts: plotly drew a line per group and a band, in the SVG and on screen
    page.wait_for_selector("#chart-score[data-drawn]")
    page.wait_for_selector("#chart-loss[data-drawn]")
    assert page.get_attribute("#chart-score", "data-drawn") == "4"  # 2 groups x (band + mean line)
    lines = page.eval_on_selector_all(
        "#chart-score .scatterlayer path.js-line", "ps => ps.map((p) => p.getAttribute('d') || '')"
    )
    assert len(lines) >= 2 and all(d.startswith("M") and "L" in d for d in lines[:2])
    legend = page.text_content("#chart-score .legend")
    assert "HiGoC (n=3)" in legend and "CQL (n=3)" in legend  # seeds, not runs (HiGoC: 6 runs over 3 seeds)
    # the legend stands right of the plot, clear of the x-axis title
    legend_box = page.locator("#chart-score .legend").bounding_box()
    title_box = page.locator("#chart-score .xtitle").bounding_box()
    assert legend_box["x"] >= title_box["x"] + title_box["width"] or (
        legend_box["y"] >= title_box["y"] + title_box["height"]
        or title_box["y"] >= legend_box["y"] + legend_box["height"]
    ), (legend_box, title_box)
    assert page.text_content("#chart-loss .gtitle") == "critic/loss by label"
    from PIL import Image

    shot = Image.open(io.BytesIO(page.locator("#chart-score").screenshot())).convert("RGB")
    blue = sum(1 for px in shot.getdata() if all(abs(a - b) < 30 for a, b in zip(px, PLOTLY_BLUE, strict=True)))
    assert blue > 200, blue  # the first group's line is on screen

    # the comparison the page shows is the API's
    # HiGoC (policy.steps 30) against CQL (20 and 40): no cell otherwise equal, so no comparison
    page.wait_for_selector("#compare-error")
    cmp = api.get(f"/sweeps/{finished}/compare", params={"a": "HiGoC", "b": "CQL"})
    assert page.text_content("#compare-error").endswith(cmp.json()["detail"][0]["msg"])
    assert "policy.steps: 30 against 20, 40" in page.text_content("#compare-error")
    page.fill("#cmp-field", "horizon")
    page.dispatch_event("#cmp-field", "change")
    page.wait_for_function("() => document.querySelector('#cmp-a').value === '1'")
    page.select_option("#cmp-a", "3")
    page.select_option("#cmp-b", "1")
    page.click("#compare")
    page.wait_for_function(
        "() => document.querySelector('#cmp-mean') && document.querySelector('#cmp-mean').textContent === '+11.0'"
    )
    # three seeds: the interval with its n, and no verdict
    assert page.text_content("#cmp-verdict") == "n = 3: too few seeds to call"
    assert page.text_content("#cmp-interval").endswith("(n = 3)")
    assert page.text_content("#cmp-prob") == "1.00"
    assert len(page.query_selector_all("#run-list tbody tr")) == 12
    api.close()


def test_the_filter_narrows_table_curves_and_comparison(page: Any, server: Server, finished: int) -> None:
    _open(page, f"{server.url}/ui/sweeps/{finished}")
    page.wait_for_selector("#chart-score[data-drawn]")
    page.fill("#where", "label=CQL")
    page.press("#where", "Enter")
    page.wait_for_function("() => document.querySelectorAll('#ablation thead th').length === 3")
    api = server.client(token=None)
    only = api.get(
        f"/sweeps/{finished}/table", params={"rows": "quality,horizon", "cols": "label", "where": "label=CQL"}
    ).json()
    _assert_same_table(_page_table(page), only)
    assert only["col_values"] == [["CQL"]]
    assert page.text_content("#where-note") == "only runs with label=CQL"
    # the unfiltered chart's legend holds 'CQL (n=3)' too: wait for the legend to be CQL's alone
    page.wait_for_function("() => document.querySelector('#chart-score .legend').textContent === 'CQL (n=3)'")
    assert "HiGoC" not in page.text_content("#chart-score .legend")
    # the comparison is filtered too: within CQL, 40 against 20 steps (seeds 0 and 1)
    page.fill("#cmp-field", "policy.steps")
    page.dispatch_event("#cmp-field", "change")
    page.wait_for_function("() => document.querySelector('#cmp-a').options.length === 2")
    page.select_option("#cmp-a", "40")
    page.select_option("#cmp-b", "20")
    page.click("#compare")
    page.wait_for_function(
        "() => document.querySelector('#cmp-mean') && document.querySelector('#cmp-mean').textContent === '+5.0'"
    )
    assert page.text_content("#cmp-verdict") == "n = 2: too few seeds to call"
    assert page.text_content("#cmp-cells") == "1 (CQL)"
    api.close()


def test_sweeps_queue_and_run_pages_show_what_the_api_says(
    page: Any, server: Server, finished: int, server_queue: RunQueue
) -> None:
    api = server.client(token=None)
    _open(page, f"{server.url}/ui")
    sw = api.get(f"/sweeps/{finished}").json()
    row = page.locator(f"tr[data-sweep='{finished}']")
    assert row.locator("td").nth(1).text_content() == sw["name"]
    assert [row.locator(f"td[data-status='{s}']").text_content() for s in sw["counts"]] == [
        str(n) for n in sw["counts"].values()
    ]

    # a run that failed with its error kept, and one that reused another run's artifact
    body = {
        "name": f"dash-run-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": {"seed": [0, 1]},
    }
    ids = server.client().post("/sweeps", json=body).json()["run_ids"]
    owner = f"dash-{uuid.uuid4().hex}"
    claimed = {
        c.id: c for c in server_queue.claim(owner, 600, limit=2, sweep_id=api.get(f"/runs/{ids[0]}").json()["sweep_id"])
    }
    assert set(claimed) == set(ids)
    key = uuid.uuid4().hex
    server_queue.record_artifact("dataset", key, "/tmp/d.npz", 100, ids[0])
    server_queue.mark_artifact_used("dataset", key, ids[0])
    server_queue.mark_artifact_used("dataset", key, ids[1])
    # the dispatcher's header, then Ray's coloured traceback: the page leads with the cause
    error = 'stage policy k failed:\n\x1b[36mray::policy()\x1b[39m (pid=1)\n  File "t.py", line 1\nValueError: boom'
    assert server_queue.fail(ids[0], owner, error, retryable=False) == "failed"

    _open(page, f"{server.url}/ui/queue")
    q = api.get("/queue").json()
    assert [page.text_content(f"#queue-counts td[data-status='{s}']") for s in q["counts"]] == [
        str(n) for n in q["counts"].values()
    ]
    assert page.text_content("h2").startswith(f"leases held: {q['leases_held']}")
    assert page.locator(f"#leases a[href='/ui/runs/{ids[1]}']").count() == 1
    assert "null" not in page.text_content("#main") and "undefined" not in page.text_content("#main")

    _open(page, f"{server.url}/ui/runs/{ids[0]}")
    assert "ValueError: boom" in page.text_content("#run-error")
    assert page.text_content("#run-cause") == "ValueError: boom"
    assert "\x1b" not in page.text_content("#run-error") and "[36m" not in page.text_content("#run-error")
    assert "null" not in page.text_content("#run-info") and "undefined" not in page.text_content("#main")
    assert page.text_content("#run-info .status") == "failed"
    assert page.get_attribute("#run-artifacts td[data-reused]", "data-reused") == "0"
    assert page.locator("button", has_text="cancel run").count() == 0  # finished: nothing to cancel
    import json

    assert json.loads(page.text_content("#run-config")) == api.get(f"/runs/{ids[0]}").json()["config"]
    _open(page, f"{server.url}/ui/runs/{ids[1]}")
    assert page.get_attribute("#run-artifacts td[data-reused]", "data-reused") == "1"
    assert page.text_content("#run-artifacts a") == f"run {ids[0]}"

    # the sweep's runs table: the failed run's cause, not its error's first line (the header)
    _open(page, f"{server.url}/ui/sweeps/{api.get(f'/runs/{ids[0]}').json()['sweep_id']}")
    row = page.locator("#run-list tbody tr", has=page.locator(f"a[href='/ui/runs/{ids[0]}']"))
    assert row.locator("td.error-text").text_content() == "ValueError: boom"

    _open(page, f"{server.url}/ui/runs/1")  # a finished run of the sweep: its result and curves
    result = api.get("/runs/1").json()["result"]
    if result is not None:
        assert (
            float(page.get_attribute("#run-result td[data-normalized_score]", "data-normalized_score"))
            == result["normalized_score"]
        )
    api.close()


def test_write_buttons_need_the_token_typed_into_the_page(page: Any, server: Server) -> None:
    body = {
        "name": f"dash-cancel-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": {"seed": [0, 1]},
    }
    sweep_id = server.client().post("/sweeps", json=body).json()["id"]
    _open(page, f"{server.url}/ui/sweeps/{sweep_id}")
    page.click("button:has-text('cancel sweep')")
    page.wait_for_selector("#notice .bad")
    assert "needs its token" in page.text_content("#notice")
    api = server.client(token=None)
    assert api.get(f"/sweeps/{sweep_id}").json()["counts"]["queued"] == 2  # nothing changed

    page.fill("#token", TOKEN)
    page.click("#token-save")
    assert page.text_content("#token-state") == "token set"
    page.click("button:has-text('cancel sweep')")
    page.wait_for_function(
        "() => [...document.querySelectorAll('#notice div')].some((d) => d.textContent.includes('2 queued runs cancelled'))"
    )
    assert api.get(f"/sweeps/{sweep_id}").json()["counts"]["cancelled"] == 2
    page.click("button:has-text('retry failed and cancelled')")
    page.wait_for_function(
        "() => [...document.querySelectorAll('#notice div')].some((d) => d.textContent.includes('2 runs queued again'))"
    )
    assert api.get(f"/sweeps/{sweep_id}").json()["counts"]["queued"] == 2
    # the token lives in this tab's sessionStorage: never in the URL or the page
    assert TOKEN not in page.url and TOKEN not in page.content()
    api.close()


def test_an_open_service_takes_the_pages_writes_from_loopback(page: Any, open_server: Server) -> None:
    """Without a token the page's same-origin POST carries a loopback Origin, which LoopbackGuard
    lets through; a cross-site Origin is refused (tests/service/test_loopback_guard.py)."""
    body = {
        "name": f"dash-open-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": {"seed": [0]},
    }
    with open_server.client(token=None) as api:
        sweep_id = api.post("/sweeps", json=body).json()["id"]
        _open(page, f"{open_server.url}/ui/sweeps/{sweep_id}")
        assert page.text_content("#token-state") == "read-only"
        page.click("button:has-text('cancel sweep')")
        page.wait_for_function(
            "() => [...document.querySelectorAll('#notice div')].some((d) => d.textContent.includes('1 queued runs cancelled'))"
        )
        assert api.get(f"/sweeps/{sweep_id}").json()["counts"]["cancelled"] == 1
        evil = api.post(f"/sweeps/{sweep_id}/retry", headers={"Origin": "http://evil.example"})
        assert evil.status_code == 403


def test_a_sweep_page_follows_its_runs_live(page: Any, server: Server, server_queue: RunQueue) -> None:
    body = {
        "name": f"dash-live-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": {"seed": [0, 1]},
    }
    sweep_id = server.client().post("/sweeps", json=body).json()["id"]
    _open(page, f"{server.url}/ui/sweeps/{sweep_id}")
    assert page.text_content("#counts td[data-status='queued']") == "2"
    assert page.locator("#ablation td[data-missing]").count() == 1  # no result yet: missing, not 0
    from service.queue import RunResult

    owner = f"live-{uuid.uuid4().hex}"
    for c in server_queue.claim(owner, 600, limit=2, sweep_id=sweep_id):
        assert server_queue.complete(c.id, owner, RunResult(40.0 + 10 * c.config["seed"], 1.0, 0.0, 0.0, 2, [1.0, 1.0]))
    # the page polls every 3 s and redraws once the counts change, without a reload
    page.wait_for_function(
        "() => document.querySelector(\"#counts td[data-status='succeeded']\").textContent === '2'", timeout=15_000
    )
    page.wait_for_selector("#ablation td[data-mean]", timeout=15_000)
    assert page.text_content("#ablation td[data-mean]") == "45.0 ± 7.1 (n=2)"


# plotly renders a subset of HTML in trace names, hover text and titles, and fills %{...} in
# hover templates: labels and curve names like these must still reach the page as text
MARKUP_LABELS = ('<a href="https://evil.example/">evil</a>', "<b>bold</b> %{y} & 'q\"")
MARKUP_CURVE = '<a href="https://evil.example/">x</a><b>loss</b>'


def test_markup_in_labels_and_curve_names_reaches_the_charts_as_text(
    page: Any, server: Server, server_queue: RunQueue
) -> None:
    from service.queue import Metric, RunResult

    body = {
        "name": f"dash-markup-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke"},
        "grid": {"label": list(MARKUP_LABELS), "seed": [0, 1]},
    }
    sweep_id = server.client().post("/sweeps", json=body).json()["id"]
    owner = f"markup-{uuid.uuid4().hex}"
    for c in server_queue.claim(owner, 600, limit=4, sweep_id=sweep_id):
        curve = [Metric(st, "curve/normalized_score", st + c.config["seed"]) for st in (10, 20, 30)]
        curve += [Metric(st, MARKUP_CURVE, 10.0 / st) for st in (10, 20, 30)]
        assert server_queue.complete(c.id, owner, RunResult(50.0, 1.0, 0.0, 0.0, 2, [1.0, 1.0]), curve)
    _open(page, f"{server.url}/ui/sweeps/{sweep_id}")
    page.wait_for_selector("#chart-score[data-drawn]")
    page.wait_for_selector("#chart-loss[data-drawn]")
    # hover the first label's line (trace 0 is its band) so that its hover text is drawn too
    page.evaluate("() => Plotly.Fx.hover('chart-score', [{curveNumber: 1, pointNumber: 0}])")
    page.wait_for_selector("#chart-score .hoverlayer .hovertext")
    shown = page.evaluate("""() => {
      const XLINK = 'http://www.w3.org/1999/xlink';
      const href = (a) => a.getAttribute('href') || a.getAttributeNS(XLINK, 'href') || '';
      const charts = [...document.querySelectorAll('.chart')];
      return {
        links: [...document.querySelectorAll('a')].map(href),
        bold: charts.flatMap((c) => [...c.querySelectorAll('b, tspan')])
          .filter((t) => t.localName === 'b' || /bold/.test(t.getAttribute('style') || '')).length,
        legend: [...document.querySelectorAll('#chart-score .legendtext')].map((t) => t.textContent),
        hover: document.querySelector('#chart-score .hoverlayer .hovertext').textContent,
        title: document.querySelector('#chart-loss .gtitle').textContent,
        ytitle: document.querySelector('#chart-loss .ytitle').textContent,
      };
    }""")
    assert not [h for h in shown["links"] if "evil.example" in h], shown["links"]
    assert shown["bold"] == 0
    assert sorted(shown["legend"]) == sorted(f"{v} (n=2)" for v in MARKUP_LABELS)
    assert shown["hover"].startswith(MARKUP_LABELS[0]) and "step 10" in shown["hover"]
    assert shown["title"] == f"{MARKUP_CURVE} by label" and shown["ytitle"] == MARKUP_CURVE


def test_the_docs_page_renders_swagger_ui_from_this_origin_alone(page: Any, server: Server) -> None:
    resp = httpx.get(f"{server.url}/docs")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/html")
    assert "http://" not in resp.text and "https://" not in resp.text  # no CDN, no validator badge
    csp = resp.headers["content-security-policy"]
    script_src = next(d for d in csp.split("; ") if d.startswith("script-src ")).split()[1:]
    assert script_src[0] == "'self'" and all(s.startswith("'sha256-") for s in script_src[1:]), csp
    assert "frame-ancestors 'none'" in csp and resp.headers["x-frame-options"] == "DENY"
    assert httpx.get(f"{server.url}/redoc").status_code == 404  # FastAPI's ReDoc loads from CDNs: off
    assert httpx.get(f"{server.url}/docs/static/../app.py").status_code == 404

    elsewhere: list[str] = []
    page.on("request", lambda r: None if r.url.startswith((server.url, "data:")) else elsewhere.append(r.url))
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".swagger-ui .opblock", timeout=20_000)
    schema = httpx.get(f"{server.url}/openapi.json").json()
    operations = sum(len(methods) for methods in schema["paths"].values())
    # every operation of every tag is listed (an operation in two tags is listed in both)
    page.wait_for_function(f"() => document.querySelectorAll('.swagger-ui .opblock').length >= {operations}")
    assert page.text_content(".swagger-ui .info .title").startswith("higoc")
    assert page.locator(".swagger-ui .authorize").count() == 1  # the bearer scheme of the write routes
    assert not elsewhere, elsewhere


def test_the_run_page_leads_with_what_the_run_is_and_strips_its_episodes(
    page: Any, server: Server, server_queue: RunQueue
) -> None:
    from service.queue import RunResult

    body = {
        "name": f"dash-head-{uuid.uuid4().hex[:6]}",
        "base": {
            "task": "roundabout",
            "preset": "smoke",
            "quality": "expert",
            "algo": "higoc",
            "label": "HiGoC-x",
            "horizon": 3,
            "goal_period": 4,
            "goal_noise_prob": 0.5,
            "policy": {"steps": 321},
        },
        "grid": {"seed": [7]},
    }
    (run_id,) = server.client().post("/sweeps", json=body).json()["run_ids"]
    owner = f"head-{uuid.uuid4().hex}"
    (c,) = server_queue.claim(owner, 600, limit=1, sweep_id=server.client().get(f"/runs/{run_id}").json()["sweep_id"])
    outcomes = ["crash", "off_road", "success", "time_up", "success"] * 8  # 40 episodes
    extra = {
        "crashes": [o in ("crash", "off_road") for o in outcomes],
        "successes": [o == "success" for o in outcomes],
        "off_roads": [o == "off_road" for o in outcomes],
        "off_road_rate": 0.2,
        "lengths": [50] * 40,
        "precision": {"compute_dtype": "float32", "cpu": "avx512"},
    }
    result = RunResult(33.0, 2.0, 0.4, 0.4, 40, [1.0] * 40, extra=extra)
    assert server_queue.complete(c.id, owner, result)

    _open(page, f"{server.url}/ui/runs/{run_id}")
    facts = page.evaluate(
        "() => Object.fromEntries([...document.querySelectorAll('#run-head [data-field]')]"
        ".map((d) => [d.dataset.field, d.querySelector('dd').textContent]))"
    )
    data = server.client().get(f"/runs/{run_id}").json()["config"]["data"]["behaviour"]
    assert facts == {
        "algo": "higoc",
        "label": "HiGoC-x",
        "task": "roundabout",
        "data": f"{data} expert",
        "H": "3",
        "N": "4",
        "eta": "0.5",
        "seed": "7",
        "precision": "float32 on avx512",
        "steps": "321",
        "preset": "smoke",
    }
    # the header is the first thing under the title, and the episodes are on the first screen too
    box = page.locator("#run-head").bounding_box()
    assert box is not None and box["y"] < 200
    strip = page.locator("#run-episodes").bounding_box()
    assert strip is not None and strip["y"] + strip["height"] < 900
    # one small cell per episode, in order, coloured by how it ended
    shown = page.eval_on_selector_all("#run-episodes .ep", "cells => cells.map((c) => c.dataset.outcome)")
    assert shown == outcomes
    cells = page.locator("#run-episodes .ep")
    first, fifth = cells.nth(0).bounding_box(), cells.nth(4).bounding_box()
    assert (
        first is not None and fifth is not None and first["height"] <= 16 and abs(first["y"] - fifth["y"]) < 1
    )  # a strip
    colours = page.eval_on_selector_all(
        "#run-episodes .ep", "cells => cells.slice(0, 4).map((c) => getComputedStyle(c).backgroundColor)"
    )
    assert len(set(colours)) == 4
    assert "off-road 8" in page.text_content("#run-episode-key") and "crash 8" in page.text_content("#run-episode-key")
    # off-road beside the collision rate; the per-episode lists are not printed one value a line
    assert page.get_attribute("#run-result td[data-off_road_rate]", "data-off_road_rate") == "0.2"
    assert page.get_attribute("#run-result td[data-collision_rate]", "data-collision_rate") == "0.4"
    extra_text = page.text_content("#run-extra")
    assert "crashes" not in extra_text and "avx512" in extra_text
    # the config is on the page, above the artifacts and pictures
    config_y = page.locator("#run-config").bounding_box()["y"]
    assert config_y < page.locator("h2", has_text="artifacts (stages)").bounding_box()["y"]
    page.screenshot(path=os.environ.get("HIGOC_SHOTS", "/tmp") + "/run-page.png", full_page=True)


def test_the_sweep_runs_table_sorts_filters_and_shows_metrics(page: Any, server: Server, finished: int) -> None:
    _open(page, f"{server.url}/ui/sweeps/{finished}")
    heads = page.eval_on_selector_all("#run-list thead th", "ths => ths.map((t) => t.dataset.sort)")
    assert {"normalized_score", "collision_rate", "off_road_rate", "success_rate", "progress"} <= set(heads)

    def column(key: str) -> list[str]:
        return page.eval_on_selector_all(
            f"#run-list tbody td[data-col='{key}']", "tds => tds.map((t) => t.dataset.value)"
        )

    assert [int(x) for x in column("id")] == sorted(int(x) for x in column("id"))  # oldest first
    page.click("#run-list th[data-sort='normalized_score']")
    scores = column("normalized_score")
    have = [float(x) for x in scores if x]
    assert have == sorted(have) and len(have) == 11 and scores[-1] == ""  # ascending; no result last
    page.click("#run-list th[data-sort='normalized_score']")
    scores = column("normalized_score")
    have = [float(x) for x in scores if x]
    assert have == sorted(have, reverse=True) and scores[-1] == ""
    assert page.get_attribute("#run-list th[data-sort='normalized_score']", "aria-sort") == "descending"
    assert page.text_content("#run-list tbody tr td[data-col='normalized_score']") == "92.0"
    assert page.text_content("#run-list tbody tr td[data-col='collision_rate']") == "0.10"

    page.fill("#run-filter", "label=cql")
    page.wait_for_function("() => document.querySelectorAll('#run-list tbody tr').length === 6")
    assert set(page.eval_on_selector_all("#run-list td[data-col='label']", "tds => tds.map((t) => t.textContent)")) == {
        "CQL"
    }
    page.fill("#run-filter", "higoc 92.0")
    page.wait_for_function("() => document.querySelectorAll('#run-list tbody tr').length === 1")
    page.fill("#run-filter", "")
    page.wait_for_function("() => document.querySelectorAll('#run-list tbody tr').length === 12")


def test_running_runs_show_their_stages_progress_on_the_sweep_and_run_pages(
    page: Any, server: Server, server_queue: RunQueue
) -> None:
    from .conftest import own_data_seed, write_progress

    body = {
        "name": f"dash-progress-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke", "data": {"seed": own_data_seed()}},
        "grid": {"seed": [0, 1]},
    }
    created = server.client().post("/sweeps", json=body).json()
    owner = f"progress-{uuid.uuid4().hex}"
    a, b = server_queue.claim(owner, 600, limit=2, sweep_id=created["id"])
    write_progress(server.artifacts, a.config, step=1200, steps=3000, steps_per_s=25.0, eta_s=300.0)

    _open(page, f"{server.url}/ui/sweeps/{created['id']}")
    cell = page.locator(f"#run-list tr[data-run='{a.id}'] td[data-col='progress']")
    assert cell.text_content() == "policy 1200/3000 · 5 min left"
    assert "policy 1200/3000 steps (40 %), 25.0 steps/s" in (cell.locator("span").first.get_attribute("title") or "")
    assert cell.get_attribute("data-value") == "0.4"
    bar = cell.locator(".step-bar span").bounding_box()
    whole = cell.locator(".step-bar").bounding_box()
    assert bar is not None and whole is not None and abs(bar["width"] / whole["width"] - 0.4) < 0.02
    assert page.text_content(f"#run-list tr[data-run='{b.id}'] td[data-col='progress']") == ""
    # the page follows the stage: a newer write shows without a reload
    write_progress(server.artifacts, a.config, step=2700, steps=3000, steps_per_s=25.0, eta_s=12.0)
    page.wait_for_function(
        f"() => document.querySelector(\"#run-list tr[data-run='{a.id}'] td[data-col='progress']\")"
        ".textContent.includes('2700/3000')",
        timeout=15_000,
    )
    page.screenshot(path=os.environ.get("HIGOC_SHOTS", "/tmp") + "/sweep-progress.png", full_page=True)

    _open(page, f"{server.url}/ui/runs/{a.id}")
    assert page.get_attribute("#run-progress", "data-stage") == "policy"
    assert "2700/3000 steps (90 %)" in page.text_content("#run-progress")
    _open(page, f"{server.url}/ui/runs/{b.id}")
    assert page.locator("#run-progress").count() == 0


def test_a_finished_sweep_of_one_label_loads_without_an_error_or_a_cancel_button(
    page: Any, server: Server, server_queue: RunQueue
) -> None:
    """One label (the compare field's default) has nothing to compare it with: the page says so
    instead of showing the API's "a and b must differ"; a finished sweep offers no cancel."""
    body = {
        "name": f"dash-one-{uuid.uuid4().hex[:6]}",
        "base": {"task": "roundabout", "preset": "smoke", "label": "only"},
        "grid": {"seed": [0, 1]},
    }
    sweep_id = server.client().post("/sweeps", json=body).json()["id"]
    from service.queue import RunResult

    owner = f"one-{uuid.uuid4().hex}"
    for c in server_queue.claim(owner, 600, limit=2, sweep_id=sweep_id):
        assert server_queue.complete(c.id, owner, RunResult(40.0 + c.config["seed"], 1.0, 0.0, 0.0, 2, [1.0, 1.0]))
    _open(page, f"{server.url}/ui/sweeps/{sweep_id}")
    page.wait_for_selector("#comparison p", timeout=20_000)
    assert page.locator("#compare-error").count() == 0
    assert page.locator("#sweep-head .error-text, #comparison .error-text").count() == 0
    assert "one value" in page.text_content("#compare-none")
    assert page.locator("button:has-text('cancel sweep')").count() == 0
    assert page.locator("button:has-text('retry failed and cancelled')").count() == 1
