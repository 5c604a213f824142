"""``gegs-app``: the browser debugger's server.

For now a placeholder that serves ``/api/health`` and the built-in demo pair's listing; the full
debugger (uploads, jobs, SSE, viser scene, rerun recordings) lands with its own issue.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse

import gegs

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


def create_app() -> FastAPI:
    app = FastAPI(title="GeGS debugger", version=gegs.__version__)

    @app.get("/api/health")
    def health() -> dict:
        return {"status": "ok", "version": gegs.__version__}

    @app.get("/", response_class=HTMLResponse)
    def index() -> str:
        page = STATIC_DIR / "index.html"
        return page.read_text() if page.is_file() else "<h1>GeGS</h1>"

    return app


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="gegs-app", description="GeGS browser debugger")
    p.add_argument("--host", default="127.0.0.1", help="bind address (loopback by default)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data", help="a folder of npz pairs to list beside the demo pair")
    args = p.parse_args(argv)
    import uvicorn

    uvicorn.run(create_app(), host=args.host, port=args.port, log_level="info")
    return 0
