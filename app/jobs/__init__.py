"""The debugger's job system: registration runs queued onto a small thread pool, persisted on disk.

Parts: :mod:`~app.jobs.record` (the :class:`Job` and its statuses), :mod:`~app.jobs.store` (on disk),
:mod:`~app.jobs.manager` (the queue and workers), :mod:`~app.jobs.pipelines` (built pipelines, shared),
:mod:`~app.jobs.observers` (what takes a job's events). Everything is importable from ``app.jobs``.

No HTTP here; ``app.routes`` and ``app.main``'s error handlers map it onto responses (``KeyError`` -> 404,
``ConfigError`` -> 422, :class:`StorageError` -> 507, ...).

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


from app.jobs.manager import DEFAULT_MAX_SECONDS, JobManager, StopSignal
from app.jobs.observers import ClosingObserver, EventRecorder, Observer, recording_check
from app.jobs.pipelines import PipelineCache
from app.jobs.record import (
    ACTIVE,
    FINAL,
    INTERRUPTED,
    STATUSES,
    Job,
    StorageError,
    dumps,
    new_job_id,
    one_line,
    sanitize,
)
from app.jobs.store import PACK_MIN, JobStore

__all__ = ["ACTIVE", "DEFAULT_MAX_SECONDS", "FINAL", "INTERRUPTED", "PACK_MIN", "STATUSES", "ClosingObserver",
           "EventRecorder", "Job", "JobManager", "JobStore", "Observer", "PipelineCache", "StopSignal",
           "StorageError", "dumps", "new_job_id", "one_line", "recording_check", "sanitize"]
