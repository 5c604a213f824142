"""Job routes under ``/api``: submit (over the app's config defaults; no server-side paths), list,
get, cancel, rerun; a job's iterations, renders, result and rerun recording."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse
from pydantic import BaseModel, Field

from app.routes.common import error, existing_job, host_of, manager
from gegs.errors import ConfigError, InputError, clip_token

router = APIRouter(prefix="/api")


class JobIn(BaseModel):
    pair_id: str
    config: dict[str, Any] = Field(default_factory=dict)
    init: Any = None  # a 4x4 start pose (src -> tgt): the job runs the fine stage from it (coarse 'none')
    parent: Any = None  # the id of the job this one was started from (same pair)


APP_DEFAULTS: dict[str, Any] = {"fine": {"record_renders": True}}  # the debugger shows the renders


def with_app_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` over the app's defaults (a nested merge; what the user gave wins)."""
    from gegs.config import merge_overrides

    # the job keeps the dict the user gave (over the app's defaults); gegs.config.resolve makes the run's
    # config from it (app.jobs: the check at submit, the pipeline cache)
    return merge_overrides(APP_DEFAULTS, config) if isinstance(config, dict) else config


def _server_side_only(config: dict[str, Any]) -> str | None:
    """Config a client may not set over HTTP: paths on the server (``model.weights`` would load any
    file the server can read as a checkpoint; ``estimator.confidence_model`` any file as a calibration).
    The shipped files are what jobs use."""
    for block, key, what in (("model", "weights", "the shipped weights"),
                             ("estimator", "confidence_model", "the shipped confidence calibration")):
        sub = config.get(block) if isinstance(config, dict) else None
        if isinstance(sub, dict) and sub.get(key) not in (None, ""):
            return (f"config {block}.{key}: a client cannot choose files on the server; jobs use {what} "
                    "(run `gegs register --config` locally for your own file)")
    return None


def _start_pose(body: JobIn, request: Request) -> tuple[dict[str, Any], Any, str | None]:
    """(config, init, parent) of a submission, or ``InputError`` naming ``init`` / ``parent``: a start
    pose must be a rigid 4x4 (:func:`app.scene.manual.parse_pose`) and runs with ``coarse: 'none'`` (set
    when the config leaves it out; another estimator with it is a contradiction); ``coarse: 'none'`` needs
    one; a parent is a known job of the same pair."""
    from app.scene.manual import parse_pose

    config = dict(body.config)
    coarse = config.get("coarse")
    init = None
    if body.init is not None:
        init = parse_pose(body.init, "init")
        if coarse not in (None, "none"):
            raise InputError("init", "a start pose runs the fine stage alone", expected="config.coarse 'none' or unset",
                             got=f"config.coarse {clip_token(repr(coarse), 40)}")
        config["coarse"] = "none"
    elif coarse == "none":
        raise InputError("init", "config.coarse 'none' (the fine stage alone) needs a start pose",
                         expected="a 4x4 start pose", got="none")
    parent = body.parent
    if parent is not None:
        if not isinstance(parent, str) or not 0 < len(parent) <= 64:
            raise InputError("parent", "not a job id", expected="the id of an existing job", got=clip_token(repr(parent), 60))
        try:
            pj = manager(request).get(parent)
        except KeyError:
            raise InputError("parent", "unknown job", expected="the id of an existing job",
                             got=clip_token(repr(parent), 60)) from None
        if pj.pair_id != body.pair_id:
            raise InputError("parent", "the parent job ran on another pair", expected=f"a job of pair {body.pair_id!r}",
                             got=f"job {parent!r} of pair {clip_token(repr(pj.pair_id), 60)}")
    return config, init, parent


@router.post("/jobs", status_code=201)
def submit_job(body: JobIn, request: Request):
    """A job on ``pair_id`` with ``config`` (over the app's defaults); with ``init`` (a rigid 4x4) it
    skips the coarse stage and refines from that pose; ``parent`` links it to the job it came from."""
    refused = _server_side_only(body.config)
    if refused:
        return error(422, refused)
    try:
        config, init, parent = _start_pose(body, request)
        job = manager(request).submit(body.pair_id, with_app_defaults(config), init=init, parent=parent)
    except (ConfigError, InputError) as e:
        return error(422, str(e))
    except KeyError:
        return error(404, f"unknown pair {body.pair_id!r}")
    return {"id": job.id, "status": job.status}


@router.get("/jobs")
def list_jobs(request: Request) -> list[dict[str, Any]]:
    out = []
    for job in manager(request).list():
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
    return manager(request).cancel(job.id).to_json()



@router.post("/jobs/{job_id}/rerun", status_code=201)
def rerun_job(request: Request, job=Depends(existing_job)):
    """A fresh job with this job's pair and config (e.g. for one that came back "interrupted")."""
    try:
        new = manager(request).rerun(job.id)
    except KeyError:
        return error(404, f"job {job.id!r}: its pair {job.pair_id!r} is gone")
    return {"id": new.id, "status": new.status}


def _render_url(job_id: str, name: str) -> str:
    return f"/api/jobs/{job_id}/renders/{name}"


@router.get("/jobs/{job_id}/iterations/{k}")
def job_iteration(k: int, request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    steps = [r for r in manager(request).events(job.id) if r.get("type") == "RefineStep"]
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
    return result_response(job, f"gegs-{job.id}.json")


def result_response(job, filename: str) -> JSONResponse:
    """A done job's result as a JSON download named ``filename`` (409 for a job without one); also
    ``GET .../export/result.json`` (:mod:`app.routes.export`)."""
    if job.status != "done" or job.result is None:
        raise HTTPException(409, f"job {job.id!r} has no result (status {job.status})")
    return JSONResponse(job.result, headers={"Content-Disposition": f'attachment; filename="{filename}"'})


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
    return {"Access-Control-Allow-Origin": f"http://{host_of(request)}:{v.web_port}", "Vary": "Origin"}

