"""The debugger's job system: registration runs queued onto a small thread pool, persisted on disk.

No HTTP here; ``app.main`` maps it onto routes (``KeyError`` -> 404, ``ConfigError`` -> 422, ...).

Layout under ``home``::

    jobs/<id>/job.json       the Job (status, timestamps, error, progress), written atomically
    jobs/<id>/events.jsonl   one strict-JSON line per pipeline event: {"seq", "type", "data"}; arrays of
                             >= PACK_MIN elements (the clouds) packed as {"dtype", "shape", "base64"}
    jobs/<id>/result.json    RegistrationResult.to_json(), NaN/Inf as null (done jobs only)
    jobs/<id>/renders/       the fine stage's renders as PNG, ``<iteration>_<view>_<src|tgt>.png``; in
                             events.jsonl a RefineStep's ``renders`` is ``{view: {"src": file, "tgt": file}}``
    jobs/<id>/recording.rrd  the rerun recording (written by the app's observer, complete once the job is final)

``seq`` is the 0-based line number in ``events.jsonl``, so an SSE stream resumes after a
``Last-Event-ID`` with :meth:`JobStore.events` / :meth:`JobStore.raw_events` (which seek through an index
of line offsets instead of re-reading the history).

A server that stops mid-run leaves jobs "queued"/"running" on disk; the next :class:`JobStore`
marks them "failed" with error "interrupted" (:meth:`JobStore.rerun` / :meth:`JobManager.rerun`
queue them again).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import queue
import re
import shutil
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from gegs.config import RegistrationConfig
from gegs.errors import GegsError
from gegs.events import Event, Failed, RefineStep, jsonable
from gegs.pipeline import Cancelled, Pipeline, check_config
from gegs.types import Pair

log = logging.getLogger(__name__)

STATUSES = ("queued", "running", "done", "failed", "cancelled")
ACTIVE = ("queued", "running")
FINAL = ("done", "failed", "cancelled")
INTERRUPTED = "interrupted"
DEFAULT_MAX_SECONDS = 600.0  # a job's wall-time limit (gegs-app --job-timeout); it then ends "failed"
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
PACK_MIN = 4096  # arrays this large are stored base64-packed in events.jsonl (gegs.events.pack_array)
_RENDER_NAME = re.compile(r"\d{1,6}_[A-Za-z0-9]{1,32}_(src|tgt)\.png")


class StorageError(Exception):
    """The job's files could not be written (disk full, read-only home, ...): ``str`` is one line."""


class StopSignal(threading.Event):
    """A job's cancel event that also says why it was set (``reason``): the caller ("cancelled"), the
    time limit, or events that could not be saved; the first reason given wins."""

    def __init__(self) -> None:
        super().__init__()
        self.reason = "cancelled"

    def stop(self, reason: str) -> None:
        if not self.is_set():
            self.reason = reason
        self.set()


def new_job_id() -> str:
    return uuid.uuid4().hex[:12]


sanitize = jsonable  # strict JSON values (NaN/Inf -> null); one converter for events and job files


def dumps(v: Any) -> str:
    """Strict JSON (``allow_nan=False``); the fast path skips :func:`sanitize` when it is not needed."""
    try:
        return json.dumps(v, allow_nan=False)
    except (ValueError, TypeError):
        return json.dumps(sanitize(v), allow_nan=False)


