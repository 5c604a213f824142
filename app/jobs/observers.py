"""Observers that take a job's events: :class:`EventRecorder` (to the job's ``events.jsonl``, counted
in ``job.progress``), :class:`ClosingObserver` (a viewer fed through a queue, cleaned up once drained)
and :func:`recording_check` (after the rerun recorder closed: is the recording complete?)."""

from __future__ import annotations

import shutil
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from app.jobs.record import Job, one_line
from gegs.events import Event, QueuedObserver

if TYPE_CHECKING:
    from app.jobs.store import JobStore

Observer = Callable[[Event], None]
MIN_FREE_BYTES = 4 << 20


class EventRecorder:
    """Appends each event of ``job`` to the store and counts it in ``job.progress``, waking the job's
    waiters (``cond``). A write that fails (disk full, read-only home) records the error in ``errors``
    (job id -> one line), asks the job to stop through ``stop(reason)`` and records nothing more."""

    def __init__(self, store: JobStore, job: Job, cond: threading.Condition, errors: dict[str, str],
                 stop: Callable[[str], None]) -> None:
        self.store, self.job, self.cond, self.errors, self.stop = store, job, cond, errors, stop

    def __call__(self, event: Event) -> None:
        job = self.job
        with self.cond:
            if job.id in self.errors:
                return
            try:
                self.store.append_event(job.id, job.progress, event)
            except OSError as e:  # disk full, read-only home: the job stops and ends "failed"
                self.errors[job.id] = one_line(e)
                self.stop(f"could not save the job's events: {one_line(e)}")
                return
            job.progress += 1
            self.cond.notify_all()


class ClosingObserver:
    """An observer run through a queue, with extra clean-up once the queue is drained."""

    def __init__(self, observer, *after) -> None:
        self._q = QueuedObserver(observer)
        self._after = after
        self._obs = observer

    def __call__(self, event) -> None:
        self._q(event)

    def close(self) -> None:
        self._q.close(timeout=120)
        for f in self._after:
            f()

    def __repr__(self) -> str:
        return f"ClosingObserver({self._obs!r})"


def recording_check(job: Job, path: Path) -> None:
    """After a job's recorder closed: a recording written while the disk was (nearly) full may be cut
    short, and rerun's file sink reports no write error to Python, so a missing file or less than
    ``MIN_FREE_BYTES`` free beside it marks the job's recording incomplete (``X-Recording-Complete``)."""
    try:
        ok = path.is_file() and path.stat().st_size > 0 and shutil.disk_usage(path.parent).free >= MIN_FREE_BYTES
    except OSError:
        ok = False
    if not ok:
        job.recording_complete = False
