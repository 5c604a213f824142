"""``gegs-app``: the browser debugger's server (JSON API under ``/api``, the page at ``/``)."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import threading
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException

import gegs
from app.jobs import DEFAULT_MAX_SECONDS, Job, JobManager, JobStore, StorageError, one_line
from app.jobs.observers import ClosingObserver, recording_check
from app.pairs import PairStore
from app.rerun_viewer import RerunViewer
from app.routes import ROUTERS
from app.routes.bench import BenchRuns
from app.routes.jobs import with_app_defaults
from app.scene import SceneManager
from app.security import RequestGuard, is_loopback
from gegs.errors import GegsError

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
DEFAULT_MAX_UPLOAD_MB = 256
log = logging.getLogger(__name__)


def default_home() -> Path:
    env = os.environ.get("GEGS_HOME")
    return Path(env).expanduser() if env else Path.home() / ".gegs"


def _env_flag(name: str, default: bool) -> bool:
    v = os.environ.get(name)
    return default if v is None else v.strip().lower() not in ("0", "false", "no", "off", "")


def create_app(home: Path | None = None, data: Path | None = None, workers: int = 2,
               max_upload_mb: int = DEFAULT_MAX_UPLOAD_MB, host: str = "127.0.0.1",
               rerun_viewer: bool | None = None, keep_scenes: int = 4, rerun_ports: tuple[int, int] = (0, 0),
               demo_job: bool = False, announce: str | None = None, token: str | None = None,
               allowed_hosts: tuple[str, ...] = (), job_timeout_s: float | None = DEFAULT_MAX_SECONDS,
               demo: str | None = None, bench: tuple | list = ()) -> FastAPI:
    """The app. ``host``: where the live rerun viewer binds (the app's own address; the per-job viser
    servers always bind 127.0.0.1 and are reached through the app, see ``app.routes.scene``). ``rerun_viewer``: start the live rerun web viewer (default ``$GEGS_RERUN_VIEWER`` or on).
    ``keep_scenes``: viser scenes of finished jobs kept open (older ones are closed, their memory freed).
    ``rerun_ports``: (gRPC, web viewer) ports of the live viewer, 0 for free ones. ``demo_job``: queue a
    job on the built-in demo pair at start-up. ``announce``: the app's base URL, printed when it is ready
    (with the demo job's page). ``token``, ``allowed_hosts``: see :mod:`app.security`. ``job_timeout_s``:
    a job's wall-time limit (None: none); past it the job ends "failed" with that reason. ``demo``: which
    pair "demo" is, 'real' (the packaged ICL-NUIM scans) or 'synthetic' (default ``$GEGS_DEMO`` or 'real').
    ``bench``: ``gegs bench --report`` folders (or results JSON files) listed at ``/bench`` (:mod:`app.routes.bench`)."""
    home = Path(home).expanduser() if home is not None else default_home()
    home.mkdir(parents=True, exist_ok=True)
    _clean_tmp(home)
    pairs = PairStore(home, data, demo=demo or os.environ.get("GEGS_DEMO", "real"))
    if rerun_viewer is None:
        rerun_viewer = _env_flag("GEGS_RERUN_VIEWER", True)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        from gegs.recording import RerunRecorder

        store = JobStore(home)
        viewer = RerunViewer(host, grpc_port=rerun_ports[0], web_port=rerun_ports[1]) if rerun_viewer else None
        if viewer is not None and not viewer.start():
            app.state.viewer_error = viewer.error
            viewer = None
        scenes = SceneManager(host="127.0.0.1", keep=keep_scenes, events=store.events, load_renders=store.load_renders)

        def observers(job: Job) -> list:
            """The job's viewers. A viewer that cannot start is logged and left out: it must never
            cost the user the registration itself."""
            out = []
            try:
                scene = scenes.create(job.id)
                out.append(ClosingObserver(scene, lambda: scenes.finished(job.id)))
            except Exception:
                log.exception("job %s: no viser scene", job.id)
            try:
                rec = RerunRecorder(store.dir(job.id) / "recording.rrd", recording_id=job.id,
                                    grpc_uri=viewer.grpc_uri if viewer is not None and viewer.running else None)
                out.append(ClosingObserver(rec, rec.close, lambda: recording_check(job, rec.path)))
            except Exception:
                log.exception("job %s: no rerun recording", job.id)
            return out

        app.state.jobs = store
        app.state.viewer = viewer
        app.state.scenes = scenes
        app.state.manager = JobManager(store, pair_loader=pairs.get, workers=workers, observers_factory=observers,
                                       max_seconds=job_timeout_s)
        app.state.startup = {"pipeline": "building", "seconds": None}
        threading.Thread(target=_start_up, args=(app, demo_job, announce, token), daemon=True,
                         name="gegs-start-up").start()
        try:
            yield
        finally:
            app.state.manager.shutdown(wait=False)
            scenes.close()
            if viewer is not None:
                viewer.stop()

    app = FastAPI(title="GeGS debugger", version=gegs.__version__, lifespan=lifespan)
    app.state.home = home
    app.state.pairs = pairs
    app.state.bench = BenchRuns(bench)
    app.state.viewer = None
    app.state.viewer_error = None if rerun_viewer else "off (--no-rerun-viewer or GEGS_RERUN_VIEWER=0)"
    app.state.token = token or None
    app.state.open_streams = 0  # event streams being served (app.routes.events.job_events; capped at MAX_STREAMS)
    app.add_middleware(RequestGuard, upload_bytes=int(max_upload_mb * (1 << 20)), token=token,
                       allowed_hosts=tuple(allowed_hosts), bind_host=host)

    @app.exception_handler(GegsError)
    async def gegs_error(request: Request, exc: GegsError) -> JSONResponse:
        return JSONResponse({"error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__},
                            status_code=400)

    @app.exception_handler(KeyError)
    async def key_error(request: Request, exc: KeyError) -> JSONResponse:
        what = exc.args[0] if exc.args else "?"
        return JSONResponse({"error": f"not found: {what!r}"}, status_code=404)

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        return JSONResponse({"error": str(exc.detail), "detail": exc.detail}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(StorageError)
    async def storage_error(request: Request, exc: StorageError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=507)

    @app.exception_handler(OSError)
    async def os_error(request: Request, exc: OSError) -> JSONResponse:  # disk full, read-only home, ...
        log.warning("%s %s: %s", request.method, request.url.path, exc)
        return JSONResponse({"error": f"the server could not read or write its files: {one_line(exc)}"},
                            status_code=507 if getattr(exc, "errno", None) in (28, 30, 122) else 500)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("%s %s", request.method, request.url.path)
        return JSONResponse({"error": f"internal error ({type(exc).__name__}); the server log has the details"},
                            status_code=500)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        first = errs[0] if errs else {}
        loc = ".".join(str(x) for x in first.get("loc", ()))
        msg = f"request {loc}: {first.get('msg', 'invalid')}" if first else "invalid request"
        return JSONResponse({"error": msg, "detail": [str(e) for e in errs][:10]}, status_code=422)

    for r in ROUTERS:
        app.include_router(r)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", response_class=HTMLResponse)
    def index() -> str:
        page = STATIC_DIR / "index.html"
        return page.read_text() if page.is_file() else "<h1>GeGS</h1>"

    return app


def _start_up(app: FastAPI, demo_job: bool, announce: str | None, token: str | None) -> None:
    """Build the default pipeline (imports, weights, kernel loads) while the server already answers
    ``/api/health``, then queue the demo job and print the "ready" line: "ready" means a job starts
    at once, and the start-up is the server's, not the first job's (issue #22)."""
    import time

    t0 = time.perf_counter()
    try:
        pipe = app.state.manager.pipeline(with_app_defaults({}))
        pipe.take_startup()  # paid here, before "ready": no job reports it
        app.state.startup = {"pipeline": "ready", "seconds": round(time.perf_counter() - t0, 3)}
    except Exception as e:  # the first job will say what is wrong
        log.exception("could not build the default pipeline at start-up")
        app.state.startup = {"pipeline": f"failed: {one_line(e)}", "seconds": round(time.perf_counter() - t0, 3)}
    lines = []
    tq = f"?token={token}" if token else ""
    if demo_job:
        try:
            job = app.state.manager.submit("demo", with_app_defaults({}))
            app.state.demo_job = job.id
            if announce:
                lines.append(f"  the demo pair is registering: {announce}/?job={job.id}{tq.replace('?', '&')}")
        except Exception as e:  # a full disk, say: the server still serves what it has
            log.error("could not queue the demo job: %s", one_line(e))
    if announce and app.state.bench.runs:
        lines.append(f"  benchmark runs ({', '.join(app.state.bench.runs)}): {announce}/bench{tq}")
    if announce:
        print(f"GeGS debugger ready: {announce}/{tq}", *lines, sep="\n", flush=True)
        if token:
            print("  (the link carries this server's access token: the first visit keeps it as a cookie)", flush=True)
        viewer = app.state.viewer
        if viewer is not None:
            print(f"  live rerun viewer: {viewer.web_url()}", flush=True)


def _clean_tmp(home: Path) -> None:
    """Remove what uploads cut short by a crash left in ``home/tmp`` (``upload-*`` folders)."""
    tmp = home / "tmp"
    if tmp.is_dir():
        for d in tmp.glob("upload-*"):
            shutil.rmtree(d, ignore_errors=True) if d.is_dir() else d.unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="gegs-app", description="GeGS browser debugger")
    p.add_argument("--host", default="127.0.0.1", help="bind address (loopback by default)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data", help="a folder of npz pairs to list beside the demo pair")
    p.add_argument("--home", help="where pairs and jobs are kept (default $GEGS_HOME or ~/.gegs)")
    p.add_argument("--workers", type=int, default=2, help="registrations run at once")
    p.add_argument("--demo", nargs="?", const="real", default=None, choices=("real", "synthetic"),
                   help="register the built-in demo pair at start-up: 'real' (default: two ICL-NUIM living-room "
                        "scans shipped in the package) or 'synthetic' (the generated pair)")
    p.add_argument("--no-rerun-viewer", action="store_true", help="do not start the live rerun web viewer")
    p.add_argument("--rerun-grpc-port", type=int, default=0, help="live rerun viewer's gRPC port (default: a free one)")
    p.add_argument("--rerun-web-port", type=int, default=0, help="live rerun web viewer's port (default: a free one)")
    p.add_argument("--max-upload-mb", type=float, default=None,
                   help=f"upload size cap (default $GEGS_MAX_UPLOAD_MB or {DEFAULT_MAX_UPLOAD_MB})")
    p.add_argument("--keep-scenes", type=int, default=int(os.environ.get("GEGS_KEEP_SCENES", 4)),
                   help="viser scenes of finished jobs kept open (default $GEGS_KEEP_SCENES or 4)")
    p.add_argument("--token", default=None,
                   help="access token (default $GEGS_TOKEN); made up and printed when --host is not loopback")
    p.add_argument("--allow-host", action="append", default=[],
                   help="a Host name this server answers to besides loopback (repeatable; default $GEGS_ALLOWED_HOSTS)")
    p.add_argument("--job-timeout", type=float, default=None,
                   help=f"a job's wall-time limit in seconds (default $GEGS_JOB_TIMEOUT or {DEFAULT_MAX_SECONDS:g}; 0: none)")
    p.add_argument("--bench", action="append", default=[], metavar="DIR",
                   help="list a `gegs bench --report DIR` run at /bench; its failures open as jobs (repeatable)")
    args = p.parse_args(argv)
    from gegs._malloc import tune_allocator

    tune_allocator()  # the server's jobs reuse freed tensor memory (gegs/_malloc.py)
    import faulthandler
    import secrets
    import signal

    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 <pid>` writes every thread's stack to the log (a stuck or leaked thread)
        faulthandler.register(signal.SIGUSR1, all_threads=True)

    import uvicorn

    token = args.token or os.environ.get("GEGS_TOKEN") or None
    if token is None and not is_loopback(args.host):
        token = secrets.token_urlsafe(24)  # a shared network gets no open server
    allowed = tuple(args.allow_host) + tuple(h for h in os.environ.get("GEGS_ALLOWED_HOSTS", "").split(",") if h)
    timeout = args.job_timeout if args.job_timeout is not None else float(os.environ.get("GEGS_JOB_TIMEOUT",
                                                                                          DEFAULT_MAX_SECONDS))

    max_mb = args.max_upload_mb
    if max_mb is None:
        max_mb = float(os.environ.get("GEGS_MAX_UPLOAD_MB", DEFAULT_MAX_UPLOAD_MB))
    problem = _port_problem(args.host, args.port)
    if problem:
        print(f"gegs-app: {problem}", file=sys.stderr)
        return 2
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::", "") else args.host
    try:
        app = create_app(home=Path(args.home) if args.home else None, data=Path(args.data) if args.data else None,
                         workers=args.workers, max_upload_mb=max_mb, host=args.host,
                         rerun_viewer=False if args.no_rerun_viewer else None,
                         rerun_ports=(args.rerun_grpc_port, args.rerun_web_port), demo_job=args.demo is not None, demo=args.demo,
                         announce=f"http://{shown}:{args.port}", token=token, allowed_hosts=allowed,
                         job_timeout_s=timeout if timeout > 0 else None, keep_scenes=max(0, args.keep_scenes),
                         bench=[Path(b) for b in args.bench])
    except (GegsError, OSError, ValueError) as e:
        print(f"gegs-app: {e}", file=sys.stderr)
        return 2
    uvicorn.run(app, host=args.host, port=args.port, log_level="info")
    return 0


def _port_problem(host: str, port: int) -> str | None:
    """A one-line reason the app cannot listen on ``host:port`` (None if it can)."""
    import socket

    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
    except OSError as e:
        why = "is already in use (another gegs-app?); pick another with --port" if e.errno == 98 else f"({e})"
        return f"cannot listen on {host}:{port}: the port {why}"
    return None
