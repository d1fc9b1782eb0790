"""Dispatchers as real processes: kill -9 mid-sweep and a successor takes over; a dispatcher
against an existing Ray cluster started with `ray start`; SIGTERM exits cleanly; local Ray
listens on loopback only."""

from __future__ import annotations

import ipaddress
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import psutil
import pytest
from worker_fakes import worker_pid
from workers_support import FAKE_ARGS, Store, free_port, smoke, start_dispatcher, stop, wait_for

FAKE = FAKE_ARGS


def statuses(store: Store, ids: list[int]) -> list[str]:
    return [r.status for r in store.runs(ids).values()]


def test_local_ray_listens_on_loopback_only(ray_session: Any, short_tmp: Path) -> None:
    import ray

    pid = ray.get(ray.remote(num_cpus=1)(worker_pid).remote())  # at least one worker is up
    daemons = [
        p for p in psutil.process_iter(["cmdline"]) if any(str(short_tmp) in part for part in (p.info["cmdline"] or []))
    ]
    assert daemons, "no process of the session's Ray found"
    # workers rename themselves (ray::IDLE): find them as the daemons' children
    ray_pids = {p.pid for d in daemons for p in [d, *d.children(recursive=True)]}
    assert pid in ray_pids
    listening = [c for c in psutil.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN and c.pid in ray_pids]
    assert listening, "the session's Ray listens on nothing?"
    exposed = [(c.laddr.ip, c.laddr.port, c.pid) for c in listening if not loopback(c.laddr.ip)]
    assert exposed == []


def loopback(ip: str) -> bool:
    addr = ipaddress.ip_address(ip)
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped  # ::ffff:127.0.0.1
    return addr.is_loopback


def test_kill_9_mid_sweep_then_a_new_dispatcher_finishes_every_run_once(ray_session: Any, store: Store) -> None:
    ids = store.add_sweep([smoke(horizon=h, seed=s) for h in (1, 3, 5) for s in (0, 1)])
    address = ray_session.gcs_address
    first = start_dispatcher(
        store, "d1.log", [*FAKE, "--lease", "4", "--max-runs", "2"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="0.6"
    )
    try:
        wait_for(
            lambda: "succeeded" in statuses(store, ids) and "running" in statuses(store, ids),
            90,
            "the first dispatcher to be mid-sweep",
        )
    finally:
        os.kill(first.pid, signal.SIGKILL)
        first.wait(timeout=30)
    held = [r.id for r in store.runs(ids).values() if r.status == "running"]
    assert held, "nothing was running when the dispatcher died"

    second = start_dispatcher(store, "d2.log", [*FAKE, "--lease", "4"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="0.1")
    try:
        wait_for(lambda: set(statuses(store, ids)) == {"succeeded"}, 120, "every run to succeed")
    finally:
        assert stop(second) == 0, (store.root / "d2.log").read_text()[-3000:]
    results = store.results(ids)
    assert {i: len(r) for i, r in results.items()} == {i: 1 for i in ids}
    runs = store.runs(ids)
    # the successor on this host gave the dead dispatcher's runs back at its start, their
    # attempt not counted (a dispatcher killed with its machine costs its runs nothing), rather
    # than waiting for their leases to expire and counting a lost worker
    assert all(runs[i].attempts == 1 for i in held), {i: runs[i].attempts for i in held}
    log = (store.root / "d2.log").read_text()
    assert f"run(s) {','.join(map(str, sorted(held)))} given back: their dispatcher on this host is gone" in log
    assert "stopping" in log


@pytest.fixture
def ray_cluster(short_tmp: Path) -> Any:
    """A separate Ray head on 127.0.0.1 started with `ray start`, stopped afterwards by
    signalling only the processes it started (`ray stop` would stop every Ray here).

    One node only: with RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 (what keeps Ray on loopback)
    `ray start --address` refuses to add a second node ("Multi-node Ray clusters are not
    supported"), and with it unset the ports bind to every interface.
    """
    ray_bin = str(Path(sys.executable).with_name("ray"))
    port, client_port = free_port(), free_port()
    temp = short_tmp / f"rc{port}"
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    common = ["--block", "--num-cpus", "1", "--object-store-memory", str(150 * 1024 * 1024), "--disable-usage-stats"]
    head = subprocess.Popen(
        [
            ray_bin,
            "start",
            "--head",
            "--node-ip-address",
            "127.0.0.1",
            "--port",
            str(port),
            "--ray-client-server-port",
            str(client_port),
            "--include-dashboard",
            "false",
            "--temp-dir",
            str(temp),
            *common,
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    procs = [head]
    try:
        address = f"127.0.0.1:{port}"
        status_env = {**env, "RAY_AUTH_MODE": "token"}  # the head turned token auth on
        wait_for(
            lambda: (
                subprocess.run(
                    [ray_bin, "status", "--address", address], env=status_env, capture_output=True
                ).returncode
                == 0
            ),
            60,
            "the Ray head",
        )
        yield address, f"ray://127.0.0.1:{client_port}", head.pid
    finally:
        for p in reversed(procs):
            stop(p, signal.SIGTERM, timeout=30)
            try:
                os.killpg(p.pid, signal.SIGKILL)  # anything of that group still left
            except ProcessLookupError:
                pass


def test_dispatcher_against_an_existing_ray_cluster(ray_cluster: tuple[str, str, int], store: Store) -> None:
    """As a driver on the cluster's node (HOST:PORT), then through Ray Client (ray://), the
    way docker-compose's dispatcher connects."""
    gcs_address, client_address, head_pid = ray_cluster
    for n, address in enumerate((gcs_address, client_address)):
        ids = store.add_sweep([smoke(horizon=h, seed=10 * n + s) for h in (1, 3) for s in (0, 1)], name=f"c{n}")
        d = start_dispatcher(store, f"dc{n}.log", [*FAKE, "--lease", "10"], RAY_ADDRESS=address, HIGOC_FAKE_DELAY="0.3")
        try:
            wait_for(lambda ids=ids: set(statuses(store, ids)) == {"succeeded"}, 120, f"the sweep via {address}")
        finally:
            assert stop(d) == 0
        log = (store.root / f"dc{n}.log").read_text()
        assert f"Ray: {address}, 1 CPU(s)" in log  # joined the cluster, started no Ray of its own
        assert all(len(r) == 1 for r in store.results(ids).values())
    # the stages ran in the cluster's workers (descendants of `ray start`), not the session's
    # Ray (workers exit with their job; their parent, the cluster's raylet, is still there)
    parents = {int(line.split()[3]) for line in (store.markers / "builds.log").read_text().splitlines()}
    for pid in parents:
        assert head_pid in {pid} | {p.pid for p in psutil.Process(pid).parents()}
