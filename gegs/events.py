"""Typed pipeline events and the observer plumbing.

The pipeline emits one event per stage result (paper Fig. 2 order) to observers: plain callables
``observer(event) -> None``. The CLI progress bar, the rerun recording (``gegs``) and the viser scene
and SSE stream (``app/``) are all observers; the library never imports them.

The pipeline never waits on a slow observer: wrap it in :class:`QueuedObserver`. An observer that
raises is logged and detached; it never fails the registration.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class Event:
    """Base: every event knows its run, its stage and its wall-clock time."""

    run_id: str = ""
    stage: str = ""
    t: float = field(default_factory=time.time)

    @property
    def type(self) -> str:
        return type(self).__name__

    def to_json(self, pack_min: int | None = None) -> dict[str, Any]:
        """JSON-ready dict (arrays as nested lists, NaN/Inf as None).

        With ``pack_min``, arrays of at least that many elements are packed instead: ``{"dtype":
        "float32"|"int32"|..., "shape": [...], "base64": <little-endian bytes>}`` (the demo pair's
        PairLoaded: 3.7 MB instead of 14.7 MB of digits, and far faster to write). :func:`event_from_json`
        reads both.
        """
        out: dict[str, Any] = {"type": self.type}
        for f in fields(self):
            v = getattr(self, f.name)
            if pack_min is not None and isinstance(v, np.ndarray) and v.size >= pack_min:
                out[f.name] = pack_array(v)
            else:
                out[f.name] = jsonable(v)
        return out


@dataclass(frozen=True, kw_only=True)
class PairLoaded(Event):
    """The two clouds as given (each in its own frame). T_gt is None unless ground truth is known."""

    name: str
    src_xyz: np.ndarray  # (N, 3) float32
    src_rgb: np.ndarray  # (N, 3) float32 in [0, 1]
    tgt_xyz: np.ndarray  # (M, 3)
    tgt_rgb: np.ndarray  # (M, 3)
    T_gt: np.ndarray | None = None  # (4, 4)
    stage: str = "input"


@dataclass(frozen=True, kw_only=True)
class SuperpointGaussians(Event):
    """One 3D Gaussian per superpoint (eq. 4) of one side, in that side's own frame."""

    side: str  # "src" | "tgt"
    means: np.ndarray  # (K, 3)
    covariances: np.ndarray  # (K, 3, 3)
    rgb: np.ndarray  # (K, 3) in [0, 1]
    opacity: np.ndarray  # (K,)
    stage: str = "coarse"


@dataclass(frozen=True, kw_only=True)
class Correspondences(Event):
    """Putative matches. ``src_xyz``/``tgt_xyz`` are the matched positions (each in its own frame) so
    an observer can draw them without keeping the clouds. ``inlier_mask`` only with ground truth."""

    kind: str  # "superpoint" | "point"
    src_idx: np.ndarray  # (K,) int
    tgt_idx: np.ndarray  # (K,) int
    scores: np.ndarray  # (K,) float, higher is better
    src_xyz: np.ndarray  # (K, 3)
    tgt_xyz: np.ndarray  # (K, 3)
    inlier_mask: np.ndarray | None = None  # (K,) bool, from T_gt
    stage: str = "coarse"


@dataclass(frozen=True, kw_only=True)
class Attention(Event):
    """Top-k attention (or, for the training-free matcher, descriptor similarity) of query superpoints."""

    layer: int
    kind: str  # "self" | "cross" (the network's layers) | "match" (its superpoint match scores) | "descriptor"
    side: str  # side of the queries
    query_idx: np.ndarray  # (Q,)
    key_idx: np.ndarray  # (Q, k) indices into the key side's superpoints
    weights: np.ndarray  # (Q, k)
    stage: str = "coarse"


@dataclass(frozen=True, kw_only=True)
class CoarsePose(Event):
    """A coarse pose estimate: the robust estimator's (method 'lgr'/'ransac') and, after it, the
    Gaussian superpoint registration's (method 'gaussian', eq. 6-9)."""

    T: np.ndarray  # (4, 4) src -> tgt
    method: str
    n_inliers: int
    inlier_ratio: float
    stage: str = "coarse"
    kept: bool | None = None  # 'gaussian' only: False when eq. 6-9 did not tighten the fit (T is then the seed's)


@dataclass(frozen=True, kw_only=True)
class RenderViews(Event):
    """The fixed virtual cameras whose renders the RefineStep events carry (``cfg.fine.record_renders``),
    in the target frame; emitted once, before the first such RefineStep."""

    names: tuple[str, ...]  # ("view0", ...), the keys of RefineStep.renders
    viewmats: np.ndarray  # (V, 4, 4) world (target frame) -> camera, OpenCV axes (x right, y down, z forward)
    Ks: np.ndarray  # (V, 3, 3) pinhole intrinsics in pixels
    width: int
    height: int
    stage: str = "fine"


@dataclass(frozen=True, kw_only=True)
class RefineStep(Event):
    """One fine-refinement iteration (eq. 10-17)."""

    iteration: int
    T: np.ndarray
    loss_photo: float
    loss_geo: float
    loss_total: float
    renders: dict[str, tuple[np.ndarray, np.ndarray]] | None = None  # view -> (src_img, tgt_img)
    level: int = 0  # the coarse-to-fine level (0 = coarsest); each level's loss has its own scale
    voxel: float = 0.0  # that level's voxel (m)
    photometric: bool = False  # whether L_photo is part of this level's loss
    stage: str = "fine"


@dataclass(frozen=True, kw_only=True)
class Finished(Event):
    """The run ended with a result. ``result.success`` may be False (then ``result.reason`` says why)."""

    result: Any  # gegs.pipeline.RegistrationResult
    stage: str = "done"


