"""Pair routes under ``/api``: list the pairs, upload one (two clouds, or one pair npz; the reader's
errors name the upload, never the server's paths), delete an uploaded one, fit picked point pairs."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.datastructures import UploadFile

from app.routes.common import error, pair_store
from gegs.data.pairs import load_pair
from gegs.errors import GegsError, InputError, clip_token
from gegs.io import SUPPORTED_EXTENSIONS, read_cloud, read_transform
from gegs.types import Pair

router = APIRouter(prefix="/api")

UPLOAD_EXTENSIONS = tuple(e for e in (".ply", ".pcd", ".npy", ".npz", ".xyzrgb", ".txt")
                          if e in SUPPORTED_EXTENSIONS)
_COPY_CHUNK = 1 << 20


@router.get("/pairs")
def list_pairs(request: Request) -> list[dict[str, Any]]:
    return pair_store(request).list()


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
        pair_id, created = await run_in_threadpool(_read_upload, pair_store(request), fields, tmp_root)
    finally:
        await form.close()
    return JSONResponse({"id": pair_id, "existing": not created}, status_code=201 if created else 200)


@router.delete("/pairs/{pair_id}")
def delete_pair(pair_id: str, request: Request) -> dict[str, Any]:
    """Delete an uploaded pair (the demo and ``--data`` pairs are not the server's to delete). Jobs
    that ran on it keep their results; re-running them says the pair is gone."""
    store = pair_store(request)
    source = store.source(pair_id)  # KeyError -> 404
    if source != "upload":
        raise HTTPException(409, f"pair {pair_id!r} is a {source} pair: only uploaded pairs can be deleted")
    store.delete(pair_id)
    return {"id": pair_id, "deleted": True}



class FitIn(BaseModel):
    src: Any = None  # picked source points [[x, y, z], ...] (the source's own frame)
    tgt: Any = None  # their target points, in the same order (the target's frame)


@router.post("/pairs/{pair_id}/fit")
def fit_picked_pairs(pair_id: str, body: FitIn, request: Request) -> Any:
    """The rigid fit (src -> tgt) of 3-100 picked point pairs: ``{"T", "rmse", "residuals", "n"}``
    (:func:`app.scene.manual.fit_pairs`, one Kabsch: ``gegs.geometry.rigid.kabsch``). 404 for an unknown
    pair; 422 naming ``src`` / ``tgt`` for a bad list, unequal counts or degenerate picks (collinear)."""
    from app.scene.manual import fit_pairs

    pair_store(request).source(pair_id)  # KeyError -> 404
    try:
        return fit_pairs(body.src, body.tgt)
    except InputError as e:
        return error(422, str(e))
