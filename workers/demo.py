"""`higoc demo`: the README's main job. Starts `higoc serve`, submits the demo sweep over HTTP,
shows progress, prints the ablation tables and stops everything it started.

The service runs as a child process (its log goes to var/demo-serve.log), so Ctrl-C here or
a crash there leaves nothing behind. A re-run reuses every artifact of the first (fast).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import httpx
import numpy as np

from service.status import FINISHED_STATUSES, RUN_STATUSES

REPO = Path(__file__).resolve().parent.parent
DEFAULT_SWEEP = "examples/demo-sweep.json"

RANKING_NOTE = (
    "\nA smoke-sized run: its ranking of the methods is not the finding (the finding, at the standard"
    "\npreset over 5 seeds, is in docs/results.md and docs/results-scripted.md)."
)
SMOKE_NOTE = (
    "\nThese tables come from a smoke-sized run (30 episodes of data, 2x64 networks, 500 gradient\n"
    "steps, 10 evaluation episodes, 2 seeds): the spread over episodes alone is +-15 points a cell and no\n"
    "learner has converged, so they show that the service works, not how the methods compare.\n"
    "For numbers that mean something (the standard preset: 10,000 steps, 100 evaluation\n"
    "episodes, 3 or more seeds) and what they say about the paper's claims, see docs/results.md."
)


def find_sweep(path: Path | None) -> Path:
    if path is not None:
        if not path.is_file():
            raise FileNotFoundError(f"--sweep: no file at {path}")
        return path
    for candidate in (Path.cwd() / DEFAULT_SWEEP, REPO / DEFAULT_SWEEP):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"--sweep: {DEFAULT_SWEEP} not found; pass --sweep FILE")


def port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def pick_port(port: int) -> int:
    if port and port_free(port):
        return port
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def describe_database(url: str) -> str:
    """The URL, with a relative SQLite path made absolute and a password hidden."""
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite" and parsed.database and parsed.database != ":memory:":
        return f"{Path(parsed.database).resolve()} (SQLite)"
    return parsed.render_as_string(hide_password=True)


def _headers() -> dict[str, str]:
    token = os.environ.get("HIGOC_API_TOKEN")
    return {"Authorization": f"Bearer {token}"} if token else {}


def _counts_line(elapsed: float, counts: dict[str, int]) -> str:
    parts = "  ".join(f"{s} {counts.get(s, 0):>3}" for s in RUN_STATUSES)
    return f"[{elapsed:6.0f} s] {parts}"


PROGRESS_EVERY_S = 30.0  # how often the demo prints its running stages' progress


def progress_lines(c: httpx.Client, sweep_id: int) -> list[str]:
    """``run ID: <stage progress>`` for the sweep's running runs that report one (service.cli)."""
    from service.cli import progress_text

    resp = c.get("/runs", params={"sweep_id": sweep_id, "status": "running", "limit": 1000})
    if resp.status_code != 200:  # a busy store: the next poll shows it
        return []
    return [f"run {r['id']}: {progress_text(r['progress'])}" for r in resp.json()["items"] if r["progress"] is not None]


