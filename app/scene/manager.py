"""The viser scenes of the jobs: one per running job, the most recent finished ones kept open, an
evicted (or pre-restart) one rebuilt from the job's stored events.

Why one server per job: viser's scene is shared by every browser on a server, so one server per job
lets two people look at two jobs at once, and closing the server releases the job's scene at once.
A server starts in ~30 ms.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable
from typing import Any

from app.scene.job_scene import JobScene

log = logging.getLogger(__name__)


class SceneManager:
    """The viser scenes of the jobs: at most ``keep`` scenes of finished jobs stay open (oldest closed
    first, releasing their memory and port); scenes of running jobs are never closed under them.

    ``replay(job_id)`` gives a job's scene, rebuilding it from ``events(job_id)`` (the stored JSON
    records) when it is not open (evicted, or from before a restart)."""

    def __init__(self, host: str = "127.0.0.1", keep: int = 4,
                 events: Callable[[str], Iterable[dict[str, Any]]] | None = None,
                 load_renders: Callable[[str, dict[str, Any]], dict | None] | None = None) -> None:
        self.host = host
        self.keep = int(keep)
        self._events = events
        self._load_renders = load_renders
        self._lock = threading.Lock()
        self._scenes: OrderedDict[str, JobScene] = OrderedDict()
        self._active: set[str] = set()

    def create(self, job_id: str) -> JobScene:
        """The scene for a job about to run: an empty one already opened for it (a page that asked while
        the job was queued keeps its URL), else a fresh one (replacing an old one of that id)."""
        with self._lock:
            old = self._scenes.get(job_id)
            if old is not None and old.n_events == 0 and not old._closed:
                self._active.add(job_id)
                return old
        scene = JobScene(job_id, host=self.host)
        with self._lock:
            old = self._scenes.pop(job_id, None)
            self._scenes[job_id] = scene
            self._active.add(job_id)
        if old is not None:
            old.close()
        return scene

    def finished(self, job_id: str) -> None:
        with self._lock:
            self._active.discard(job_id)
        self._evict()

    def get(self, job_id: str) -> JobScene | None:
        with self._lock:
            scene = self._scenes.get(job_id)
            if scene is not None:
                self._scenes.move_to_end(job_id)
            return scene

    def replay(self, job_id: str) -> JobScene:
        scene = self.get(job_id)
        if scene is not None:
            return scene
        if self._events is None:
            raise KeyError(job_id)
        from gegs.events import event_from_json

        records = list(self._events(job_id))  # KeyError for an unknown job
        scene = JobScene(job_id, host=self.host)
        for rec in records:
            data = dict(rec.get("data") or {})
            if rec.get("type") == "RefineStep" and self._load_renders is not None:
                data["renders"] = self._load_renders(job_id, data)
            elif rec.get("type") == "RefineStep":
                data["renders"] = None
            try:
                scene(event_from_json(data))
            except Exception:  # a damaged line must not stop the rest of the replay
                log.exception("job %s: could not replay event %s", job_id, rec.get("seq"))
        with self._lock:
            other = self._scenes.get(job_id)
            if other is None:
                self._scenes[job_id] = scene
        if other is not None:  # someone else replayed it meanwhile
            scene.close()
            return other
        self._evict()
        return scene

    def _evict(self) -> None:
        closing = []
        with self._lock:
            idle = [j for j in self._scenes if j not in self._active]
            while len(idle) > self.keep:
                j = idle.pop(0)
                closing.append(self._scenes.pop(j))
        for s in closing:
            s.close()

    def close(self) -> None:
        with self._lock:
            scenes = list(self._scenes.values())
            self._scenes.clear()
        for s in scenes:
            s.close()

    def __len__(self) -> int:
        with self._lock:
            return len(self._scenes)
