"""The debugger's pairs: the built-in demo, an optional folder of npz pairs, and uploads.

Layout under ``home``::

    pairs/demo.npz     the synthetic demo pair, generated once (``demo="synthetic"``); the default real demo
                       is read from the package (:mod:`gegs.data.demo`)
    pairs/<id>.npz     uploaded pairs (``id`` is generated here, never taken from a client)
"""

from __future__ import annotations

import hashlib
import re
import threading
from pathlib import Path
from typing import Any

import numpy as np

from gegs.data.pairs import load_pair, pair_summary, save_pair
from gegs.errors import clip_token
from gegs.types import Pair

DEMO_ID = "demo"
_SAFE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")


def _safe_id(pair_id: str) -> bool:
    return bool(_SAFE_ID.fullmatch(pair_id)) and ".." not in pair_id


class PairStore:
    """Pairs by id. ``get`` raises ``KeyError`` for an unknown id; ``list`` reads summaries only."""

    def __init__(self, home: str | Path, data: str | Path | None = None, demo: str = "real") -> None:
        from gegs.data.demo import DEMO_KINDS

        if demo not in DEMO_KINDS:
            raise ValueError(f"demo must be one of {DEMO_KINDS}, got {demo!r}")
        self.demo = demo
        self.home = Path(home)
        self.root = self.home / "pairs"
        self.root.mkdir(parents=True, exist_ok=True)
        self.data = Path(data) if data is not None else None
        self._lock = threading.Lock()
        self._demo_lock = threading.Lock()
        self._summaries: dict[tuple[str, float], dict[str, Any]] = {}
        for stale in self.root.glob(".*.tmp"):  # an upload cut short by a crash
            stale.unlink(missing_ok=True)

    # -- paths ------------------------------------------------------------------------------------
    def _demo_path(self) -> Path:
        if self.demo == "real":
            from gegs.data.demo import REAL_DEMO

            return REAL_DEMO
        path = self.root / f"{DEMO_ID}.npz"
        with self._demo_lock:
            if not path.is_file():
                from gegs.data.synthetic import demo_pair

                save_pair(path, demo_pair())
        return path

    def _data_files(self) -> list[Path]:
        if self.data is None or not self.data.is_dir():
            return []
        return sorted(p for p in self.data.glob("*.npz") if p.is_file() and _safe_id(p.stem))

    def _uploads(self) -> list[Path]:
        return sorted((p for p in self.root.glob("*.npz") if p.stem != DEMO_ID and not p.name.startswith(".")),
                      key=lambda p: p.stat().st_mtime)

    def _path(self, pair_id: str) -> tuple[Path, str]:
        if not isinstance(pair_id, str) or not _safe_id(pair_id):
            raise KeyError(pair_id)
        if pair_id == DEMO_ID:
            return self._demo_path(), "demo"
        up = self.root / f"{pair_id}.npz"
        if up.is_file():
            return up, "upload"
        if self.data is not None:
            p = self.data / f"{pair_id}.npz"
            if p.is_file():
                return p, "data"
        raise KeyError(pair_id)

    # -- public -----------------------------------------------------------------------------------
    def _summary(self, pair_id: str, path: Path, source: str) -> dict[str, Any]:
        key = (str(path), path.stat().st_mtime)
        with self._lock:
            s = self._summaries.get(key)
        if s is None:
            try:
                ps = pair_summary(load_pair(path))
                s = {"name": ps["meta"].get("upload_name") or ps["name"], "n_src": ps["n_src"],
                     "n_tgt": ps["n_tgt"], "has_gt": ps["has_gt"]}
            except Exception as e:  # a bad file in --data must not break the listing
                s = {"name": pair_id, "n_src": 0, "n_tgt": 0, "has_gt": False, "error": clip_token(str(e), 300)}
            with self._lock:
                self._summaries[key] = s
        return {"id": pair_id, **s, "source": source}

    def list(self) -> list[dict[str, Any]]:
        out = [self._summary(DEMO_ID, self._demo_path(), "demo")]
        seen = {DEMO_ID}
        for p in self._uploads():
            seen.add(p.stem)
            out.append(self._summary(p.stem, p, "upload"))
        for p in self._data_files():
            if p.stem not in seen:
                seen.add(p.stem)
                out.append(self._summary(p.stem, p, "data"))
        return out

    def get(self, pair_id: str) -> Pair:
        path, _ = self._path(pair_id)
        pair = load_pair(path)
        # the name the page lists it by (an upload's "src / tgt"), not its id, in the scene and the recording
        pair.name = str(pair.meta.get("upload_name") or pair_id)
        return pair

    def add_upload(self, pair: Pair, name: str | None = None) -> tuple[str, bool]:
        """Save an uploaded pair; returns ``(id, created)``. The id is a digest of the clouds and the
        ground truth, so the same pair uploaded twice is one pair (``created`` False, first name kept).
        ``save_pair`` writes a temporary file and renames it: a failed write (disk full) leaves no pair."""
        pair_id = "up-" + content_digest(pair)[:16]
        dest = self.root / f"{pair_id}.npz"
        with self._lock:
            if dest.is_file():
                return pair_id, False
            meta = dict(pair.meta)
            meta["upload_name"] = (name or pair.name or pair_id)[:200]
            save_pair(dest, Pair(pair.src, pair.tgt, pair.T_gt, meta, name=pair_id))  # tmp + rename
        return pair_id, True

    def source(self, pair_id: str) -> str:
        """'demo', 'upload' or 'data'; ``KeyError`` for an unknown id."""
        return self._path(pair_id)[1]

    def delete(self, pair_id: str) -> None:
        """Remove an uploaded pair (``KeyError`` if there is none by that id)."""
        path, source = self._path(pair_id)
        if source != "upload":
            raise KeyError(pair_id)
        path.unlink(missing_ok=True)


def content_digest(pair: Pair) -> str:
    """SHA-256 over the clouds' positions and colors and the ground truth (what makes a pair this pair)."""
    h = hashlib.sha256()
    for cloud in (pair.src, pair.tgt):
        for a in (cloud.xyz, cloud.rgb):
            if a is None:
                h.update(b"none")
            else:
                a = np.ascontiguousarray(a)
                h.update(f"{a.dtype.str}{a.shape}".encode())
                h.update(a.tobytes())
    h.update(b"T" + (np.ascontiguousarray(pair.T_gt, dtype=np.float64).tobytes() if pair.T_gt is not None else b"none"))
    return h.hexdigest()
