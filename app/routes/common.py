"""What the route modules share: the app's stores from the request, the job of a path (or 404), the
JSON error body, and the event types that end a job's stream."""

from __future__ import annotations

from fastapi import HTTPException, Request
from fastapi.responses import JSONResponse

END_EVENTS = ("Finished", "Failed")


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def manager(request: Request):
    return request.app.state.manager


def pair_store(request: Request):
    return request.app.state.pairs


def host_of(request: Request) -> str:
    return request.url.hostname or "127.0.0.1"


async def existing_job(job_id: str, request: Request):
    """The job of the path, or 404. Async: an in-memory lookup needs no worker thread (50 event streams
    opening at once took 100 thread hops through sync dependencies)."""
    try:
        return manager(request).get(job_id)
    except KeyError:
        raise HTTPException(404, f"unknown job {job_id!r}") from None