@dataclass(frozen=True, kw_only=True)
class Failed(Event):
    """The run could not complete: bad input, a cancellation or a bug. Not for 'registered but unsure'
    (see Finished).

    ``kind``: what the pipeline emits (``gegs.pipeline``), one of ``"cancelled"`` (a stop request),
    ``"input"`` (bad data or config: a GegsError) and ``"internal"`` (anything else: a bug); app.jobs adds
    ``"interrupted"`` (the server stopped mid-run). The default ``"error"`` is only for events built
    by hand."""

    error: str
    kind: str = "error"
    stage: str = "done"


Observer = Callable[[Event], None]

EVENT_TYPES: dict[str, type[Event]] = {c.__name__: c for c in (
    PairLoaded, SuperpointGaussians, Correspondences, Attention, CoarsePose, RenderViews, RefineStep, Finished,
    Failed)}
_INT_ARRAYS = {"src_idx", "tgt_idx", "query_idx", "key_idx"}


def pack_array(a: np.ndarray) -> dict[str, Any]:
    """A numpy array as ``{"dtype", "shape", "base64"}``: floats as float32 (NaN/Inf kept), ints as int32
    when they fit (else int64), bools as uint8; little-endian, C order."""
    import base64

    a = np.asarray(a)
    if a.dtype.kind == "f":
        a = a.astype("<f4")
    elif a.dtype.kind == "b":
        a = a.astype("u1")
    elif a.dtype.kind in "iu":
        big = a.size and (a.max() > np.iinfo(np.int32).max or a.min() < np.iinfo(np.int32).min)
        a = a.astype("<i8" if big else "<i4")
    dtype = {"f": "float32", "u": "uint8", "i": "int64" if a.dtype.itemsize == 8 else "int32"}[a.dtype.kind]
    return {"dtype": dtype, "shape": list(a.shape), "base64": base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()}


def unpack_array(d: dict[str, Any]) -> np.ndarray:
    """Inverse of :func:`pack_array`."""
    import base64

    dt = {"float32": "<f4", "int32": "<i4", "int64": "<i8", "uint8": "u1"}[d["dtype"]]
    return np.frombuffer(base64.b64decode(d["base64"]), dtype=dt).reshape(d["shape"]).copy()


def event_from_json(d: dict[str, Any]) -> Event:
    """Rebuild an event from :meth:`Event.to_json` output (e.g. a line of a job's events.jsonl), so a
    viewer can replay a stored run. Lists become numpy arrays (nulls -> NaN), ``renders`` and
    ``Finished.result`` stay as given (dicts). Raises ``ValueError`` for an unknown type."""
    cls = EVENT_TYPES.get(str(d.get("type", "")))
    if cls is None:
        raise ValueError(f"unknown event type {d.get('type')!r}; expected one of {sorted(EVENT_TYPES)}")
    kw: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        if isinstance(v, dict) and "base64" in v and "dtype" in v:
            v = unpack_array(v)
            if f.name == "inlier_mask":
                v = v.astype(bool)
        elif isinstance(v, list) and f.name not in ("names",):
            if f.name in _INT_ARRAYS:
                v = np.asarray(v, dtype=np.int64)
            elif f.name == "inlier_mask":
                v = np.asarray(v, dtype=bool)
            else:  # numpy turns None (JSON null) into NaN for float dtypes
                v = np.asarray(v, dtype=np.float64)
        elif f.name == "names" and isinstance(v, list):
            v = tuple(v)
        elif f.type == "float" and v is None:
            v = float("nan")
        kw[f.name] = v
    return cls(**kw)


class Dispatcher:
    """Fans events out to observers; an observer that raises is detached with a log line."""

    def __init__(self, observers: Iterable[Observer] = ()) -> None:
        self._observers = list(observers)

    def add(self, obs: Observer) -> None:
        self._observers.append(obs)

    def __call__(self, event: Event) -> None:
        for obs in list(self._observers):
            try:
                obs(event)
            except Exception:  # never let a viewer kill a registration
                log.exception("observer %r failed on %s; detached", obs, event.type)
                self._observers.remove(obs)


class QueuedObserver:
    """Runs a slow observer on its own thread so the pipeline never waits for it.

    ``close()`` (or the ``Finished``/``Failed`` event followed by ``close``) drains the queue.
    """

    def __init__(self, observer: Observer, maxsize: int = 0) -> None:
        self._obs = observer
        self._q: queue.Queue = queue.Queue(maxsize)
        self._thread = threading.Thread(target=self._loop, daemon=True, name=f"observer-{observer!r}")
        self._thread.start()

    def __call__(self, event: Event) -> None:
        self._q.put(event)

    def _loop(self) -> None:
        while True:
            ev = self._q.get()
            if ev is None:
                return
            try:
                self._obs(ev)
            except Exception:
                log.exception("queued observer %r failed on %s", self._obs, ev.type)

    def close(self, timeout: float | None = None) -> None:
        self._q.put(None)
        self._thread.join(timeout)


def jsonable(v: Any) -> Any:
    """``v`` as strict JSON values: NaN/Inf -> None (recursively), numpy arrays/scalars -> Python, tuples
    -> lists, dict keys -> str, objects with ``to_json`` -> that (sanitized); anything else -> its str."""
    if v is None or isinstance(v, (bool, str, int)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f":
            a = v.astype(np.float64)
            if not np.all(np.isfinite(a)):  # JSON has no NaN/Inf: they become null
                return np.where(np.isfinite(a), a, None).astype(object).tolist()
            return a.tolist()
        return v.tolist()
    if isinstance(v, np.generic):
        return jsonable(v.item())
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if hasattr(v, "to_json"):
        return jsonable(v.to_json())
    return str(v)