def one_line(e: BaseException) -> str:
    """An exception as one bounded line for a job's error and the API (ANSI colors stripped)."""
    msg = _ANSI.sub("", str(e)).strip()  # Open3D colors its errors
    text = f"{type(e).__name__}: {msg}" if not isinstance(e, GegsError) or not msg else msg
    first = text.splitlines()[0] if text else type(e).__name__
    return first[:500]


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass
class Job:
    """One registration run of ``pair_id`` with ``config`` (the dict as submitted)."""

    id: str
    pair_id: str
    config: dict[str, Any] = field(default_factory=dict)
    status: str = "queued"
    created: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    error: str | None = None
    result: dict[str, Any] | None = None
    progress: int = 0  # events seen
    recording_complete: bool | None = None  # None until final; False when the recording may be cut short

    @property
    def is_final(self) -> bool:
        return self.status in FINAL

    def to_json(self) -> dict[str, Any]:
        return sanitize(asdict(self))

    def outcome(self) -> dict[str, str]:
        """What a job means to the user, in one place (the page shows ``label`` and ``reason``):
        'registered' / 'not registered' (ran, but the pose is not trusted: the result's reason) for a done
        job, else 'failed' / 'interrupted' (with the error) / 'cancelled' / 'queued' / 'running'."""
        res = self.result if isinstance(self.result, dict) else {}
        if self.status == "done":
            if res.get("success"):
                return {"label": "registered", "reason": str(res.get("reason", ""))}
            reason = str(res.get("reason", "no trustworthy pose"))
            fine = (self.config or {}).get("fine", {})
            if not isinstance(fine, dict) or fine.get("enabled", True):
                reason += "; fine stage skipped: the coarse stage found no trustworthy pose"
            return {"label": "not registered", "reason": reason}
        if self.status == "failed":
            label = "interrupted" if self.error == INTERRUPTED else "failed"
            return {"label": label, "reason": self.error or ""}
        return {"label": self.status, "reason": self.error or ""}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Job:
        known = {f.name for f in fields(cls)}
        job = cls(**{k: v for k, v in d.items() if k in known})
        if job.status not in STATUSES:
            raise ValueError(f"unknown job status {job.status!r}")
        return job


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
    def create(self, pair_id: str, config: dict[str, Any] | None = None) -> Job:
        """A new queued job, on disk before it is listed; ``StorageError`` (and nothing left behind)
        when its files cannot be written."""
        job = Job(id=new_job_id(), pair_id=pair_id, config=dict(config or {}))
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
            if result is not None and not (d / "result.json").is_file():
                _atomic_write(d / "result.json", dumps(result))
            _atomic_write(d / "job.json", dumps(meta))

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
        """All jobs, newest first."""
        with self._lock:
            jobs = list(self._jobs.values())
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


Observer = Callable[[Event], None]


