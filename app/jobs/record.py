"""A job's record: the :class:`Job` (status, timestamps, error, result, progress), its statuses, and
the strict-JSON and error-line helpers every part of the job system writes with."""

from __future__ import annotations

import json
import re
import time
import uuid
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from gegs.errors import GegsError, clip_token
from gegs.events import jsonable

STATUSES = ("queued", "running", "done", "failed", "cancelled")
ACTIVE = ("queued", "running")
FINAL = ("done", "failed", "cancelled")
INTERRUPTED = "interrupted"
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


class StorageError(Exception):
    """The job's files could not be written (disk full, read-only home, ...): ``str`` is one line."""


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
    return clip_token(first, 500)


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
    # the result's verdict (success, outcome, confidence, reason), kept in job.json: a job read back from
    # disk is listed without its result (read lazily), and its badge must not fall back to "not registered"
    summary: dict[str, Any] | None = None
    init: list[list[float]] | None = None  # the start pose (4x4, src -> tgt) of a job that skips the coarse stage
    parent: str | None = None  # the job it was started from (refine from a manual pose, a run with another matcher)

    @property
    def is_final(self) -> bool:
        return self.status in FINAL

    def to_json(self) -> dict[str, Any]:
        return sanitize(asdict(self))

    @staticmethod
    def summarize(result: dict[str, Any]) -> dict[str, Any]:
        """The part of a result the job list shows (its verdict), kept in ``job.json``."""
        return {k: result.get(k) for k in ("success", "outcome", "confidence", "reason")}

    def outcome(self) -> dict[str, Any]:
        """What a job means to the user, in one place (the page shows ``label``, ``confidence`` and
        ``reason``): 'registered' / 'uncertain' (refined, not trusted) / 'not registered' (the result's
        reason; its calibrated ``confidence``) for a done job, else 'failed' / 'interrupted' (with the
        error) / 'cancelled' / 'queued' / 'running'."""
        res = self.result if isinstance(self.result, dict) else self.summary if isinstance(self.summary, dict) else {}
        if self.status == "done":
            conf = res.get("confidence")
            conf = float(conf) if isinstance(conf, int | float) else None
            label = res.get("outcome") or ("registered" if res.get("success") else "not registered")
            if label not in ("registered", "uncertain", "not registered"):
                label = "registered" if res.get("success") else "not registered"
            reason = str(res.get("reason", "" if label == "registered" else "no trustworthy pose"))
            if label == "not registered":
                fine = (self.config or {}).get("fine", {})
                if not isinstance(fine, dict) or fine.get("enabled", True):
                    reason += "; fine stage skipped: the coarse stage found no trustworthy pose"
            return {"label": label, "reason": reason, "confidence": conf}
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
