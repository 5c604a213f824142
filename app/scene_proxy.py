"""The viser scenes through the app's own port: the viser web client (one self-contained HTML file in
the viser wheel) at ``/api/jobs/{id}/scene/view`` and a WebSocket relay at ``/api/jobs/{id}/scene/ws``
to the job's viser server on loopback.

Why: each job's viser server listens on its own port; a user who reaches the app through one port (an
SSH tunnel, ``docker run -p 8000:8000``, a reverse proxy) could not reach those. Relayed, the viser
servers bind 127.0.0.1 only and the app's port is the one thing to expose.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse
from starlette.websockets import WebSocketDisconnect

log = logging.getLogger(__name__)
router = APIRouter(prefix="/api")
MAX_MESSAGE = 50 * 1024 * 1024  # viser's own limit


@functools.lru_cache(maxsize=1)
def viser_client_html() -> str:
    import viser

    page = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
    return page.read_text(encoding="utf-8")


@router.get("/jobs/{job_id}/scene/view", response_class=HTMLResponse)
async def scene_view(job_id: str, request: Request) -> HTMLResponse:
    """The viser client for a job's scene; open it with ``?websocket=ws://<app>/api/jobs/<id>/scene/ws``
    (the page does), or let ``/api/jobs/<id>/scene`` give the full URL."""
    try:
        request.app.state.manager.get(job_id)
    except KeyError:
        raise HTTPException(404, f"unknown job {job_id!r}") from None
    return HTMLResponse(await run_in_threadpool(viser_client_html))


@router.websocket("/jobs/{job_id}/scene/ws")
async def scene_ws(websocket: WebSocket, job_id: str) -> None:
    import websockets
    import websockets.asyncio.client

    app = websocket.app
    try:
        app.state.manager.get(job_id)
        scene = await run_in_threadpool(app.state.scenes.replay, job_id)
    except KeyError:
        await websocket.close(code=4404, reason=f"unknown job {job_id}")
        return
    offered = websocket.scope.get("subprotocols") or []
    proto = next((p for p in offered if p.startswith("viser-v")), None)
    await websocket.accept(subprotocol=proto)
    url = f"ws://127.0.0.1:{scene.port}"
    try:
        async with websockets.asyncio.client.connect(url, subprotocols=[proto] if proto else None,
                                                     max_size=MAX_MESSAGE, compression=None,
                                                     open_timeout=10) as up:
            async def to_scene() -> None:
                while True:
                    msg = await websocket.receive()
                    if msg["type"] == "websocket.disconnect":
                        return
                    data = msg.get("bytes")
                    await up.send(data if data is not None else msg.get("text", ""))

            async def to_browser() -> None:
                async for m in up:
                    if isinstance(m, bytes):
                        await websocket.send_bytes(m)
                    else:
                        await websocket.send_text(m)

            tasks = [asyncio.create_task(to_scene()), asyncio.create_task(to_browser())]
            done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in pending:
                t.cancel()
            for t in done:
                if t.exception() is not None and not isinstance(
                        t.exception(), (WebSocketDisconnect, websockets.exceptions.ConnectionClosed)):
                    log.info("scene relay of job %s ended: %s", job_id, t.exception())
    except (OSError, websockets.exceptions.WebSocketException) as e:
        log.info("scene relay of job %s: %s", job_id, e)
    try:
        await websocket.close()
    except (RuntimeError, WebSocketDisconnect):  # the browser already went
        pass
