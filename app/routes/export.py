"""Export routes under ``/api``: a done job's result as files, ``GET /api/jobs/{id}/export/{what}``.

``what`` is one of :data:`EXPORTS`: the 4x4 result transform as text (4 lines of 4 numbers, what
``gegs.io.read_transform`` reads back) or ``.npy`` (float64 (4, 4)); the source cloud moved into the
target's frame, and the merged cloud (target then moved source), as binary PLY with colors
(``gegs.io.write_ply``); the result JSON (the same response as ``/api/jobs/{id}/result.json``). Each is
an attachment named ``<job id>_<what>``.

The clouds come from the app's pair store (the pair the job ran on, as the job manager loads it), so
they are bounded by its caps: a merged cloud holds the two clouds' points, no more. A PLY is written to
a temporary file in the job's folder, opened, and unlinked before a byte is sent: nothing stays on disk,
a failed write is an error answer (never a download of a partial file), and at most
:data:`MAX_CLOUD_EXPORTS` clouds are built at once (each holds its clouds in memory while it is written).
"""

from __future__ import annotations

import io
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse

from app.jobs import one_line
from app.routes.common import existing_job, manager
from app.routes.jobs import result_response
from gegs.errors import GegsError

router = APIRouter(prefix="/api")

EXPORTS = ("transform.txt", "transform.npy", "source_aligned.ply", "merged.ply", "result.json")
"""What ``GET /api/jobs/{id}/export/{what}`` serves."""
CLOUD_EXPORTS = ("source_aligned.ply", "merged.ply")
MAX_CLOUD_EXPORTS = 2  # clouds built at once (memory: each holds its pair, the moved copy and the PLY bytes)
WAIT_S = 60.0  # how long a cloud export waits for a turn before it answers 503
_STALE_S = 600.0  # a temporary file this old is a leftover of a hard kill mid-write (swept at the next export)
_TMP_PREFIX = ".export-"
_CHUNK = 1 << 20
_turns = threading.BoundedSemaphore(MAX_CLOUD_EXPORTS)


def _error(status: int, message: str, **extra) -> JSONResponse:
    return JSONResponse({"error": message, **extra}, status_code=status)


