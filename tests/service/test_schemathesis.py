"""Property-based requests generated from the service's own OpenAPI spec (schemathesis, a
bounded number of examples per operation) against the real uvicorn: no input gives a 5xx."""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, settings

from service.app import create_app
from service.settings import Settings

from .conftest import TOKEN, Server

# The spec needs no database: build it from the app factory at collection time, one test per
# operation; requests go to the session's uvicorn.
schema = schemathesis.openapi.from_dict(
    create_app(Settings(database_url="sqlite:///:memory:", api_token=TOKEN)).openapi()
)


@schema.parametrize()
@settings(max_examples=25, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case: schemathesis.Case, server: Server) -> None:
    response = case.call(base_url=server.url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:500]}\n"
        f"{case.as_curl_command()}"
    )