def stop_service(proc: subprocess.Popen[bytes], out: TextIO) -> None:
    """SIGINT (what Ctrl-C sends `higoc serve`), then SIGTERM, then SIGKILL of its group."""
    if proc.poll() is not None:
        return
    for sig, wait_s in ((signal.SIGINT, 60.0), (signal.SIGTERM, 20.0)):
        proc.send_signal(sig)
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue
    print("the service did not stop; killing it", file=out)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def run_demo(
    sweep: Path | None = None,
    port: int = 8000,
    num_cpus: int | None = None,
    timeout_s: float = 3600.0,
    out: TextIO = sys.stdout,
) -> int:
    """Run the demo; 0 when every run succeeded, 1 otherwise (tables are printed either way)."""
    from service.settings import Settings

    settings = Settings()
    sweep_path = find_sweep(sweep)
    request = json.loads(sweep_path.read_text(encoding="utf-8"))
    port = pick_port(port)
    var = Path.cwd() / "var"
    var.mkdir(parents=True, exist_ok=True)
    log_path = var / "demo-serve.log"
    cmd = [sys.executable, "-m", "workers.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    if num_cpus is not None:
        cmd += ["--num-cpus", str(num_cpus)]
    base = f"http://127.0.0.1:{port}"
    print(f"starting the service on {base} (log: {log_path})", file=out, flush=True)
    started = time.monotonic()
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    code = 1
    try:
        code = _drive(proc, base, request, sweep_path, timeout_s, started, out)
    except KeyboardInterrupt:
        print("\ninterrupted; stopping the service (runs left queued resume on the next start)", file=out)
        code = 130
    finally:
        stop_service(proc, out)
        print(
            f"stopped the service, its dispatcher and Ray ({time.monotonic() - started:.0f} s in all)",
            file=out,
            flush=True,
        )
    print(
        "\nTo keep the service up and explore: `make serve` (or `.venv/bin/higoc serve`), then open "
        "the dashboard at http://127.0.0.1:8000/ui (API docs at /docs)\n"
        f"  database:  {describe_database(settings.database_url)}\n"
        f"  artifacts: {settings.artifacts.resolve()}\n"
        f"  service log of this demo: {log_path}",
        file=out,
        flush=True,
    )
    return code


def _cell_text(values: list[float]) -> str:
    """mean ± sample std (ddof=1) (n=k), as the service's markdown tables print a rate."""
    arr = np.asarray(values, dtype=np.float64)
    if len(arr) < 2:
        return f"{arr.mean():.2f} (n={len(arr)})"
    return f"{arr.mean():.2f} ± {arr.std(ddof=1):.2f} (n={len(arr)})"


def off_road_table(
    runs: list[dict[str, Any]], rows: tuple[str, ...] = ("quality", "horizon"), col: str = "label"
) -> str:
    """A markdown table of the runs' off_road_rate (the part of collision_rate that left the road),
    mean ± std over seeds per cell, laid out as the demo's other tables; from GET /runs items."""
    cells: dict[tuple[str, ...], dict[str, list[float]]] = {}
    cols: list[str] = []
    for r in runs:
        if r.get("off_road_rate") is None:
            continue
        key = tuple("-" if r.get(f) is None else str(r.get(f)) for f in rows)
        c = "-" if r.get(col) is None else str(r.get(col))
        if c not in cols:
            cols.append(c)
        cells.setdefault(key, {}).setdefault(c, []).append(float(r["off_road_rate"]))
    if not cells:
        return "(no run recorded an off-road rate)"

    seen: dict[str, int] = {}  # the service's table order: a value's first run first, numbers by size, "-" last
    for r in sorted(runs, key=lambda r: int(r.get("id") or 0)):
        for f in rows:
            seen.setdefault("-" if r.get(f) is None else str(r.get(f)), len(seen))

    def order(v: str) -> tuple[int, float]:
        if v == "-":
            return (2, 0.0)
        try:
            return (0, float(v))
        except ValueError:
            return (1, float(seen.get(v, 0)))

    lines = [
        "| " + " | ".join([*rows, *cols]) + " |",
        "|" + "---|" * len(rows) + "---:|" * len(cols),
    ]
    for key in sorted(cells, key=lambda k: tuple(order(v) for v in k)):
        row = cells[key]
        lines.append("| " + " | ".join([*key, *(_cell_text(row[c]) if c in row else "-" for c in cols)]) + " |")
    return "\n".join(lines)


def _drive(
    proc: subprocess.Popen[bytes],
    base: str,
    request: dict[str, Any],
    sweep_path: Path,
    timeout_s: float,
    started: float,
    out: TextIO,
) -> int:
    with httpx.Client(base_url=base + "/api/v1", headers=_headers(), timeout=60.0) as c:
        deadline = started + 180.0
        while True:
            if proc.poll() is not None:
                print(f"the service exited with code {proc.returncode} before it was ready", file=out)
                return 1
            try:
                if c.get("/healthz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                print("the service did not come up within 180 s", file=out)
                return 1
            time.sleep(0.5)
        resp = c.post("/sweeps", json=request)
        if resp.status_code not in (200, 201):
            print(f"the sweep was refused: HTTP {resp.status_code} {resp.text}", file=out)
            return 1
        sweep_id = int(resp.json()["id"])
        n_runs = len(resp.json()["run_ids"])
        print(f"submitted sweep {sweep_id} ({sweep_path.name}): {n_runs} runs", file=out, flush=True)

        last: dict[str, int] | None = None
        t0 = time.monotonic()
        shown_at = t0
        while True:
            if proc.poll() is not None:
                print(f"the service exited with code {proc.returncode} mid-sweep", file=out)
                return 1
            counts = c.get(f"/sweeps/{sweep_id}").json()["counts"]
            now = time.monotonic()
            if counts != last or (counts["running"] and now - shown_at >= PROGRESS_EVERY_S):
                print(_counts_line(now - t0, counts), file=out, flush=True)
                # the stages at work: steps done of total and the time left
                for line in progress_lines(c, sweep_id) if counts["running"] else []:
                    print(f"           {line}", file=out, flush=True)
                last, shown_at = counts, now
            if sum(counts[s] for s in FINISHED_STATUSES) >= n_runs:
                break
            if time.monotonic() - started > timeout_s:
                print(f"gave up after {timeout_s:.0f} s (--timeout)", file=out)
                return 1
            time.sleep(2.0)
        print(f"sweep {sweep_id} finished in {time.monotonic() - t0:.0f} s", file=out)

        for metric, title in (("normalized_score", "Normalized score"), ("collision_rate", "Collision rate")):
            table = c.get(
                f"/sweeps/{sweep_id}/table",
                params={"rows": "quality,horizon", "cols": "label", "metric": metric, "format": "markdown"},
            )
            print(f"\n## {title} (mean ± std over seeds)\n\n{table.text.rstrip()}", file=out, flush=True)
        runs = c.get("/runs", params={"sweep_id": sweep_id, "limit": 1000}).json()["items"]
        print(
            "\n## Off-road rate (mean ± std over seeds; a part of the collision rate above)\n\n" + off_road_table(runs),
            file=out,
            flush=True,
        )
        print(RANKING_NOTE, file=out, flush=True)
        print(SMOKE_NOTE, file=out, flush=True)
        failed = [r for r in runs if r["status"] == "failed"]
        if failed:
            print(f"\n{len(failed)} run(s) failed; see GET /api/v1/runs/<id> for the error", file=out)
            return 1
    return 0