def _disposition(job_id: str, what: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{job_id}_{what}"'}


def _transform(job) -> np.ndarray | None:
    """The result's 4x4, or None when it is missing or not finite (NaN becomes null in stored JSON)."""
    try:
        T = np.asarray((job.result or {}).get("transform"), dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return T if T.shape == (4, 4) and np.isfinite(T).all() else None


@router.get("/jobs/{job_id}/export/{what}")
def export(what: str, request: Request, job=Depends(existing_job)):
    """One of :data:`EXPORTS` of a done job; 404 for an unknown ``what`` (naming the allowed ones),
    409 for a job that is not done (or whose result has no usable transform), 404 when the job's pair
    is gone (for the clouds), 503 when too many clouds are being exported, 507 when a file cannot be written."""
    if what not in EXPORTS:
        return _error(404, f"unknown export {what[:60]!r}: one of {', '.join(EXPORTS)}", allowed=list(EXPORTS))
    if job.status != "done":
        why = ("not done yet: its result can be exported once it is" if job.status in ("queued", "running")
               else "not done: only a done job has a result to export")
        return _error(409, f"job {job.id!r} is {job.status}, {why}")
    if what == "result.json":
        return result_response(job, f"{job.id}_{what}")
    T = _transform(job)
    if T is None:
        return _error(409, f"job {job.id!r} has no finite 4x4 result transform to export")
    if what == "transform.txt":
        text = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in T) + "\n"
        return Response(text, media_type="text/plain; charset=utf-8", headers=_disposition(job.id, what))
    if what == "transform.npy":
        buf = io.BytesIO()
        np.save(buf, T.astype(np.float64), allow_pickle=False)
        return Response(buf.getvalue(), media_type="application/octet-stream", headers=_disposition(job.id, what))
    return _cloud_export(request, job, what, T)


def _cloud_export(request: Request, job, what: str, T: np.ndarray):
    if not _turns.acquire(timeout=WAIT_S):
        return _error(503, f"the server is busy exporting other clouds: try again in a minute "
                           f"(at most {MAX_CLOUD_EXPORTS} at once)")
    try:
        try:
            pair = manager(request).pair_loader(job.pair_id)
        except KeyError:
            return _error(404, f"job {job.id!r}: its pair {job.pair_id!r} is gone, so its clouds cannot be "
                               "exported (the transform and the result JSON still can)")
        except Exception as e:  # a pair file that no longer reads: say so, never a 500
            return _error(409, f"job {job.id!r}: its pair {job.pair_id!r} cannot be read: {_why(e)}")
        cloud = _merged(pair, T, job.id) if what == "merged.ply" else pair.src.transformed(T)
        del pair
        try:
            f, size = _written_ply(request.app.state.jobs.dir(job.id), cloud)
        except (OSError, ValueError, GegsError) as e:  # write_ply's InputError("cannot write file: ...")
            return _error(507, f"job {job.id!r}: could not write {what}: {_why(e)}")
    finally:
        _turns.release()
    headers = {**_disposition(job.id, what), "Content-Length": str(size)}
    return StreamingResponse(_chunks(f), media_type="application/octet-stream", headers=headers)


def _why(e: Exception) -> str:
    """Why a read or write failed, without the server's paths (``InputError`` and ``OSError`` name the file)."""
    if isinstance(e, GegsError) and getattr(e, "problem", None):
        why = str(e.problem)
    elif isinstance(e, OSError) and e.strerror:
        why = f"[Errno {e.errno}] {e.strerror}" if e.errno is not None else e.strerror
    else:
        why = one_line(e)
    return one_line(why)[:200]


def _merged(pair, T: np.ndarray, job_id: str):
    """The target and the source moved by ``T``, in one cloud (target first). Colors when either has
    them (a geometry-only side takes the 0.5 grey of ``PointCloud.colors_or_grey``)."""
    from gegs.types import PointCloud

    src = pair.src.transformed(T)
    rgb = None
    if pair.tgt.rgb is not None or src.rgb is not None:
        rgb = np.vstack([pair.tgt.colors_or_grey(), src.colors_or_grey()])
    return PointCloud(np.vstack([pair.tgt.xyz, src.xyz]), rgb, name=f"{job_id} merged")


def _written_ply(folder: Path, cloud) -> tuple[io.BufferedReader, int]:
    """``cloud`` as a binary PLY in a temporary file in ``folder``, open for reading and already
    unlinked (nothing is left behind, whatever happens to the response); its size checked against what
    the points need. Raises ``OSError`` or ``gegs.errors.InputError`` (what ``write_ply`` raises) on a failed write."""
    from gegs.io import write_ply

    _sweep(folder)
    fd, name = tempfile.mkstemp(prefix=_TMP_PREFIX, suffix=".ply.tmp", dir=folder)
    os.close(fd)
    path = Path(name)
    try:
        write_ply(path, cloud)
        f = open(path, "rb")  # noqa: SIM115 - closed by _chunks when the response ends
    finally:
        path.unlink(missing_ok=True)
    size = os.fstat(f.fileno()).st_size
    need = len(cloud) * (15 if cloud.rgb is not None else 12)  # float32 x y z (+ uchar r g b) a point
    if size < need:
        f.close()
        raise OSError(f"the file came out {size} bytes, shorter than its {len(cloud)} points need")
    return f, size


def _chunks(f: io.BufferedReader) -> Iterator[bytes]:
    try:
        while chunk := f.read(_CHUNK):
            yield chunk
    finally:
        f.close()


def _sweep(folder: Path) -> None:
    """Remove temporary exports a hard kill left mid-write (older than ``_STALE_S``)."""
    now = time.time()
    for p in folder.glob(f"{_TMP_PREFIX}*.tmp"):
        try:
            if now - p.stat().st_mtime > _STALE_S:
                p.unlink(missing_ok=True)
        except OSError:
            pass
