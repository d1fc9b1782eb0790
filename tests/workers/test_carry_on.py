"""`studies/carry-on.sh` on a real machine's processes: from two committed bundles into an empty
live store (loaded in the order of their sweeps' ids, whatever their folders' names, so the
service's saves match them), a real `higoc serve` on 127.0.0.1 with its own local Ray saving
both bundles back, in a session whose autogroup is niced; status, a second start that finds it
running, and a stop that gives the service SIGTERM and waits for its last save."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

from service.queue import RunQueue, RunResult
from service.store import make_engine, upgrade
from service.study import read_manifest, save_study
from service.sweep_records import create_sweep
from service.sweeps import expand

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "studies" / "carry-on.sh"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def finished_sweep(engine_url: str, name: str, seeds: list[int]) -> int:
    engine = make_engine(engine_url)
    queue = RunQueue(engine)
    base = {"task": "roundabout", "preset": "smoke", "algo": "bc", "label": "BC"}
    cells = expand(base, {"seed": seeds}, 10)
    sid, ids, _ = create_sweep(engine, name, {"name": name, "base": base, "grid": {"seed": seeds}}, cells, None)
    queue.claim("w", 600, limit=len(ids), sweep_id=sid)
    for rid, s in zip(ids, seeds, strict=True):
        assert queue.complete(rid, "w", RunResult(50.0 + s, 1.0, 0.0, 0.0, 4, [1.0] * 4, {}), [])
    engine.dispose()
    return sid


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    """A checkout's studies/: sweep 1 in a folder named to sort last, sweep 2 first."""
    url = f"sqlite:///{tmp_path / 'source.db'}"
    upgrade(url)
    assert finished_sweep(url, "first", [0, 1]) == 1
    assert finished_sweep(url, "second", [0, 1, 2]) == 2
    engine = make_engine(url)
    save_study(engine, tmp_path / "source-artifacts", tmp_path / "root" / "studies" / "z-first", [1])
    save_study(engine, tmp_path / "source-artifacts", tmp_path / "root" / "studies" / "a-second", [2])
    engine.dispose()
    return tmp_path / "root"


def carry_on(env: dict[str, str], *args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


def test_start_status_and_stop_from_committed_bundles(root: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    env = {
        **{k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"},  # serve starts a Ray of its own
        "HIGOC_STORE": str(store),
        "STUDY_ROOT": str(root),
        "STUDY_CODE": str(REPO),
        "STUDY_PORT": str(free_port()),
        "STUDY_TRAIN_AHEAD": "",
        "STUDY_NICE": "10",
    }
    started = carry_on(env, "start", "--cpus", "1")
    assert started.returncode == 0, started.stdout + started.stderr
    assert "serve: started" in started.stdout, started.stdout
    pid = int((store / "pids" / "serve").read_text())
    log = store / "logs" / "serve.log"
    try:
        deadline = time.monotonic() + 120
        want = [
            f"saved sweeps 1 to {root / 'studies' / 'z-first'}",
            f"saved sweeps 2 to {root / 'studies' / 'a-second'}",
            "higoc.dispatcher: dispatcher ",  # up: its Ray started, the queue polled
        ]
        while time.monotonic() < deadline and not all(w in log.read_text() for w in want):
            assert os.path.exists(f"/proc/{pid}"), log.read_text()[-3000:]
            time.sleep(0.5)
        assert all(w in log.read_text() for w in want), log.read_text()[-3000:]
        # the service's session runs below work done by hand
        assert Path(f"/proc/{pid}/autogroup").read_text().strip().endswith("nice 10")
        status = carry_on(env, "status")
        assert status.returncode == 0, status.stderr
        assert "sweep 1 first: 2 of 2 succeeded" in status.stdout, status.stdout
        assert "sweep 2 second: 3 of 3 succeeded" in status.stdout, status.stdout
        assert "serve: running" in status.stdout
        again = carry_on(env, "start", "--cpus", "1")
        assert again.returncode == 0 and "serve: running already" in again.stdout, again.stdout + again.stderr
        assert int((store / "pids" / "serve").read_text()) == pid
    finally:
        stopped = carry_on(env, "stop")
    assert stopped.returncode == 0, stopped.stdout + stopped.stderr
    assert "serve: SIGTERM" in stopped.stdout and "stopped" in stopped.stdout
    assert not os.path.exists(f"/proc/{pid}")
    assert "stopped API, dispatcher and Ray" in log.read_text(), log.read_text()[-3000:]
    # the bundles as the service last saved them: the same sweeps and results
    assert [s["name"] for s in read_manifest(root / "studies" / "z-first")["sweeps"]] == ["first"]
    assert read_manifest(root / "studies" / "a-second")["rows"]["results"] == 3
    assert "serve: not running" in carry_on(env, "status").stdout


def test_without_a_command_it_prints_its_usage() -> None:
    res = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, timeout=30, check=False)
    assert res.returncode == 2
    assert "studies/carry-on.sh start [--cpus N] [--commit]" in res.stdout
    assert "stop" in res.stdout and "status" in res.stdout
