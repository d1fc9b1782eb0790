"""Connecting to Ray: a local, loopback-only Ray under ./var/ray, or an existing cluster.

Every process of the workers layer that talks to Ray goes through `connect()`, so the
environment Ray needs (loopback binding, a short temp dir) is set in one place.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

# Variables every Ray process of this project needs: loopback-only ports, headless envs.
RAY_ENV: dict[str, str] = {
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "SDL_VIDEODRIVER": "dummy",
    "MUJOCO_GL": "egl",
}

# Unix socket paths under the temp dir must stay under 107 characters; Ray appends ~60.
MAX_TEMP_DIR_CHARS = 45
OBJECT_STORE_BYTES = 300 * 1024 * 1024


@dataclass(frozen=True)
class RayConnection:
    """What `connect()` did: joined a cluster at `address`, or started a local Ray."""

    address: str | None  # None: a local Ray this process started (and stops at shutdown)
    gcs_address: str
    num_cpus: int


def apply_ray_env() -> None:
    """Set the loopback/headless variables unless the user set them; before `import ray`."""
    for name, value in RAY_ENV.items():
        os.environ.setdefault(name, value)


def default_temp_dir() -> Path:
    """./var/ray, absolute: short enough for Ray's unix sockets, inside the project."""
    return (Path.cwd() / "var" / "ray").resolve()


def connect(
    num_cpus: int | None = None,
    address: str | None = None,
    temp_dir: str | Path | None = None,
) -> RayConnection:
    """Join `address` (or RAY_ADDRESS) if given, else start a local Ray with `num_cpus`.

    `num_cpus` defaults to HIGOC_NUM_CPUS, then the machine's core count.
    """
    apply_ray_env()
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _auth_like_ray_start()  # before `import ray`, which reads RAY_AUTH_MODE once
    import ray

    if ray.is_initialized():
        return RayConnection(address, _gcs_address(address), _cluster_cpus())
    if address:
        _join(ray, address)
        return RayConnection(address, _gcs_address(address), _cluster_cpus())

    if num_cpus is None:
        env_cpus = os.environ.get("HIGOC_NUM_CPUS")
        num_cpus = int(env_cpus) if env_cpus else (os.cpu_count() or 1)
    if num_cpus < 1:
        raise ValueError(f"num_cpus: must be >= 1, got {num_cpus}")
    tmp = Path(temp_dir).resolve() if temp_dir else default_temp_dir()
    if len(str(tmp)) > MAX_TEMP_DIR_CHARS:
        raise ValueError(
            f"temp_dir: {tmp} is {len(str(tmp))} characters; Ray's unix sockets need it under {MAX_TEMP_DIR_CHARS}"
        )
    tmp.mkdir(parents=True, exist_ok=True)
    ray.init(
        num_cpus=num_cpus,
        include_dashboard=False,
        _temp_dir=str(tmp),
        object_store_memory=OBJECT_STORE_BYTES,
        log_to_driver=False,
    )
    return RayConnection(None, _gcs_address(None), num_cpus)


JOIN_ATTEMPTS = 4
JOIN_RETRY_S = 3.0


def _join(ray: Any, address: str) -> None:
    """ray.init(address) with a few retries: a head that is still starting, or a Ray Client
    server whose per-driver server failed to start, refuses one attempt and takes the next."""
    for attempt in range(1, JOIN_ATTEMPTS + 1):
        try:
            ray.init(address=address, log_to_driver=False)
            return
        except ConnectionError as exc:  # ConnectionAbortedError from Ray Client included
            ray.shutdown()
            if attempt == JOIN_ATTEMPTS:
                raise
            log.warning(
                "joining Ray at %s failed (attempt %d/%d): %s; retrying in %.0f s",
                address,
                attempt,
                JOIN_ATTEMPTS,
                str(exc).strip().splitlines()[0],
                JOIN_RETRY_S,
            )
            time.sleep(JOIN_RETRY_S)


def _auth_like_ray_start() -> None:
    """Use the token that `ray start` uses, when there is one and no mode was chosen.

    `ray start --head` turns token auth on by default (with ~/.ray/auth_token), but a driver
    joining it with RAY_AUTH_MODE unset connects without a token and is refused. An explicit
    RAY_AUTH_MODE (token or disabled) is left alone.
    """
    if "RAY_AUTH_MODE" in os.environ:
        return
    token_file = Path(os.environ.get("RAY_AUTH_TOKEN_PATH") or Path.home() / ".ray" / "auth_token")
    if os.environ.get("RAY_AUTH_TOKEN") or token_file.is_file():
        os.environ["RAY_AUTH_MODE"] = "token"


def _gcs_address(address: str | None) -> str:
    import ray

    try:
        return str(ray.get_runtime_context().gcs_address)
    except Exception:  # Ray Client (ray://) does not expose it
        return address or ""


def _cluster_cpus() -> int:
    import ray

    resources: dict[str, Any] = ray.cluster_resources()
    return int(resources.get("CPU", 0))


def shutdown() -> None:
    import ray

    if ray.is_initialized():
        ray.shutdown()
