"""The debugger's pairs: the built-in demo, an optional folder of npz pairs, and uploads.

Layout under ``home``::

    pairs/demo.npz     the demo pair (generated once with :func:`gegs.data.synthetic.demo_pair`)
    pairs/<id>.npz     uploaded pairs (``id`` is generated here, never taken from a client)
"""

from __future__ import annotations

import re
import threading
import uuid
from pathlib import Path
from typing import Any

from gegs.data.pairs import load_pair, pair_summary, save_pair
from gegs.types import Pair

DEMO_ID = "demo"
_SAFE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")


def _safe_id(pair_id: str) -> bool:
    return bool(_SAFE_ID.fullmatch(pair_id)) and ".." not in pair_id


class PairStore:
    """Pairs by id. ``get`` raises ``KeyError`` for an unknown id; ``list`` reads summaries only."""

    def __init__(self, home: str | Path, data: str | Path | None = None) -> None:
        self.home = Path(home)
        self.root = self.home / "pairs"
        self.root.mkdir(parents=True, exist_ok=True)
        self.data = Path(data) if data is not None else None
        self._lock = threading.Lock()
        self._demo_lock = threading.Lock()
        self._summaries: dict[tuple[str, float], dict[str, Any]] = {}

    # -- paths ------------------------------------------------------------------------------------
    def _demo_path(self) -> Path:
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
        return sorted((p for p in self.root.glob("*.npz") if p.stem != DEMO_ID),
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
                s = {"name": pair_id, "n_src": 0, "n_tgt": 0, "has_gt": False, "error": str(e)[:300]}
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
        pair.name = pair_id
        return pair

    def add_upload(self, pair: Pair, name: str | None = None) -> str:
        """Save an uploaded pair under a fresh id; returns the id."""
        pair_id = "up-" + uuid.uuid4().hex[:12]
        meta = dict(pair.meta)
        meta["upload_name"] = (name or pair.name or pair_id)[:200]
        save_pair(self.root / f"{pair_id}.npz", Pair(pair.src, pair.tgt, pair.T_gt, meta, name=pair_id))
        return pair_id
