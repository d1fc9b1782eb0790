"""A run's status: the states of the queue's state machine (service/queue.py).

queued -> running (claimed) -> succeeded | failed | cancelled; a failed attempt with attempts
left goes back to queued, and so does a run released by a stopping dispatcher or requeued by
a sweep's retry. A StrEnum, so each member *is* its value: ``RunStatus.QUEUED == "queued"``,
and JSON, CSV, the database column, f-strings and log lines read exactly as plain strings did.
"""

from __future__ import annotations

from enum import StrEnum


class RunStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def finished(self) -> bool:
        """Succeeded, failed or cancelled: nothing changes the run again but a sweep's retry
        (failed, cancelled) back to queued."""
        return self in FINISHED_STATUSES


RUN_STATUSES: tuple[RunStatus, ...] = tuple(RunStatus)
FINISHED_STATUSES: frozenset[RunStatus] = frozenset({RunStatus.SUCCEEDED, RunStatus.FAILED, RunStatus.CANCELLED})
