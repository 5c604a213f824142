"""Scene routes under ``/api/jobs/{id}/scene``: the job's viser scene (opened, or rebuilt from its stored
events) and its controls (step, fit, colors), and the scene through the app's own port: the viser web client
(one self-contained HTML file in the viser wheel) at ``.../scene/view`` and a WebSocket relay at
``.../scene/ws`` to the job's viser server on loopback.

Why the relay: each job's viser server listens on its own port; a user who reaches the app through one
port (an SSH tunnel, ``docker run -p 8000:8000``, a reverse proxy) could not reach those. Relayed, the viser
servers bind 127.0.0.1 only and the app's port is the one thing to expose.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse
from pydantic import BaseModel
from starlette.websockets import WebSocketDisconnect

from app.routes.common import error, existing_job
from app.scene.layers import COLOR_KEYS
from app.scene.manual import fit_pairs
from gegs.errors import InputError, clip_token

log = logging.getLogger(__name__)
router = APIRouter(prefix="/api")
MAX_MESSAGE = 50 * 1024 * 1024  # viser's own limit


def _scene_json(request: Request, scene) -> dict[str, Any]:
    """The scene's state plus ``url`` (the viser client through the app's own port, :func:`scene_view`)
    and ``direct_url`` (the job's viser server itself: loopback only)."""
    st = scene.state()
    base = str(request.base_url).rstrip("/")
    ws = ("wss" if base.startswith("https") else "ws") + base[base.index(":"):]
    st["url"] = f"{base}/api/jobs/{scene.job_id}/scene/view?websocket={ws}/api/jobs/{scene.job_id}/scene/ws"
    st["direct_url"] = f"http://127.0.0.1:{st['port']}/"
    return st


@router.get("/jobs/{job_id}/scene")
async def job_scene(request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    """The job's viser scene (opened, or rebuilt from its stored events): its port and URL, the step shown."""
    scenes = request.app.state.scenes
    scene = await run_in_threadpool(scenes.replay, job.id)
    return _scene_json(request, scene)


class StepIn(BaseModel):
    step: int


@router.post("/jobs/{job_id}/scene/step")
async def job_scene_step(body: StepIn, request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    """Show step ``step`` of the pose history in the job's scene (what its slider does)."""
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    n = len(scene.steps)
    if not 0 <= body.step < n:  # a scene with no steps yet has no step 0 either
        raise HTTPException(422, f"step {body.step} is out of range: the scene has {n} steps"
                                 + (" (none yet: the run has not produced a pose)" if n == 0 else ""))
    await run_in_threadpool(scene.select, body.step)
    return _scene_json(request, scene)


@router.post("/jobs/{job_id}/scene/fit")
async def job_scene_fit(request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    """Move the scene's camera (every open view of it) back to the view that fits the data."""
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    await run_in_threadpool(scene.fit_camera)
    return _scene_json(request, scene)


class ColorsIn(BaseModel):
    mode: str
    threshold_cm: float | None = None


@router.post("/jobs/{job_id}/scene/colors")
async def job_scene_colors(body: ColorsIn, request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    """Color both clouds: ``own``, ``two`` (source orange / target blue) or ``residual`` (the source by
    its distance to the target after the shown step; ``threshold_cm`` in [0.2, 20]); the scene's state
    then carries ``residual`` (inlier fraction, RMSE, histogram)."""
    if body.mode not in COLOR_KEYS:
        raise HTTPException(422, f"mode must be one of {sorted(COLOR_KEYS)}, got {clip_token(repr(body.mode), 40)}")
    if body.threshold_cm is not None and not 0.2 <= body.threshold_cm <= 20:
        raise HTTPException(422, f"threshold_cm must be in [0.2, 20], got {body.threshold_cm:g}")
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    await run_in_threadpool(scene.set_colors, body.mode, body.threshold_cm)
    return _scene_json(request, scene)


# -- manual alignment (app.scene.manual) -------------------------------------------------------------


class ManualIn(BaseModel):
    T: Any = None  # the manual pose, a rigid 4x4 (src -> tgt): what dragging the gizmo sets
    pairs: Any = None  # {"src": [[x, y, z], ...], "tgt": [...]}: picked pairs, their rigid fit is the pose
    picking: Any = None  # true / false: clicks in the scene pick pairs (source point, then target point)
    clear_picks: Any = None  # true: forget the picked pairs


async def _scene_with_clouds(request: Request, job) -> Any:
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    if not scene.steps:
        raise HTTPException(409, f"job {job.id!r}: the scene has no clouds yet (the run has not loaded its pair)")
    return scene


@router.get("/jobs/{job_id}/scene/manual")
async def job_scene_manual(request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    """The manual alignment: ``active``, the pose ``T`` (null when off), its ``error`` against the ground
    truth when known, who set it (``via``: gizmo / api / pairs), the picked pairs and whether clicks pick."""
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    return await run_in_threadpool(scene.manual_state)


@router.post("/jobs/{job_id}/scene/manual")
async def job_scene_manual_set(body: ManualIn, request: Request, job=Depends(existing_job)):
    """Start or move the manual alignment: ``T`` (a rigid 4x4), or ``pairs`` (3-100 picked pairs: their
    rigid fit), or neither (the pose shown now); ``picking`` turns click picking on / off, ``clear_picks``
    forgets the picks. 422 naming the field for bad input, 409 before the scene has its clouds."""
    from app.scene.manual import parse_pose

    for name in ("picking", "clear_picks"):
        v = getattr(body, name)
        if v is not None and not isinstance(v, bool):
            return error(422, f"{name}: expected true or false, got {clip_token(repr(v), 40)}")
    try:
        if body.T is not None and body.pairs is not None:
            raise InputError("T", "give either a pose or picked pairs, not both", expected="T or pairs", got="both")
        T = None if body.T is None else parse_pose(body.T, "T")
        pairs = body.pairs
        if pairs is not None and (not isinstance(pairs, dict) or set(pairs) != {"src", "tgt"}):
            raise InputError("pairs", "not picked pairs", expected='{"src": [[x, y, z], ...], "tgt": [...]}',
                             got=clip_token(repr(sorted(pairs) if isinstance(pairs, dict) else pairs), 60))
        if pairs is not None:
            fit_pairs(pairs["src"], pairs["tgt"])  # validated before the scene is touched
    except InputError as e:
        return error(422, str(e))
    scene = await _scene_with_clouds(request, job)
    if body.clear_picks:
        await run_in_threadpool(scene.clear_picks)
    if pairs is not None:
        await run_in_threadpool(scene.set_pairs, pairs["src"], pairs["tgt"])
    elif T is not None or not (body.picking is not None or body.clear_picks):
        await run_in_threadpool(functools.partial(scene.set_manual, T, via="api"))
    if body.picking is not None:
        await run_in_threadpool(scene.set_picking, body.picking)
    return await run_in_threadpool(scene.manual_state)


@router.delete("/jobs/{job_id}/scene/manual")
async def job_scene_manual_end(request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    """Manual alignment off: the gizmo goes, the selected step shows again."""
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    await run_in_threadpool(scene.end_manual)
    return await run_in_threadpool(scene.manual_state)


# -- the scene through the app's port ---------------------------------------------------------------


# viser's client notices (e.g. "Software WebGL rendering detected", which headless and remote-desktop
# browsers always show, autoClose off) sit at the top-left of the canvas, 20em wide, over the data: moved
# to the bottom-left corner, narrower and quieter, one line (the title; its × dismisses it)
NOTICE_CSS = ("<style id='gegs-notices'>.mantine-Notifications-root{top:auto!important;bottom:.5em!important;"
              "width:15em!important;max-width:40%!important;opacity:.85;font-size:80%}"
              ".mantine-Notifications-root .mantine-Notification-description{display:none}</style>")


@functools.lru_cache(maxsize=1)
def viser_client_html() -> str:
    import viser

    page = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
    html = page.read_text(encoding="utf-8")
    return html.replace("</head>", NOTICE_CSS + "</head>", 1)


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
