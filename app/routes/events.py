"""A job's events as Server-Sent Events (``GET /api/jobs/{id}/events``): each stream a coroutine that
sleeps between looks at the job's event count, its frames built once and shared by every stream of the job,
at most ``MAX_STREAMS`` open at once."""

from __future__ import annotations

import asyncio
import json
import threading
from collections import OrderedDict
from typing import Any

from fastapi import APIRouter, Depends, Header, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.sse import EventSourceResponse, ServerSentEvent

from app.routes.common import END_EVENTS, existing_job, manager
from gegs.errors import clip_token

router = APIRouter(prefix="/api")


def _sse(rec: dict[str, Any]) -> ServerSentEvent:
    return ServerSentEvent(raw_data=json.dumps(rec.get("data"), allow_nan=False), event=str(rec.get("type", "")),
                           id=str(rec["seq"]))


MAX_STREAMS = 64  # event streams open at once (each is a coroutine, no thread; this bounds memory)
_POLL_S = 0.25  # how often a waiting stream looks at its job's event count (a dict lookup)


def _shapes_only(v: Any) -> Any:
    """A record with every packed array (``{"dtype", "shape", "base64"}``) reduced to its dtype and shape:
    what the page reads from the stream; the clouds themselves reach it through the viser scene."""
    if isinstance(v, dict):
        if "base64" in v and "dtype" in v and "shape" in v:
            return {"dtype": v["dtype"], "shape": v["shape"], "omitted": True}
        return {k: _shapes_only(x) for k, x in v.items()}
    if isinstance(v, list) and len(v) > 64:  # an array below the packing size, as nested lists
        out: dict[str, Any] = {"shape": _list_shape(v), "omitted": True}
        if all(isinstance(x, bool) for x in v):
            out["sum"] = sum(v)  # e.g. an inlier mask: the page shows the count
        return out
    return v


def _list_shape(v: list) -> list[int]:
    shape = []
    while isinstance(v, list):
        shape.append(len(v))
        v = v[0] if v else None
    return shape


_FRAMES: OrderedDict[tuple[str, int, str], tuple[ServerSentEvent, str]] = OrderedDict()
_FRAMES_LOCK = threading.Lock()
_FRAMES_MAX = 4096


def _frames(mgr, job_id: str, after: int, arrays: str) -> list[tuple[int, ServerSentEvent, str]]:
    """The SSE frames after ``after``: each built once (parse, ``arrays=shapes``, JSON) and shared by
    every stream of the job (50 watchers of one job cost one parse per event, not 50)."""
    out = []
    for seq, line in mgr.raw_events(job_id, after):
        key = (job_id, seq, arrays)
        with _FRAMES_LOCK:
            hit = _FRAMES.get(key)
            if hit is not None:
                _FRAMES.move_to_end(key)
        if hit is None:
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a torn line (see JobStore.events)
            hit = (_sse(_shapes_only(rec) if arrays == "shapes" else rec), str(rec.get("type", "")))
            with _FRAMES_LOCK:
                _FRAMES[key] = hit
                while len(_FRAMES) > _FRAMES_MAX:
                    _FRAMES.popitem(last=False)
        out.append((seq, *hit))
    return out


async def _stream_checks(request: Request, arrays: str = "full") -> str:
    """The stream's checks, run before its response starts (an error raised inside a streaming
    generator can only cut the stream, not answer 4xx/503)."""
    if arrays not in ("full", "shapes"):
        raise HTTPException(422, f"arrays must be 'full' or 'shapes', got {clip_token(repr(arrays), 40)}")
    if request.app.state.open_streams >= MAX_STREAMS:
        raise HTTPException(503, f"too many event streams open ({MAX_STREAMS}); close some and retry")
    return arrays


@router.get("/jobs/{job_id}/events", response_class=EventSourceResponse)
async def job_events(request: Request, job=Depends(existing_job), arrays: str = Depends(_stream_checks),
                     last_event_id: str | None = Header(None, alias="Last-Event-ID")):
    """The job's events as Server-Sent Events, from the start or after ``Last-Event-ID``, until its
    Finished/Failed event. ``arrays=shapes`` drops the packed arrays (the page's choice: the history of a
    big pair is megabytes of clouds). Each stream is a coroutine that sleeps between looks at the job's
    in-memory event count: no worker thread is held while it waits, so many watchers cannot starve the
    routes (and the jobs) that need threads; new events are read from disk in a short thread call."""
    mgr = manager(request)
    state = request.app.state
    after = -1
    if last_event_id is not None:
        try:
            after = int(last_event_id.strip()[:20])
        except ValueError:
            after = -1
    state.open_streams += 1
    idle = 0
    try:
        while True:
            current = mgr.get(job.id)
            final = current.is_final
            if current.progress - 1 > after or final:
                recs = await run_in_threadpool(_frames, mgr, job.id, after, arrays)
                for seq, frame, kind in recs:
                    yield frame
                    after = seq
                    if kind in END_EVENTS:
                        return
                if final and not recs:
                    return
                idle = 0
                continue
            idle += 1
            if idle % 20 == 0 and await request.is_disconnected():  # a gone client: every ~5 s
                return
            await asyncio.sleep(_POLL_S)
    finally:
        state.open_streams -= 1

