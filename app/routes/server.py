"""The server's own routes under ``/api``: health, and where the live rerun web viewer is."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

import gegs
from app.routes.common import host_of

router = APIRouter(prefix="/api")


@router.get("/health")
async def health(request: Request) -> dict:  # async: answered on the event loop, never behind worker threads
    """``startup``: the default pipeline's build at server start (``pipeline``: building / ready /
    failed: why; ``seconds`` it took)."""
    return {"status": "ok", "version": gegs.__version__,
            "startup": getattr(request.app.state, "startup", {"pipeline": "building", "seconds": None})}


@router.get("/viewer")
def viewer_info(request: Request) -> dict[str, Any]:
    """The live rerun web viewer (``rerun`` null with the reason when it is off)."""
    v = request.app.state.viewer
    if v is None or not v.running:
        return {"rerun": None, "reason": getattr(request.app.state, "viewer_error", None) or "not running"}
    h = host_of(request)
    return {"rerun": {"web_url": v.web_url(h), "web_port": v.web_port, "grpc_port": v.grpc_port,
                      "file_viewer_prefix": f"http://{h}:{v.web_port}/?url=",
                      # the viewer fetches the recording itself, without the page's cookie
                      "recording_query": f"?token={request.app.state.token}" if request.app.state.token else ""}}
