"""The debugger's JSON API under ``/api``: pairs (listing, uploads), jobs (submit, cancel, SSE events)."""

from __future__ import annotations

import asyncio
import json
import shutil
import tempfile
import threading
from collections import OrderedDict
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
from gegs.io import SUPPORTED_EXTENSIONS, clip_token, read_cloud, read_transform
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


# -- pairs ------------------------------------------------------------------------------------------


@router.get("/health")
async def health() -> dict:  # async: answered on the event loop, never queued behind worker threads
    return {"status": "ok", "version": gegs.__version__}


@router.get("/pairs")
def list_pairs(request: Request) -> list[dict[str, Any]]:
    return _pairs(request).list()


def _save_upload(part: UploadFile, tmp: Path, stem: str, field: str) -> Path:
    """Copy ``part`` to ``tmp/<stem><suffix>``; only the client's suffix is used, never its name."""
    suffix = Path((part.filename or "").replace("\\", "/")).suffix.lower()
    if suffix not in UPLOAD_EXTENSIONS:
        raise InputError(f"upload '{field}'", "unsupported file type",
                         expected=f"one of {', '.join(UPLOAD_EXTENSIONS)}", got=clip_token(repr(suffix or "no extension"), 80))
    dest = tmp / f"{stem}{suffix}"
    part.file.seek(0)
    with open(dest, "wb") as f:
        shutil.copyfileobj(part.file, f, _COPY_CHUNK)
    if dest.stat().st_size == 0:
        raise InputError(f"upload '{field}'", "empty file", expected="a non-empty point cloud file", got="0 bytes")
    return dest


def _read_upload(store, form: dict[str, Any], tmp_root: Path) -> tuple[str, bool]:
    """Read an upload and store it: ``(pair id, created)``. Reader errors name the upload field and the
    client's file name, never the server's temporary path."""
    files = {k: v for k, v in form.items() if isinstance(v, UploadFile)}
    with tempfile.TemporaryDirectory(prefix="upload-", dir=tmp_root) as tmpdir:
        tmp = Path(tmpdir)
        try:
            return _read_upload_files(store, form, files, tmp)
        except InputError as e:
            # plain substring replacement of the paths we made (never a regex over text that echoes the
            # client's file: a pattern built from it stalled the server, and a field named '\\1' broke it)
            msg = str(e)
            for p in sorted(tmp.iterdir(), key=lambda q: -len(str(q))):
                part = files.get(p.stem)
                name = Path(((part.filename if part is not None else "") or "").replace(chr(92), "/")).name
                msg = msg.replace(str(p), f"upload '{p.stem}' ({clip_token(name, 80) or 'unnamed'})")
            raise GegsError(clip_token(msg, 500)) from None


def _read_upload_files(store, form: dict[str, Any], files: dict[str, UploadFile], tmp: Path) -> tuple[str, bool]:
    t_field = form.get("T_gt")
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
                         got=clip_token(f"fields {sorted(form)}", 200) if form else "no fields")
    return store.add_upload(pair, name=name)


@router.post("/pairs", status_code=201)
async def upload_pair(request: Request):
    try:
        form = await request.form(max_files=8, max_fields=16)
    except Exception as e:  # malformed multipart, wrong content type, ...
        detail = getattr(e, "detail", None) or str(e) or type(e).__name__
        return error(400, f"upload: malformed multipart body: {clip_token(str(detail), 200)}")
    try:
        fields = dict(form.multi_items())
        tmp_root = request.app.state.home / "tmp"
        tmp_root.mkdir(parents=True, exist_ok=True)
        pair_id, created = await run_in_threadpool(_read_upload, _pairs(request), fields, tmp_root)
    finally:
        await form.close()
    return JSONResponse({"id": pair_id, "existing": not created}, status_code=201 if created else 200)


@router.delete("/pairs/{pair_id}")
def delete_pair(pair_id: str, request: Request) -> dict[str, Any]:
    """Delete an uploaded pair (the demo and ``--data`` pairs are not the server's to delete). Jobs
    that ran on it keep their results; re-running them says the pair is gone."""
    store = _pairs(request)
    source = store.source(pair_id)  # KeyError -> 404
    if source != "upload":
        raise HTTPException(409, f"pair {pair_id!r} is a {source} pair: only uploaded pairs can be deleted")
    store.delete(pair_id)
    return {"id": pair_id, "deleted": True}


