"""The job queue (:class:`JobManager`): jobs submitted, queued onto ``workers`` threads, run through
their pipeline with the job's observers, cancelled or stopped at the time limit, and ended with their
final state saved."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.jobs.observers import EventRecorder, Observer
from app.jobs.pipelines import PipelineCache
from app.jobs.record import ACTIVE, Job, one_line, sanitize
from app.jobs.store import JobStore
from gegs.config import resolve
from gegs.pipeline import Cancelled, Pipeline, check_config
from gegs.types import Pair

log = logging.getLogger(__name__)

DEFAULT_MAX_SECONDS = 600.0  # a job's wall-time limit (gegs-app --job-timeout); it then ends "failed"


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
        self._pipelines = PipelineCache(max_pipelines)
        self._closed = False
        self._threads = [threading.Thread(target=self._worker, name=f"gegs-job-worker-{i}", daemon=True)
                         for i in range(workers)]
        for t in self._threads:
            t.start()

    # -- public -----------------------------------------------------------------------------------
    def submit(self, pair_id: str, config: dict[str, Any] | None = None, *, init: Any = None,
               parent: str | None = None) -> Job:
        """Queue a run. ``init``: a start pose (4x4, src -> tgt; the caller validated it) the pipeline gets
        as ``Pipeline.run(init=...)``, for a config with ``coarse: 'none'``; ``parent``: the job it came
        from (kept on the record). Raises ``ConfigError`` for a bad config and whatever ``pair_loader``
        raises (``KeyError`` for an unknown pair) before anything is queued."""
        if self._closed:
            raise RuntimeError("the job manager is shut down")
        config = dict(config or {})
        # ConfigError for bad keys/values/device/matcher; no warm-up here: the request must answer at once
        check_config(resolve(config))
        pair = self.pair_loader(pair_id)
        job = self.store.create(pair_id, config, init=None if init is None else np.asarray(init, float).tolist(),
                                parent=parent)
        self._enqueue(job, pair)
        return job

    def rerun(self, job_id: str) -> Job:
        """Queue a fresh job with ``job_id``'s pair, config, start pose and parent (e.g. one marked
        "interrupted")."""
        old = self.store.get(job_id)
        return self.submit(old.pair_id, old.config, init=old.init, parent=old.parent)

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
                self._finish_job(job, "cancelled", error="cancelled before it started")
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

    def _finish_job(self, job: Job, status: str, *, error: str | None = None,
                    result: dict[str, Any] | None = None) -> None:
        """Final state change; the caller holds the job's condition."""
        lost = self._persist_errors.pop(job.id, None)
        if lost is not None and status == "done":  # its events are not all on disk: not a complete result
            status, error, result = "failed", f"could not save the job's events: {lost}", None
        job.status = status
        job.error = error
        job.result = result
        job.finished = time.time()
        # False already when the recorder's own check found the recording cut (app.jobs.observers.recording_check)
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
                self._finish_job(job, "failed", error=f"could not save the job: {one_line(e)}")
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
                    t0 = time.perf_counter()
                    pipe = self.pipeline(job.config)
                    waited = time.perf_counter() - t0  # built it, or waited on the server's start-up build
                    init = None if job.init is None else np.asarray(job.init, np.float64)
                    result = pipe.run(pair, init=init, run_id=job.id, cancel=cancel,
                                      observers=[*extra, self._recorder(job)])
                    # the start-up this job paid: its pipeline's build when it built it, else its wait
                    result.timings["startup"] = max(result.timings.get("startup", 0.0), waited)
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
                        self._finish_job(job, "cancelled", error="cancelled")
                    else:  # the time limit, or events that could not be saved
                        self._finish_job(job, "failed", error=cancel.reason)
            except Exception as e:
                log.info("job %s failed: %s", job_id, one_line(e))
                with cond:
                    self._finish_job(job, "failed", error=one_line(e))
            else:
                with cond:
                    self._finish_job(job, "done", result=sanitize(result.to_json()))
        finally:
            if timer is not None:
                timer.cancel()
            with self._lock:
                self._cancels.pop(job_id, None)
                self._pairs.pop(job_id, None)

    def pipeline(self, config: dict[str, Any] | None) -> Pipeline:
        """The pipeline for a job config, built once and shared (:class:`app.jobs.pipelines.PipelineCache`)."""
        return self._pipelines.get(config)

    @property
    def max_pipelines(self) -> int:
        return self._pipelines.size

    @max_pipelines.setter
    def max_pipelines(self, n: int) -> None:
        self._pipelines.size = n

    def _recorder(self, job: Job) -> Observer:
        return EventRecorder(self.store, job, self._cond(job.id), self._persist_errors,
                             lambda why: self._stop(job.id, why))

    def _stop(self, job_id: str, reason: str) -> None:
        """Ask a running job to stop (``reason`` ends up its error unless it was cancelled first)."""
        with self._lock:
            ev = self._cancels.get(job_id)
        if ev is not None:
            ev.stop(reason)
