"""The workers' commands as a user runs them: `higoc demo` (which runs `higoc serve`) end to
end on a fresh directory, twice; docker-compose.yml validated by docker-compose and its
commands checked against the real `higoc` commands."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from sqlalchemy import create_engine, text
from workers_support import REPO

TINY_SWEEP = {
    "name": "tiny-demo",
    "base": {"task": "roundabout", "preset": "smoke"},
    "grid": [{"algo": "higoc", "horizon": [1, 3], "seed": 0}, {"algo": "cql", "seed": 0}, {"algo": "bc", "seed": 0}],
}


def run_demo(cwd: Path, sweep: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HIGOC_", "RAY_ADDRESS"))}
    return subprocess.run(
        [sys.executable, "-m", "workers.cli", "demo", "--sweep", str(sweep), "--port", "0", "--num-cpus", "2"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=400,
    )


def test_demo_on_a_fresh_directory_then_again_reusing_everything(short_tmp: Path) -> None:
    cwd = short_tmp / "demo"
    cwd.mkdir()
    sweep = cwd / "tiny.json"
    sweep.write_text(json.dumps(TINY_SWEEP))

    first = run_demo(cwd, sweep)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    out = first.stdout
    assert "submitted sweep 1 (tiny.json): 4 runs" in out
    assert "succeeded   4" in out and "## Normalized score" in out and "## Collision rate" in out
    assert "| higoc" in out or "higoc |" in out  # the label column
    assert "stopped the service" in out and "higoc serve" in out
    assert "smoke-sized run" in out and "docs/results.md" in out  # the demo does not pass for a study
    assert "## Off-road rate" in out  # leaving the road, apart from the collisions it counts in
    assert "ranking of the methods is not the finding" in out
    assert out.index("## Off-road rate") < out.index("ranking of the methods is not the finding")
    assert str((cwd / "var" / "artifacts").resolve()) in out
    assert f"database:  {(cwd / 'var' / 'higoc.db').resolve()} (SQLite)" in out
    db = cwd / "var" / "higoc.db"
    assert db.is_file()
    engine = create_engine(f"sqlite:///{db}")
    with engine.connect() as conn:
        artifacts_before = conn.execute(text("select count(*) from artifacts")).scalar()
    assert artifacts_before == 1 + 1 + 3 + 4  # dataset, goal model (higoc), 3 policies, 4 evaluations

    second = run_demo(cwd, sweep)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "submitted sweep 2 (tiny.json): 4 runs" in second.stdout
    with engine.connect() as conn:
        assert conn.execute(text("select count(*) from artifacts")).scalar() == artifacts_before
        extras = [
            json.loads(e) if isinstance(e, str) else e
            for (e,) in conn.execute(
                text("select r.extra from results r join runs u on u.id = r.run_id where u.sweep_id = 2")
            )
        ]
    assert len(extras) == 4 and all("evaluation" in e["reused"] for e in extras)
    engine.dispose()
    # nothing of the service is left running: its Ray lived under cwd/var/ray
    leftover = subprocess.run(["pgrep", "-f", str(cwd / "var" / "ray")], capture_output=True, text=True)
    assert leftover.stdout.strip() == ""


def registered_commands() -> set[str]:
    import typer.main

    from workers.cli import app

    group = typer.main.get_command(app)
    return set(group.commands)  # type: ignore[attr-defined]


def test_cli_registers_the_workers_commands() -> None:
    assert {"dispatcher", "serve", "demo"} <= registered_commands()


@pytest.mark.skipif(
    shutil.which("docker-compose") is None and not os.environ.get("CI"),
    reason="docker-compose not installed (apt-get install docker-compose; .ci/run does)",
)
def test_docker_compose_file_is_valid_and_runs_real_commands() -> None:
    def config(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["docker-compose", "-f", str(REPO / "docker-compose.yml"), *args, "config"],
            cwd=REPO,
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            timeout=60,
        )

    tokens = {"HIGOC_API_TOKEN": "test-token", "RAY_AUTH_TOKEN": "ray-token"}
    # the API listens beyond loopback: without a token the file does not even resolve
    refused = config(RAY_AUTH_TOKEN="ray-token")
    assert refused.returncode != 0 and "HIGOC_API_TOKEN" in refused.stderr
    assert config("--profile", "postgres", **tokens).returncode == 0
    done = config(**tokens)
    assert done.returncode == 0, done.stderr
    compose = yaml.safe_load(done.stdout)
    services = compose["services"]
    assert {"api", "dispatcher", "ray-head", "ray-worker", "postgres"} <= set(services)
    higoc_commands = registered_commands()
    for name, svc in services.items():
        cmd = svc.get("command")
        if cmd is None:
            assert name == "postgres", f"{name} has no command"
            continue
        argv = cmd if isinstance(cmd, list) else cmd.split()
        if argv[0] == "higoc":
            assert argv[1] in higoc_commands, f"{name}: higoc {argv[1]} is no higoc command"
        else:
            assert argv[:2] == ["ray", "start"], f"{name}: {argv[:2]}"
    assert "--head" in services["ray-head"]["command"]
    assert "--address=ray-head:6379" in services["ray-worker"]["command"]
    assert services["dispatcher"]["environment"]["RAY_ADDRESS"].startswith(("ray://", "ray-head:"))
    # one shared volume holds the database and the artifacts
    for name in ("api", "dispatcher", "ray-head", "ray-worker"):
        assert any(str(v).startswith("higoc-var:") for v in services[name]["volumes"]), name
    assert services["postgres"]["profiles"] == ["postgres"]
    # the API is given the store, never the Ray token; the Ray side is
    assert "RAY_AUTH_TOKEN" not in services["api"]["environment"]
    assert services["api"]["environment"]["HIGOC_ARTIFACTS"] == "/var/higoc/artifacts"
    assert services["dispatcher"]["environment"]["RAY_AUTH_TOKEN"] == "ray-token"
    # and no service runs as root
    dockerfile = (REPO / "Dockerfile").read_text()
    user_lines = [ln.split()[1] for ln in dockerfile.splitlines() if ln.startswith("USER ")]
    assert user_lines and user_lines[-1] not in ("root", "0")


def test_serve_refuses_a_public_address_without_a_token(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HIGOC_")}
    env["COLUMNS"] = "300"  # one line per message in typer's error box
    done = subprocess.run(
        [sys.executable, "-m", "workers.cli", "serve", "--host", "0.0.0.0", "--port", "8123"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode != 0
    assert "--host" in done.stderr and "HIGOC_API_TOKEN" in done.stderr
    assert not (tmp_path / "var" / "ray").exists()  # refused before starting anything
