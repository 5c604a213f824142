"""The debugger's JSON API under ``/api``: pairs (listing, uploads), jobs (submit, cancel, SSE events)."""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, Header, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import BaseModel, Field
from starlette.datastructures import UploadFile

import gegs
from gegs.data.pairs import load_pair
from gegs.errors import ConfigError, GegsError, InputError
from gegs.io import SUPPORTED_EXTENSIONS, read_cloud, read_transform
from gegs.types import Pair

router = APIRouter(prefix="/api")

UPLOAD_EXTENSIONS = tuple(e for e in (".ply", ".pcd", ".npy", ".npz", ".xyzrgb", ".txt")
                          if e in SUPPORTED_EXTENSIONS)
END_EVENTS = ("Finished", "Failed")
_COPY_CHUNK = 1 << 20


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _manager(request: Request):
    return request.app.state.manager


def _pairs(request: Request):
    return request.app.state.pairs


# -- size cap ---------------------------------------------------------------------------------------


class UploadLimitMiddleware:
    """413 for a ``POST /api/pairs`` body over ``max_bytes``: at once from ``Content-Length``, and by
    counting the bytes of a chunked body as they arrive (the app's own response is then replaced)."""

    def __init__(self, app, max_bytes: int, path: str = "/api/pairs") -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.path = path

    async def _reject(self, send) -> None:
        mb = self.max_bytes / (1 << 20)
        body = json.dumps({"error": f"upload too large: the limit is {mb:g} MB"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] != "POST" or scope["path"].rstrip("/") != self.path:
            await self.app(scope, receive, send)
            return
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    n = -1
                if n > self.max_bytes:
                    await self._reject(send)
                    return
        state = {"count": 0, "exceeded": False, "sent": False}

        async def counting_receive():
            msg = await receive()
            if msg["type"] == "http.request":
                state["count"] += len(msg.get("body", b""))
                if state["count"] > self.max_bytes:
                    state["exceeded"] = True
                    return {"type": "http.disconnect"}  # stop the body parser here
            return msg

        async def guarded_send(msg):
            if state["exceeded"]:
                if not state["sent"]:
                    state["sent"] = True
                    await self._reject(send)
                return
            await send(msg)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except Exception:
            if not state["exceeded"]:
                raise
        if state["exceeded"] and not state["sent"]:
            state["sent"] = True
            await self._reject(send)


# -- pairs ------------------------------------------------------------------------------------------


@router.get("/health")
def health() -> dict:
    return {"status": "ok", "version": gegs.__version__}


@router.get("/pairs")
def list_pairs(request: Request) -> list[dict[str, Any]]:
    return _pairs(request).list()


def _save_upload(part: UploadFile, tmp: Path, stem: str, field: str) -> Path:
    """Copy ``part`` to ``tmp/<stem><suffix>``; only the client's suffix is used, never its name."""
    suffix = Path((part.filename or "").replace("\\", "/")).suffix.lower()
    if suffix not in UPLOAD_EXTENSIONS:
        raise InputError(f"upload '{field}'", "unsupported file type",
                         expected=f"one of {', '.join(UPLOAD_EXTENSIONS)}", got=repr(suffix or "no extension"))
    dest = tmp / f"{stem}{suffix}"
    part.file.seek(0)
    with open(dest, "wb") as f:
        shutil.copyfileobj(part.file, f, _COPY_CHUNK)
    if dest.stat().st_size == 0:
        raise InputError(f"upload '{field}'", "empty file", expected="a non-empty point cloud file", got="0 bytes")
    return dest


def _read_upload(store, form: dict[str, Any], tmp_root: Path) -> str:
    """Read an upload; reader errors name the upload field and the client's file name, never the
    server's temporary path."""
    files = {k: v for k, v in form.items() if isinstance(v, UploadFile)}
    try:
        return _read_upload_files(store, form, files, tmp_root)
    except InputError as e:
        msg = str(e)
        for field, part in files.items():
            label = f"upload '{field}' ({Path((part.filename or '').replace(chr(92), '/')).name or 'unnamed'})"
            msg = re.sub(r"\S*/upload-[^/\s]+/" + re.escape(field) + r"\.\w+", label, msg)
        raise GegsError(msg) from None


def _read_upload_files(store, form: dict[str, Any], files: dict[str, UploadFile], tmp_root: Path) -> str:
    t_field = form.get("T_gt")
    with tempfile.TemporaryDirectory(prefix="upload-", dir=tmp_root) as tmpdir:
        tmp = Path(tmpdir)
        T = None
        if t_field is not None:
            raw = t_field.file.read() if isinstance(t_field, UploadFile) else str(t_field).encode()
            if raw.strip():
                T = read_transform(raw)
        if "pair" in files:
            if "src" in files or "tgt" in files:
                raise InputError("upload", "give either 'src' and 'tgt' files or one 'pair' npz, not both")
            path = _save_upload(files["pair"], tmp, "pair", "pair")
            if path.suffix != ".npz":
                raise InputError("upload 'pair'", "a pair must be an npz file", expected=".npz", got=path.suffix)
            pair = load_pair(path)
            name = Path(files["pair"].filename or "pair").stem
            if T is not None:
                pair.T_gt = T
        elif "src" in files and "tgt" in files:
            src = read_cloud(_save_upload(files["src"], tmp, "src", "src"), name="src")
            tgt = read_cloud(_save_upload(files["tgt"], tmp, "tgt", "tgt"), name="tgt")
            name = f"{Path(files['src'].filename or 'src').stem} / {Path(files['tgt'].filename or 'tgt').stem}"
            pair = Pair(src, tgt, T, {"source": "upload"}, name=name)
        else:
            raise InputError("upload", "no point clouds given",
                             expected="multipart files 'src' and 'tgt', or one 'pair' npz",
                             got=f"fields {sorted(form)}" if form else "no fields")
        return store.add_upload(pair, name=name)


@router.post("/pairs", status_code=201)
async def upload_pair(request: Request):
    try:
        form = await request.form(max_files=8, max_fields=16)
    except Exception as e:  # malformed multipart, wrong content type, ...
        detail = getattr(e, "detail", None) or str(e) or type(e).__name__
        return error(400, f"upload: malformed multipart body: {detail}")
    try:
        fields = dict(form.multi_items())
        tmp_root = request.app.state.home / "tmp"
        tmp_root.mkdir(parents=True, exist_ok=True)
        pair_id = await run_in_threadpool(_read_upload, _pairs(request), fields, tmp_root)
    finally:
        await form.close()
    return {"id": pair_id}


# -- jobs -------------------------------------------------------------------------------------------


class JobIn(BaseModel):
    pair_id: str
    config: dict[str, Any] = Field(default_factory=dict)


def existing_job(job_id: str, request: Request):
    try:
        return _manager(request).get(job_id)
    except KeyError:
        raise HTTPException(404, f"unknown job {job_id!r}") from None


APP_DEFAULTS: dict[str, Any] = {"fine": {"record_renders": True}}  # the debugger shows the renders


def with_app_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` over the app's defaults (a nested merge; what the user gave wins)."""
    def merge(a: dict, b: dict) -> dict:
        out = dict(a)
        for k, v in b.items():
            out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        return out

    return merge(APP_DEFAULTS, config) if isinstance(config, dict) else config


@router.post("/jobs", status_code=201)
def submit_job(body: JobIn, request: Request):
    try:
        job = _manager(request).submit(body.pair_id, with_app_defaults(body.config))
    except ConfigError as e:
        return error(422, str(e))
    except KeyError:
        return error(404, f"unknown pair {body.pair_id!r}")
    return {"id": job.id, "status": job.status}


@router.get("/jobs")
def list_jobs(request: Request) -> list[dict[str, Any]]:
    out = []
    for job in _manager(request).list():
        d = job.to_json()
        d["outcome"] = job.outcome()
        d.pop("result", None)
        out.append(d)
    return out


@router.get("/jobs/{job_id}")
def get_job(job=Depends(existing_job)) -> dict[str, Any]:
    return {**job.to_json(), "outcome": job.outcome()}


@router.delete("/jobs/{job_id}")
def cancel_job(request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    return _manager(request).cancel(job.id).to_json()


def _sse(rec: dict[str, Any]) -> ServerSentEvent:
    return ServerSentEvent(raw_data=json.dumps(rec.get("data"), allow_nan=False), event=str(rec.get("type", "")),
                           id=str(rec["seq"]))


@router.get("/jobs/{job_id}/events", response_class=EventSourceResponse)
async def job_events(request: Request, job=Depends(existing_job),
                     last_event_id: str | None = Header(None, alias="Last-Event-ID")):
    mgr = _manager(request)
    after = -1
    if last_event_id is not None:
        try:
            after = int(last_event_id.strip())
        except ValueError:
            after = -1
    while True:
        recs = await run_in_threadpool(mgr.wait_events, job.id, after, 5.0)
        for rec in recs:
            yield _sse(rec)
            after = int(rec["seq"])
            if rec.get("type") in END_EVENTS:
                return
        if not recs and mgr.get(job.id).is_final:
            for rec in mgr.events(job.id, after):
                yield _sse(rec)
            return


@router.post("/jobs/{job_id}/rerun", status_code=201)
def rerun_job(request: Request, job=Depends(existing_job)):
    """A fresh job with this job's pair and config (e.g. for one that came back "interrupted")."""
    try:
        new = _manager(request).rerun(job.id)
    except KeyError:
        return error(404, f"job {job.id!r}: its pair {job.pair_id!r} is gone")
    return {"id": new.id, "status": new.status}


def _render_url(job_id: str, name: str) -> str:
    return f"/api/jobs/{job_id}/renders/{name}"


@router.get("/jobs/{job_id}/iterations/{k}")
def job_iteration(k: int, request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    steps = [r for r in _manager(request).events(job.id) if r.get("type") == "RefineStep"]
    if k < 1 or k > len(steps):
        raise HTTPException(404, f"job {job.id!r} has no iteration {k} ({len(steps)} recorded)")
    d = steps[k - 1]["data"]
    pose = d.get("T")
    refs = d.get("renders") if isinstance(d.get("renders"), dict) else {}
    renders = {view: {side: _render_url(job.id, name) for side, name in r.items()} for view, r in refs.items()}
    return {"job_id": job.id, "iteration": k, "seq": steps[k - 1]["seq"], "stage": d.get("stage"),
            "step": d.get("iteration"), "pose": pose,
            "losses": {"photo": d.get("loss_photo"), "geo": d.get("loss_geo"), "total": d.get("loss_total")},
            "renders": renders, "n_iterations": len(steps)}


@router.get("/jobs/{job_id}/renders/{name}")
def job_render(name: str, request: Request, job=Depends(existing_job)):
    try:
        path = request.app.state.jobs.render_path(job.id, name)
    except ValueError:
        raise HTTPException(404, f"job {job.id!r}: no render {name!r}") from None
    if not path.is_file():
        raise HTTPException(404, f"job {job.id!r}: no render {name!r}")
    return FileResponse(path, media_type="image/png")


@router.get("/jobs/{job_id}/result.json")
def job_result(job=Depends(existing_job)):
    if job.status != "done" or job.result is None:
        raise HTTPException(409, f"job {job.id!r} has no result (status {job.status})")
    return JSONResponse(job.result, headers={"Content-Disposition": f'attachment; filename="gegs-{job.id}.json"'})


@router.get("/jobs/{job_id}/recording.rrd")
def job_recording(request: Request, job=Depends(existing_job)):
    """The job's rerun recording. Served only once the job is final: its recorder has been flushed and
    disconnected by then (a recording still being written would arrive truncated)."""
    cors = {"Access-Control-Allow-Origin": "*"}  # the rerun web viewer (another port) fetches it
    if not job.is_final:
        raise HTTPException(409, f"job {job.id!r} is {job.status}: its recording is complete when it ends",
                            headers=cors)
    path = request.app.state.jobs.dir(job.id) / "recording.rrd"
    if not path.is_file():
        raise HTTPException(404, f"job {job.id!r} has no recording (it ended before it started)", headers=cors)
    # a job cut short by a server stop left its recording unflushed: still served (what it holds may
    # show where it stopped), marked incomplete
    cors["X-Recording-Complete"] = "false" if job.error == "interrupted" else "true"
    cors["Access-Control-Expose-Headers"] = "X-Recording-Complete"
    return FileResponse(path, media_type="application/octet-stream", filename=f"gegs-{job.id}.rrd", headers=cors)


def _host(request: Request) -> str:
    return request.url.hostname or "127.0.0.1"


def _scene_json(request: Request, scene) -> dict[str, Any]:
    """The scene's state plus ``url`` (the viser client through the app's own port, see app.scene_proxy)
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
    if not 0 <= body.step < max(n, 1):
        raise HTTPException(422, f"step {body.step} is out of range: the scene has {n} steps")
    await run_in_threadpool(scene.select, body.step)
    return _scene_json(request, scene)


@router.get("/viewer")
def viewer_info(request: Request) -> dict[str, Any]:
    """The live rerun web viewer (``rerun`` null with the reason when it is off)."""
    v = request.app.state.viewer
    if v is None or not v.running:
        return {"rerun": None, "reason": getattr(request.app.state, "viewer_error", None) or "not running"}
    h = _host(request)
    return {"rerun": {"web_url": v.web_url(h), "web_port": v.web_port, "grpc_port": v.grpc_port,
                      "file_viewer_prefix": f"http://{h}:{v.web_port}/?url="}}
