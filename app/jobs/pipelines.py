"""The pipeline cache: one built :class:`~gegs.pipeline.Pipeline` per distinct job config, so a job
whose config was seen before pays no start-up (weights, warm-up)."""

from __future__ import annotations

import json
import threading
from typing import Any

from gegs.config import resolve
from gegs.pipeline import Pipeline


class PipelineCache:
    """The ``size`` most recently used pipelines, keyed by their config (as canonical JSON)."""

    def __init__(self, size: int = 4) -> None:
        self.size = size
        self._pipelines: dict[str, Pipeline] = {}
        self._lock = threading.Lock()

    def get(self, config: dict[str, Any] | None) -> Pipeline:
        """The pipeline for a job config, built once (weights, warm-up) and reused by every job with
        the same config, concurrently too (runs keep their state to themselves; their observers are
        per run). The ``size`` most recently used stay built."""
        cfg = resolve(config)  # the full config: two spellings of one config share a pipeline
        key = json.dumps(cfg.to_dict(), sort_keys=True, default=str)
        with self._lock:
            pipe = self._pipelines.pop(key, None)
            if pipe is None:
                pipe = Pipeline(cfg)
            self._pipelines[key] = pipe  # most recent last
            while len(self._pipelines) > self.size:
                self._pipelines.pop(next(iter(self._pipelines)))
            return pipe

    def __len__(self) -> int:
        with self._lock:
            return len(self._pipelines)
