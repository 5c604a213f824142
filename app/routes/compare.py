"""Compare routes under ``/api``: two runs of one pair side by side, ``GET /api/jobs/{id}/compare?other=ID``
(each run's card: outcome and confidence, RRE / RTE / RMSE when the ground truth is known, inliers,
matcher and estimator, how it started, seconds per stage; and the config keys that differ), and the
switch between their final poses in the first job's scene, ``POST /api/jobs/{id}/scene/compare``
(the other job's final source pose pinned in this scene, or this job's own; the camera stays)."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel

from app.routes.common import existing_job, manager
from app.routes.scene import _scene_json
from gegs.errors import clip_token

router = APIRouter(prefix="/api")
MAX_ID = 64


def _other(request: Request, job, other: Any) -> Any:
    """The job ``other`` names, of the same pair as ``job`` and not ``job`` itself: 422 naming ``other``
    for a bad value, another pair or the same job; 404 for an unknown id."""
    if not isinstance(other, str) or not 0 < len(other) <= MAX_ID:
        raise HTTPException(422, f"other: expected a job id (1-{MAX_ID} characters), got {clip_token(repr(other), 60)}")
    try:
        o = manager(request).get(other)
    except KeyError:
        raise HTTPException(404, f"other: unknown job {clip_token(repr(other), 60)}") from None
    if o.id == job.id:
        raise HTTPException(422, f"other: expected another job of pair {job.pair_id!r}, got the job itself")
    if o.pair_id != job.pair_id:
        raise HTTPException(422, f"other: expected a job of pair {job.pair_id!r}, got job {o.id!r} of pair "
                                 f"{clip_token(repr(o.pair_id), 60)} (runs of one pair compare)")
    return o


def _transform(job) -> np.ndarray | None:
    try:
        T = np.asarray((job.result or {}).get("transform"), np.float64)
    except (TypeError, ValueError):
        return None
    return T if T.shape == (4, 4) and np.isfinite(T).all() else None


def card(job) -> dict[str, Any]:
    """What one run's metrics card shows."""
    res = job.result if isinstance(job.result, dict) else {}
    m = res.get("metrics") or {}
    det = res.get("details") or {}
    T = _transform(job)
    return {"id": job.id, "status": job.status, "outcome": job.outcome(), "confidence": res.get("confidence"),
            "rre_deg": m.get("rre_deg"), "rte_m": m.get("rte_m"), "rmse_m": m.get("rmse_m"),
            "n_inliers": res.get("n_inliers"), "inlier_ratio": res.get("inlier_ratio"),
            "matcher": det.get("matcher"), "method": res.get("method"),
            "start": "manual start pose" if job.init is not None else "coarse stage",
            "parent": job.parent, "timings": res.get("timings") or {},
            "transform": None if T is None else T.tolist()}


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def _full_config(job) -> dict[str, Any]:
    """The run's whole config (defaults filled in: "default matcher" vs "fpfh" is a difference too)."""
    from gegs.config import resolve

    try:
        return _flat(resolve(job.config).to_dict())
    except Exception:  # an old job's config this version no longer reads: compare what it stored
        return _flat(job.config or {})


def config_diff(a, b) -> list[dict[str, Any]]:
    """The config keys whose values differ (dotted names, sorted), and the start pose."""
    fa, fb = _full_config(a), _full_config(b)
    rows = [{"key": k, "a": fa.get(k), "b": fb.get(k)} for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]
    if (a.init is None) != (b.init is None) or (a.init is not None and not np.allclose(a.init, b.init)):
        rows.append({"key": "init (start pose)", "a": a.init, "b": b.init})
    return rows


@router.get("/jobs/{job_id}/compare")
def compare_jobs(request: Request, other: str = Query(..., max_length=MAX_ID), job=Depends(existing_job)) -> dict:
    """Two runs of one pair: each one's card (``a`` this job, ``b`` the other) and ``config_diff``."""
    o = _other(request, job, other)
    return {"pair_id": job.pair_id, "a": card(job), "b": card(o), "config_diff": config_diff(job, o)}


class CompareIn(BaseModel):
    other: Any = None  # a job of the same pair
    show: Any = "other"  # 'other': its final pose; 'this': this job's own final pose


@router.post("/jobs/{job_id}/scene/compare")
async def job_scene_compare(body: CompareIn, request: Request, job=Depends(existing_job)) -> dict[str, Any]:
    """Switch this job's scene between its own final pose (``show: "this"``, the last step) and the other
    run's (``"other"``: pinned until a step is picked), the camera unchanged. 409 when the pose shown
    does not exist yet (a run not done)."""
    if body.show not in ("this", "other"):
        raise HTTPException(422, f"show: expected 'this' or 'other', got {clip_token(repr(body.show), 40)}")
    o = _other(request, job, body.other)
    scene = await run_in_threadpool(request.app.state.scenes.replay, job.id)
    if not scene.steps:
        raise HTTPException(409, f"job {job.id!r}: the scene has no poses yet")
    if body.show == "other":
        T = _transform(o)
        if o.status != "done" or T is None:
            raise HTTPException(409, f"other: job {o.id!r} has no final pose (status {o.status})")
        await run_in_threadpool(scene.pin, T, f"job {o.id}: final pose")
    else:
        await run_in_threadpool(scene.select, len(scene.steps) - 1)
    return _scene_json(request, scene)
