"""Service settings, read from HIGOC_* environment variables (pydantic-settings).

The app factory and the CLI take a Settings object; nothing reads the environment at import.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

DEFAULT_DATABASE_URL = "sqlite:///./var/higoc.db"
# a DNS name or an IPv4 address, optionally "*." first; or an IPv6 address in brackets
_HOST_NAME = re.compile(r"^(\*\.)?[a-z0-9_]([a-z0-9_.-]*[a-z0-9_])?$|^\[[0-9a-f:.]+\]$")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HIGOC_", frozen=True, extra="ignore")

    database_url: str = Field(DEFAULT_DATABASE_URL, description="SQLAlchemy URL; SQLite or PostgreSQL")
    api_token: SecretStr | None = Field(
        None, description="bearer token for mutating endpoints; required to listen beyond loopback"
    )
    max_runs: int = Field(5000, ge=1, description="most cells one sweep may expand to")
    max_body_bytes: int = Field(1 << 20, ge=1024, description="largest request body accepted")
    artifacts: Path = Field(
        Path("./var/artifacts"),
        description="artifact root: the dispatcher's stage files; the API serves a run's pictures from its "
        "media/ folder (higoc render, higoc plot value-map | subgoals) and reads nothing else there",
    )
    allowed_hosts: Annotated[tuple[str, ...], NoDecode] = Field(
        (),
        description="Host header names the service answers besides its loopback names and the address a "
        "request arrived on (comma-separated; *.example.org for subdomains, * for any: behind a proxy "
        "that checks Host itself); any other Host is a 400 (DNS rebinding)",
    )
    max_bootstrap_work: int = Field(
        20_000_000,
        ge=1000,
        le=10**10,
        description="most values one /compare or /iqm request resamples: reps x the runs it resamples "
        "(a 422 names it past that; 20M: 2,000 reps, the dashboard's, over 10,000 runs; about 2 s)",
    )
    max_heavy_reads: int = Field(
        2, ge=1, le=64, description="/compare and /iqm requests computed at once; the others get 503 with Retry-After"
    )
    request_timeout_s: float = Field(
        10.0,
        gt=0,
        le=600,
        description="seconds a client has to send a request's headers and body, from the moment the server "
        "waits for it (the connection opened, or the answer before it sent); then 408 and the connection "
        "closed (service/server.py: `higoc api`, `higoc serve`)",
    )
    max_connections: int = Field(
        100,
        ge=1,
        le=100_000,
        description="connections served at once; a request on one more is answered 503 until others close",
    )
    busy_timeout_s: float = Field(
        5.0,
        gt=0,
        le=300,
        description="seconds a request waits for SQLite's write lock held by another process; "
        "then 503 with Retry-After (the workers wait 30 s)",
    )

    @field_validator("api_token")
    @classmethod
    def _token_not_blank(cls, token: SecretStr | None) -> SecretStr | None:
        # An empty HIGOC_API_TOKEN= would otherwise look like "auth on" while accepting "Bearer ".
        if token is not None and not token.get_secret_value().strip():
            return None
        return token

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _host_names(cls, value: Any) -> Any:
        names = value.split(",") if isinstance(value, str) else value
        if not isinstance(names, list | tuple):
            return value
        out = []
        for name in (str(n).strip().lower().rstrip(".") for n in names):
            if not name:
                continue
            if name != "*" and not _HOST_NAME.match(name):
                raise ValueError(f"allowed_hosts: {name!r} is not a host name (no scheme, port or path; *.domain)")
            out.append(name)
        return tuple(out)

    @field_validator("database_url")
    @classmethod
    def _known_backend(cls, url: str) -> str:
        if not (url.startswith("sqlite") or url.startswith("postgresql")):
            raise ValueError("database_url must be a sqlite:// or postgresql:// SQLAlchemy URL")
        return url

    @property
    def token(self) -> str | None:
        return self.api_token.get_secret_value() if self.api_token is not None else None

    @property
    def database_shown(self) -> str:
        """The database URL as logs and messages show it: the password hidden."""
        return redact_url(self.database_url)


def redact_url(url: str) -> str:
    """``url`` with any password replaced by ``***`` (SQLAlchemy's own rendering)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "<unparsable database URL>"