class JobManager:
    """Runs jobs on ``workers`` threads fed by a ``queue.Queue``.

    Args:
        store: where jobs live.
        pair_loader: ``pair_id -> Pair``; raises ``KeyError`` for an unknown id (at :meth:`submit`).
        workers: threads running registrations at once.
        observers_factory: ``job -> [observer, ...]`` (viser, rerun, ...), called as the job starts. They get
            each event before the event recorder (the scene should not wait for the JSON of a large
            cloud); those with a ``close()`` are closed (drained) before the job is marked final, so a
            final job's recording is complete.
        max_pipelines: pipelines kept built, one per distinct job config (:meth:`pipeline`): a second job
            with a config already seen pays no start-up (weights, warm-up).
    """

    def __init__(self, store: JobStore, pair_loader: Callable[[str], Pair], workers: int = 2,
                 observers_factory: Callable[[Job], list[Observer]] | None = None,
                 max_seconds: float | None = DEFAULT_MAX_SECONDS, max_pipelines: int = 4) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if max_seconds is not None and not max_seconds > 0:
            raise ValueError(f"max_seconds must be > 0 or None, got {max_seconds}")
        self.max_seconds = max_seconds
        self._persist_errors: dict[str, str] = {}
        self.store = store
        self.pair_loader = pair_loader
        self.observers_factory = observers_factory
        self._queue: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._conds: dict[str, threading.Condition] = {}
        self._cancels: dict[str, threading.Event] = {}
        self._pairs: dict[str, Pair] = {}
        self._pipelines: dict[str, Pipeline] = {}
        self._pipe_lock = threading.Lock()
        self.max_pipelines = max_pipelines
        self._closed = False
        self._threads = [threading.Thread(target=self._worker, name=f"gegs-job-worker-{i}", daemon=True)
                         for i in range(workers)]
        for t in self._threads:
            t.start()

    # -- public -----------------------------------------------------------------------------------
    def submit(self, pair_id: str, config: dict[str, Any] | None = None) -> Job:
        """Queue a run. Raises ``ConfigError`` for a bad config and whatever ``pair_loader`` raises
        (``KeyError`` for an unknown pair) before anything is queued."""
        if self._closed:
            raise RuntimeError("the job manager is shut down")
        config = dict(config or {})
        # ConfigError for bad keys/values/device/matcher; no warm-up here: the request must answer at once
        check_config(RegistrationConfig.from_dict(config))
        pair = self.pair_loader(pair_id)
        job = self.store.create(pair_id, config)
        self._enqueue(job, pair)
        return job

    def rerun(self, job_id: str) -> Job:
        """Queue a fresh job with ``job_id``'s pair and config (e.g. one marked "interrupted")."""
        old = self.store.get(job_id)
        return self.submit(old.pair_id, old.config)

    def get(self, job_id: str) -> Job:
        return self.store.get(job_id)

    def list(self) -> list[Job]:
        return self.store.list()

    def events(self, job_id: str, after_seq: int = -1) -> list[dict[str, Any]]:
        return self.store.events(job_id, after_seq)

    def raw_events(self, job_id: str, after_seq: int = -1) -> list[tuple[int, bytes]]:
        return self.store.raw_events(job_id, after_seq)

    def cancel(self, job_id: str) -> Job:
        """A queued job is cancelled at once; a running one when the pipeline next checks (it ends
        "cancelled", or "done" if it finished first). A finished job is returned unchanged."""
        job = self.store.get(job_id)
        with self._cond(job_id):
            if job.status == "queued":
                self._finish(job, "cancelled", error="cancelled before it started")
            elif job.status == "running":
                ev = self._cancels.get(job_id)
                if ev is not None:
                    ev.stop("cancelled")
        return job

    def wait_events(self, job_id: str, after_seq: int = -1, timeout: float | None = 15.0) -> list[dict[str, Any]]:
        """Events with ``seq > after_seq``; blocks up to ``timeout`` seconds until there are some or the
        job ends (then returns what there is, possibly ``[]``)."""
        job = self.store.get(job_id)
        deadline = None if timeout is None else time.monotonic() + timeout
        cond = self._cond(job_id)
        with cond:
            while job.progress - 1 <= after_seq and not job.is_final:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                cond.wait(remaining)
        return self.store.events(job_id, after_seq)

    def wait(self, job_id: str, timeout: float | None = None) -> Job:
        """Block until the job is final (or ``timeout``); returns the job."""
        job = self.store.get(job_id)
        deadline = None if timeout is None else time.monotonic() + timeout
        cond = self._cond(job_id)
        with cond:
            while not job.is_final:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                cond.wait(remaining)
        return job

    def shutdown(self, wait: bool = True, cancel: bool = True) -> None:
        """Stop the workers. With ``cancel`` (default) queued jobs are cancelled and running ones asked
        to stop; otherwise the workers drain the queue first."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if cancel:
            for job in self.store.list():
                if job.status in ACTIVE and job.id in self._conds:
                    self.cancel(job.id)
        for _ in self._threads:
            self._queue.put(None)
        if wait:
            for t in self._threads:
                t.join()

    # -- internals --------------------------------------------------------------------------------
    def _cond(self, job_id: str) -> threading.Condition:
        with self._lock:
            c = self._conds.get(job_id)
            if c is None:
                c = self._conds[job_id] = threading.Condition(self.store.lock(job_id))
            return c

    def _enqueue(self, job: Job, pair: Pair) -> None:
        with self._lock:
            self._pairs[job.id] = pair
            self._cancels[job.id] = StopSignal()
        self._cond(job.id)
        self._queue.put(job.id)

    def _finish(self, job: Job, status: str, *, error: str | None = None,
                result: dict[str, Any] | None = None) -> None:
        """Final state change; the caller holds the job's condition."""
        lost = self._persist_errors.pop(job.id, None)
        if lost is not None and status == "done":  # its events are not all on disk: not a complete result
            status, error, result = "failed", f"could not save the job's events: {lost}", None
        job.status = status
        job.error = error
        job.result = result
        job.finished = time.time()
        # False already when the recorder's own check found the recording cut (app.main.recording_check)
        job.recording_complete = job.recording_complete is not False and lost is None
        try:
            self.store.save(job)
        except Exception as e:
            log.exception("job %s: could not save its final state", job.id)
            if job.status == "done":  # never report a result that is not on disk
                job.status, job.result = "failed", None
                job.error = f"could not save the result: {one_line(e)}"
            job.recording_complete = False
            try:
                self.store.save(job)
            except Exception:
                pass  # the job stays "failed" in memory; after a restart it reads "interrupted"
        self._cond(job.id).notify_all()
        with self._lock:
            self._pairs.pop(job.id, None)

    def _worker(self) -> None:
        while True:
            job_id = self._queue.get()
            if job_id is None:
                return
            try:
                self._run(job_id)
            except Exception:  # a bug here must not kill the worker
                log.exception("job %s: worker error", job_id)

    def _run(self, job_id: str) -> None:
        job = self.store.get(job_id)
        cond = self._cond(job_id)
        with self._lock:
            pair = self._pairs.get(job_id)
            cancel = self._cancels.get(job_id) or StopSignal()
        with cond:
            if job.status != "queued":  # cancelled while queued
                return
            job.status = "running"
            job.started = time.time()
            try:
                self.store.save(job)
            except OSError as e:
                self._finish(job, "failed", error=f"could not save the job: {one_line(e)}")
                return
            cond.notify_all()
        timer = None
        if self.max_seconds is not None:
            limit = self.max_seconds
            timer = threading.Timer(limit, cancel.stop, args=(f"ran past the time limit of {limit:g} s",))
            timer.daemon = True
            timer.start()
        try:
            try:
                if pair is None:
                    pair = self.pair_loader(job.pair_id)
                extra = list(self.observers_factory(job)) if self.observers_factory is not None else []
                try:
                    pipe = self.pipeline(job.config)
                    result = pipe.run(pair, run_id=job.id, cancel=cancel, observers=[*extra, self._recorder(job)])
                finally:
                    for obs in extra:
                        close = getattr(obs, "close", None)
                        if callable(close):
                            try:
                                close()
                            except Exception:
                                log.exception("job %s: observer %r did not close cleanly", job_id, obs)
            except Cancelled:
                with cond:
                    if cancel.reason == "cancelled":
                        self._finish(job, "cancelled", error="cancelled")
                    else:  # the time limit, or events that could not be saved
                        self._finish(job, "failed", error=cancel.reason)
            except Exception as e:
                log.info("job %s failed: %s", job_id, one_line(e))
                with cond:
                    self._finish(job, "failed", error=one_line(e))
            else:
                with cond:
                    self._finish(job, "done", result=sanitize(result.to_json()))
        finally:
            if timer is not None:
                timer.cancel()
            with self._lock:
                self._cancels.pop(job_id, None)
                self._pairs.pop(job_id, None)

    def pipeline(self, config: dict[str, Any] | None) -> Pipeline:
        """The pipeline for a job config, built once (weights, warm-up) and reused by every job with
        the same config, concurrently too (runs keep their state to themselves; their observers are
        per run). The ``max_pipelines`` most recently used stay built."""
        key = json.dumps(config or {}, sort_keys=True, default=str)
        with self._pipe_lock:
            pipe = self._pipelines.pop(key, None)
            if pipe is None:
                pipe = Pipeline(RegistrationConfig.from_dict(config))
            self._pipelines[key] = pipe  # most recent last
            while len(self._pipelines) > self.max_pipelines:
                self._pipelines.pop(next(iter(self._pipelines)))
            return pipe

    def _recorder(self, job: Job) -> Observer:
        cond = self._cond(job.id)

        def record(event: Event) -> None:
            with cond:
                if job.id in self._persist_errors:
                    return
                try:
                    self.store.append_event(job.id, job.progress, event)
                except OSError as e:  # disk full, read-only home: the job stops and ends "failed"
                    self._persist_errors[job.id] = one_line(e)
                    with self._lock:
                        ev = self._cancels.get(job.id)
                    if ev is not None:
                        ev.stop(f"could not save the job's events: {one_line(e)}")
                    return
                job.progress += 1
                cond.notify_all()

        return record
