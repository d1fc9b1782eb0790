"""/api/v1/queue and /api/v1/healthz: the service's own state (run counts, the oldest queued
run, the leases held; the database and its schema revision). /healthz answers at the root too,
outside the schema, for probes."""

from __future__ import annotations

from fastapi import Request

from service import records
from service.deps import EngineDep, Router
from service.schemas import Health, QueueOut

router = Router(tags=["service"])
root = Router(include_in_schema=False)


@router.get("/queue", response_model=QueueOut)
def queue_stats(engine: EngineDep) -> QueueOut:
    """Run counts by status and the age of the oldest queued run."""
    return QueueOut.model_validate(records.queue_stats(engine))


@router.get("/healthz", response_model=Health)
def healthz(request: Request, engine: EngineDep) -> Health:
    return Health(status="ok", database=engine.dialect.name, revision=request.app.state.revision)


root.add_api_route("/healthz", healthz, methods=["GET"])
