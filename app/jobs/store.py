"""Jobs on disk (:class:`JobStore`): ``job.json``, the event log ``events.jsonl`` with its line-offset
index, ``result.json``, the renders as PNG files; marks jobs a stopped server left running "interrupted".
The layout is in :mod:`app.jobs`."""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.jobs.record import ACTIVE, INTERRUPTED, Job, StorageError, dumps, new_job_id, one_line
from gegs.events import Event, Failed, RefineStep
from gegs.files import atomic_write

log = logging.getLogger(__name__)

PACK_MIN = 4096  # arrays this large are stored base64-packed in events.jsonl (gegs.events.pack_array)
_RENDER_NAME = re.compile(r"\d{1,6}_[A-Za-z0-9]{1,32}_(src|tgt)\.png")


class JobStore:
    """Jobs on disk under ``home/jobs/<id>/`` (see the module doc), with an in-memory index.

    Thread-safe: one lock per job around its file writes (and reads of ``events.jsonl``)."""

    def __init__(self, home: str | Path) -> None:
        self.home = Path(home)
        self.root = self.home / "jobs"
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._locks: dict[str, threading.RLock] = {}
        self._jobs: dict[str, Job] = {}
        self._offsets: dict[str, list[int]] = {}
        self._load()

    # -- paths and locks --------------------------------------------------------------------------
    def dir(self, job_id: str) -> Path:
        return self.root / job_id

    def lock(self, job_id: str) -> threading.RLock:
        with self._lock:
            lk = self._locks.get(job_id)
            if lk is None:
                lk = self._locks[job_id] = threading.RLock()
            return lk

    def _load(self) -> None:
        for d in sorted(p for p in self.root.iterdir() if p.is_dir()):
            path = d / "job.json"
            if not path.is_file():
                continue
            try:
                job = Job.from_json(json.loads(path.read_text(encoding="utf-8")))
            except (OSError, ValueError, TypeError) as e:
                log.warning("skipping unreadable job %s: %s", path, e)
                continue
            if job.id != d.name:
                log.warning("skipping job %s: its id %r does not match its folder", path, job.id)
                continue
            if job.status in ACTIVE:  # the server stopped while it was queued or running
                job.status = "failed"
                job.error = INTERRUPTED
                job.finished = time.time()
                job.recording_complete = False
                self._jobs[job.id] = job
                try:
                    self._end_interrupted_stream(job)
                    self.save(job)
                except OSError as e:
                    log.warning("job %s: could not mark it interrupted on disk: %s", job.id, e)
            else:
                self._jobs[job.id] = job

    def _end_interrupted_stream(self, job: Job) -> None:
        """Close an interrupted job's event stream with a Failed event, so every reader (SSE, the scene
        replay) ends on what happened instead of waiting on a "running" job. A torn last line (the
        stop cut a write) is ended first, as a line of its own that readers skip."""
        path = self.dir(job.id) / "events.jsonl"
        with self.lock(job.id):
            offsets = self._line_offsets(job.id)
            size = path.stat().st_size if path.is_file() else 0
            if size > (offsets[-1] if offsets else 0):
                with open(path, "ab") as f:
                    f.write(b"\n")
                offsets.append(size + 1)
            self.append_event(job.id, len(offsets), Failed(run_id=job.id, error=INTERRUPTED, kind=INTERRUPTED))
            job.progress = len(offsets)

    # -- jobs -------------------------------------------------------------------------------------
    def create(self, pair_id: str, config: dict[str, Any] | None = None, *, init: list | None = None,
               parent: str | None = None) -> Job:
        """A new queued job, on disk before it is listed; ``StorageError`` (and nothing left behind)
        when its files cannot be written."""
        job = Job(id=new_job_id(), pair_id=pair_id, config=dict(config or {}), init=init, parent=parent)
        try:
            self.dir(job.id).mkdir(parents=True, exist_ok=False)
            self.save(job)
        except OSError as e:
            shutil.rmtree(self.dir(job.id), ignore_errors=True)
            raise StorageError(f"could not create the job's files under {self.root}: {one_line(e)}") from None
        with self._lock:
            self._jobs[job.id] = job
        return job

    def save(self, job: Job) -> None:
        """Write ``job.json`` atomically (tmp + ``os.replace``); the result, once, to ``result.json``."""
        with self.lock(job.id):
            d = self.dir(job.id)
            d.mkdir(parents=True, exist_ok=True)
            meta = job.to_json()
            result = meta.pop("result", None)
            meta["has_result"] = result is not None
            if isinstance(result, dict):  # what the job list shows, without reading result.json back
                meta["summary"] = Job.summarize(result)
            if result is not None and not (d / "result.json").is_file():
                atomic_write(d / "result.json", dumps(result), mode=0o600)
            atomic_write(d / "job.json", dumps(meta), mode=0o600)

    def get(self, job_id: str) -> Job:
        """The job, or ``KeyError``. A finished job's result is read back from ``result.json``."""
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise KeyError(job_id)
        if job.result is None and job.status == "done":
            path = self.dir(job_id) / "result.json"
            if path.is_file():
                try:
                    job.result = json.loads(path.read_text(encoding="utf-8"))
                except (OSError, ValueError) as e:
                    log.warning("unreadable result %s: %s", path, e)
        return job

    def list(self) -> list[Job]:
        """All jobs, newest first. A done job read back from disk carries its verdict (``summary``) for
        the list; job files written before the summary existed get it from ``result.json`` once."""
        with self._lock:
            jobs = list(self._jobs.values())
        for job in jobs:
            if job.status == "done" and job.result is None and job.summary is None:
                try:
                    res = json.loads((self.dir(job.id) / "result.json").read_text(encoding="utf-8"))
                    job.summary = Job.summarize(res)
                except (OSError, ValueError, AttributeError):
                    job.summary = {}
        return sorted(jobs, key=lambda j: j.created, reverse=True)

    def rerun(self, job_id: str) -> Job:
        """A fresh queued job with the same pair and config (the caller queues it)."""
        old = self.get(job_id)
        return self.create(old.pair_id, json.loads(json.dumps(old.config)))

    # -- renders ----------------------------------------------------------------------------------
    def render_path(self, job_id: str, name: str) -> Path:
        """``renders/<name>`` of a job; ``ValueError`` for a name that is not ``<int>_<view>_<src|tgt>.png``."""
        if not _RENDER_NAME.fullmatch(name):
            raise ValueError(f"bad render name {name!r}")
        return self.dir(job_id) / "renders" / name

    def save_renders(self, job_id: str, iteration: int,
                     renders: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, dict[str, str]]:
        """Write one RefineStep's renders as PNGs; returns ``{view: {"src": name, "tgt": name}}``."""
        from PIL import Image

        from gegs.viz import to_u8

        d = self.dir(job_id) / "renders"
        d.mkdir(parents=True, exist_ok=True)
        out: dict[str, dict[str, str]] = {}
        for view, pair in renders.items():
            view_s = re.sub(r"[^A-Za-z0-9]", "", str(view))[:32] or "view"
            out[str(view)] = {}
            for side, img in zip(("src", "tgt"), pair, strict=True):
                name = f"{int(iteration):04d}_{view_s}_{side}.png"
                Image.fromarray(to_u8(img)).save(d / name, optimize=False, compress_level=1)
                out[str(view)][side] = name
        return out

    def load_renders(self, job_id: str, data: dict[str, Any]) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
        """The images of a stored RefineStep record's ``renders`` (None if it has none or they are gone)."""
        from PIL import Image

        refs = data.get("renders")
        if not isinstance(refs, dict):
            return None
        out = {}
        try:
            for view, r in refs.items():
                imgs = [np.asarray(Image.open(self.render_path(job_id, r[side])).convert("RGB")) for side in ("src", "tgt")]
                out[view] = (imgs[0], imgs[1])
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return out or None

    # -- events -----------------------------------------------------------------------------------
    def append_event(self, job_id: str, seq: int, event: Event | dict[str, Any]) -> dict[str, Any]:
        """Append one line ``{"seq", "type", "data"}`` to ``events.jsonl``; returns that record.
        A RefineStep's render images go to PNG files (:meth:`save_renders`), the line names them."""
        if isinstance(event, RefineStep) and event.renders:
            data = dataclasses.replace(event, renders=None).to_json(pack_min=PACK_MIN)
            data["renders"] = self.save_renders(job_id, event.iteration, event.renders)
            rec = {"seq": seq, "type": event.type, "data": data}
        elif isinstance(event, Event):
            rec = {"seq": seq, "type": event.type, "data": event.to_json(pack_min=PACK_MIN)}
        else:
            rec = {"seq": seq, "type": event.get("type", ""), "data": event}
        line = (dumps(rec) + "\n").encode("utf-8")
        with self.lock(job_id):
            offsets = self._line_offsets(job_id)
            with open(self.dir(job_id) / "events.jsonl", "ab") as f:
                start = f.tell()
                f.write(line)
            offsets.append(start + len(line))
        return rec

    def _line_offsets(self, job_id: str) -> list[int]:
        """Byte offsets where each line of ``events.jsonl`` ends (held under the job's lock), so a reader
        resuming after event k seeks there instead of reading the whole history again; built by one scan
        for a job this process did not write."""
        offsets = self._offsets.get(job_id)
        if offsets is None:
            offsets = []
            path = self.dir(job_id) / "events.jsonl"
            if path.is_file():
                pos = 0
                with open(path, "rb") as f:
                    for line in f:
                        pos += len(line)
                        if line.endswith(b"\n"):
                            offsets.append(pos)
            self._offsets[job_id] = offsets
        return offsets

    def raw_events(self, job_id: str, after_seq: int = -1) -> list[tuple[int, bytes]]:
        """``(seq, line)`` of the events with ``seq > after_seq``, unparsed (a torn last line left out)."""
        if job_id not in self._jobs:
            raise KeyError(job_id)
        path = self.dir(job_id) / "events.jsonl"
        with self.lock(job_id):
            if not path.is_file():
                return []
            offsets = self._line_offsets(job_id)
            first = max(after_seq + 1, 0)
            if first >= len(offsets):
                return []
            start = offsets[first - 1] if first > 0 else 0
            with open(path, "rb") as f:
                f.seek(start)
                data = f.read(offsets[-1] - start)
        return list(enumerate(data.splitlines(), start=first))

    def events(self, job_id: str, after_seq: int = -1) -> list[dict[str, Any]]:
        """The events with ``seq > after_seq`` (all by default), in order. Lines before are skipped
        unparsed (``seq`` is the line number); a torn last line is ignored."""
        out: list[dict[str, Any]] = []
        for i, line in self.raw_events(job_id, after_seq):
            try:
                out.append(json.loads(line))
            except ValueError:
                log.warning("job %s: unreadable event line %d", job_id, i)
        return out