# -- jobs -------------------------------------------------------------------------------------------


class JobIn(BaseModel):
    pair_id: str
    config: dict[str, Any] = Field(default_factory=dict)


async def existing_job(job_id: str, request: Request):
    """The job of the path, or 404. Async: an in-memory lookup needs no worker thread (50 event streams
    opening at once took 100 thread hops through sync dependencies)."""
    try:
        return _manager(request).get(job_id)
    except KeyError:
        raise HTTPException(404, f"unknown job {job_id!r}") from None


APP_DEFAULTS: dict[str, Any] = {"fine": {"record_renders": True}}  # the debugger shows the renders


def with_app_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` over the app's defaults (a nested merge; what the user gave wins)."""
    from gegs.config import merge_overrides

    return merge_overrides(APP_DEFAULTS, config) if isinstance(config, dict) else config


def _server_side_only(config: dict[str, Any]) -> str | None:
    """Config a client may not set over HTTP: paths on the server (``model.weights`` would load any
    file the server can read as a checkpoint). The shipped weights are what jobs use."""
    model = config.get("model") if isinstance(config, dict) else None
    if isinstance(model, dict) and model.get("weights") not in (None, ""):
        return ("config model.weights: a client cannot choose files on the server; jobs use the shipped weights "
                "(run `gegs register --config` locally for your own checkpoint)")
    return None


@router.post("/jobs", status_code=201)
def submit_job(body: JobIn, request: Request):
    refused = _server_side_only(body.config)
    if refused:
        return error(422, refused)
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
        raise HTTPException(422, f"arrays must be 'full' or 'shapes', got {arrays[:40]!r}")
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
    mgr = _manager(request)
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
    cors = _viewer_cors(request)  # the rerun web viewer (another port) fetches it
    if not job.is_final:
        raise HTTPException(409, f"job {job.id!r} is {job.status}: its recording is complete when it ends",
                            headers=cors)
    path = request.app.state.jobs.dir(job.id) / "recording.rrd"
    if not path.is_file():
        raise HTTPException(404, f"job {job.id!r} has no recording (it ended before it started)", headers=cors)
    # a job cut short by a server stop, or whose files could not all be written, left its recording
    # unflushed or cut: still served (what it holds may show where it stopped), marked incomplete
    complete = job.recording_complete if job.recording_complete is not None else job.error != "interrupted"
    cors["X-Recording-Complete"] = "true" if complete else "false"
    cors["Access-Control-Expose-Headers"] = "X-Recording-Complete"
    return FileResponse(path, media_type="application/octet-stream", filename=f"gegs-{job.id}.rrd", headers=cors)


def _viewer_cors(request: Request) -> dict[str, str]:
    """CORS for the live rerun web viewer's origin only (it fetches recordings from another port)."""
    v = request.app.state.viewer
    if v is None or not getattr(v, "running", False):
        return {}
    return {"Access-Control-Allow-Origin": f"http://{_host(request)}:{v.web_port}", "Vary": "Origin"}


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
    from app.viser_scene import COLOR_KEYS

    if body.mode not in COLOR_KEYS:
        raise HTTPException(422, f"mode must be one of {sorted(COLOR_KEYS)}, got {body.mode[:40]!r}")
    if body.threshold_cm is not None and not 0.2 <= body.threshold_cm <= 20:
        raise HTTPException(422, f"threshold_cm must be in [0.2, 20], got {body.threshold_cm:g}")
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    await run_in_threadpool(scene.set_colors, body.mode, body.threshold_cm)
    return _scene_json(request, scene)


@router.get("/viewer")
def viewer_info(request: Request) -> dict[str, Any]:
    """The live rerun web viewer (``rerun`` null with the reason when it is off)."""
    v = request.app.state.viewer
    if v is None or not v.running:
        return {"rerun": None, "reason": getattr(request.app.state, "viewer_error", None) or "not running"}
    h = _host(request)
    return {"rerun": {"web_url": v.web_url(h), "web_port": v.web_port, "grpc_port": v.grpc_port,
                      "file_viewer_prefix": f"http://{h}:{v.web_port}/?url=",
                      # the viewer fetches the recording itself, without the page's cookie
                      "recording_query": f"?token={request.app.state.token}" if request.app.state.token else ""}}
