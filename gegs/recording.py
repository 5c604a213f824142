"""A rerun (rerun-sdk 0.41) observer: one ``.rrd`` recording per registration run.

Layout (the world frame is the target's frame):

- ``world/tgt``                  Points3D of the target cloud (colors), logged once.
- ``world/src``                  Points3D of the source cloud in the *source* frame, logged once, under a
                                 ``Transform3D`` on ``world/src`` that is re-logged for every pose (CoarsePose,
                                 RefineStep); the clouds are never re-sent.
- ``world/{src,tgt}/gaussians``  superpoint Gaussians as Ellipsoids3D; half sizes are **1-sigma**
                                 (``sqrt`` of the covariance eigenvalues, times ``sigma``), rotations from the
                                 eigenvectors as xyzw quaternions. The src ones move with the src transform.
- ``world/correspondences/{superpoint,point}``  LineStrips3D, green/red by ``inlier_mask`` when present,
                                 else a red->green ramp of the score. A line spans both frames, so its src end
                                 is mapped into the target frame with the latest *coarse* pose (identity before
                                 one is known); every CoarsePose re-logs the stored lines with the new pose.
                                 Lines are not moved by the fine steps (their change is tiny).
- ``loss/{total,photo,geo}``     Scalars, one per RefineStep (non-finite values are skipped).
- ``world/cameras/{view}``       Pinhole + Transform3D of each fixed render view (RenderViews).
- ``renders/{view}/{src,tgt}``   Images of each RefineStep (``cfg.fine.record_renders = True``).
- ``log``                        TextLog: the pair, each coarse pose, Finished (success, reason), Failed.

Timeline ``iteration``: everything before the fine stage at 0, RefineStep ``k`` at ``k`` (1-based).
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import numpy as np

from gegs.events import (
    CoarsePose,
    Correspondences,
    Event,
    Failed,
    Finished,
    PairLoaded,
    RefineStep,
    RenderViews,
    SuperpointGaussians,
)
from gegs.geometry.se3 import apply

os.environ.setdefault("RERUN_ANALYTICS", "0")

import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from gegs.viz import downsample_idx, ellipsoid_axes, line_colors  # noqa: E402,F401 (re-exported)
from gegs.viz import to_u8 as _u8  # noqa: E402

TIMELINE = "iteration"


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions from GeGS's order (w, x, y, z; ``se3.quat_from_R``) to rerun's (x, y, z, w)."""
    return np.asarray(q)[..., [1, 2, 3, 0]]


def gaussian_ellipsoids(covariances: np.ndarray, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gegs.viz.ellipsoid_axes` as ``rr.Ellipsoids3D`` takes them: (half_sizes (K, 3), quaternions
    (K, 4) xyzw)."""
    half, q = ellipsoid_axes(covariances, sigma)
    return half, wxyz_to_xyzw(q)

log = logging.getLogger(__name__)


def default_blueprint(views: list[str] | tuple[str, ...] = ()) -> rrb.Blueprint:
    """3D view of ``world`` + time series of ``loss`` on top; a grid of the render images below."""
    top = rrb.Horizontal(rrb.Spatial3DView(origin="world", name="world (target frame)"),
                         rrb.TimeSeriesView(origin="loss", name="loss"), column_shares=[2, 1])
    if not views:
        return rrb.Blueprint(rrb.Vertical(top, rrb.Spatial2DView(origin="renders", name="renders"),
                                          row_shares=[3, 1]), collapse_panels=False)
    cells = [rrb.Spatial2DView(origin=f"renders/{v}/{side}", name=f"{v} {side}")
             for v in views for side in ("src", "tgt")]
    return rrb.Blueprint(rrb.Vertical(top, rrb.Grid(*cells, grid_columns=min(2 * len(views), 4)),
                                      row_shares=[3, 2]), collapse_panels=False)


class RerunRecorder:
    """Pipeline observer writing one rerun recording to ``path`` (an ``.rrd`` file).

    With ``grpc_uri`` the same stream also goes to a live viewer. ``close()`` flushes and disconnects
    (idempotent); it runs by itself on Finished/Failed. Events after close are ignored. Usable as a
    context manager.
    """

    def __init__(self, path: str | os.PathLike, *, app_id: str = "gegs", recording_id: str | None = None,
                 max_points: int = 200_000, sigma: float = 1.0, grpc_uri: str | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.max_points = int(max_points)
        self.sigma = float(sigma)
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
        sinks = [rr.FileSink(str(self.path))]
        if grpc_uri:  # also stream to a live viewer (e.g. ``rerun+http://127.0.0.1:9876/proxy``)
            sinks.append(rr.GrpcSink(grpc_uri))
        self.app_id = app_id
        with _blueprint_storage(app_id, default_blueprint()) as storage:
            if storage is None:
                self.rec.set_sinks(*sinks, default_blueprint=default_blueprint())
            else:
                rr.bindings.set_sinks(sinks, default_blueprint=storage, recording=self.rec.to_native())
        self._closed = False
        self._T_coarse = np.eye(4)
        self._corr: dict[str, Correspondences] = {}
        self._views: tuple[str, ...] = ()
        self.n_refine = 0

    # ------------------------------------------------------------------------------------------
    def __call__(self, event: Event) -> None:
        if self._closed:
            return
        handler = getattr(self, f"_on_{type(event).__name__}", None)
        if handler is not None:
            handler(event)
        if isinstance(event, (Finished, Failed)):
            self.close()

    def close(self) -> None:
        """Flush, disconnect the sinks, and free the stream's native threads and buffers."""
        if self._closed:
            return
        self._closed = True
        self.rec.flush()
        self.rec.disconnect()
        _release(self)

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------
    def _t(self, k: int) -> None:
        self.rec.set_time(TIMELINE, sequence=int(k))

    def _pose(self, T: np.ndarray) -> None:
        T = np.asarray(T, np.float64)
        self.rec.log("world/src", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))

    def _cloud(self, entity: str, xyz: np.ndarray, rgb: np.ndarray, seed: int) -> None:
        idx = downsample_idx(len(xyz), self.max_points, seed)
        if idx is not None:
            xyz, rgb = xyz[idx], rgb[idx]
        self.rec.log(entity, rr.Points3D(np.asarray(xyz, np.float32), colors=_u8(rgb), radii=rr.Radius.ui_points(1.5)))

    def _on_PairLoaded(self, ev: PairLoaded) -> None:
        self._t(0)
        self._cloud("world/tgt", ev.tgt_xyz, ev.tgt_rgb, seed=1)
        self._cloud("world/src", ev.src_xyz, ev.src_rgb, seed=0)
        self._pose(np.eye(4))
        self.rec.log("log", rr.TextLog(f"pair {ev.name}: {len(ev.src_xyz)} src / {len(ev.tgt_xyz)} tgt points",
                                       level=rr.TextLogLevel.INFO))

    def _on_SuperpointGaussians(self, ev: SuperpointGaussians) -> None:
        self._t(0)
        half, quat = gaussian_ellipsoids(ev.covariances, self.sigma)
        self.rec.log(f"world/{ev.side}/gaussians",
                     rr.Ellipsoids3D(centers=np.asarray(ev.means, np.float32), half_sizes=half, quaternions=quat,
                                     colors=_u8(ev.rgb), fill_mode=rr.components.FillMode.Solid))

    def _log_corr(self, ev: Correspondences) -> None:
        a = apply(self._T_coarse, np.asarray(ev.src_xyz, np.float64))
        b = np.asarray(ev.tgt_xyz, np.float64)
        strips = np.stack([a, b], axis=1).astype(np.float32)  # (K, 2, 3)
        self.rec.log(f"world/correspondences/{ev.kind}",
                     rr.LineStrips3D(strips, colors=line_colors(ev.scores, ev.inlier_mask),
                                     radii=rr.Radius.ui_points(1.0)))

    def _on_Correspondences(self, ev: Correspondences) -> None:
        self._t(0)
        self._corr[ev.kind] = ev
        self._log_corr(ev)

    def _on_CoarsePose(self, ev: CoarsePose) -> None:
        self._t(0)
        self._T_coarse = np.asarray(ev.T, np.float64)
        self._pose(ev.T)
        for c in self._corr.values():
            self._log_corr(c)
        kept = " - not kept (no tighter than its seed)" if ev.kept is False else ""
        self.rec.log("log", rr.TextLog(f"coarse pose ({ev.method}): {ev.n_inliers} inliers, "
                                       f"ratio {ev.inlier_ratio:.3f}{kept}", level=rr.TextLogLevel.INFO))

    def _on_RenderViews(self, ev: RenderViews) -> None:
        self._t(0)
        for name, V, K in zip(ev.names, ev.viewmats, ev.Ks, strict=True):
            c2w = np.linalg.inv(np.asarray(V, np.float64))
            self.rec.log(f"world/cameras/{name}", rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]),
                         rr.Pinhole(image_from_camera=np.asarray(K, np.float32), width=ev.width, height=ev.height))

    def _on_RefineStep(self, ev: RefineStep) -> None:
        self.n_refine += 1
        self._t(ev.iteration)
        self._pose(ev.T)
        for name, v in (("total", ev.loss_total), ("photo", ev.loss_photo), ("geo", ev.loss_geo)):
            if v is not None and np.isfinite(v):
                self.rec.log(f"loss/{name}", rr.Scalars(float(v)))
        if ev.renders:
            views = tuple(sorted(ev.renders))
            if views != self._views:
                self._views = views
                with _blueprint_storage(self.app_id, default_blueprint(views)) as storage:
                    if storage is None:
                        self.rec.send_blueprint(default_blueprint(views), make_active=True, make_default=True)
                    else:
                        rr.bindings.send_blueprint(storage, True, True, recording=self.rec.to_native())
            for view, (src_img, tgt_img) in ev.renders.items():
                self.rec.log(f"renders/{view}/src", rr.Image(_u8(src_img)))
                self.rec.log(f"renders/{view}/tgt", rr.Image(_u8(tgt_img)))

    def _on_Finished(self, ev: Finished) -> None:
        res = ev.result
        ok = bool(getattr(res, "success", False))
        self.rec.log("log", rr.TextLog(f"finished: success={ok}: {getattr(res, 'reason', '')}",
                                       level=rr.TextLogLevel.INFO if ok else rr.TextLogLevel.WARN))
        T = getattr(res, "transform", None)
        if T is not None:
            self._pose(T)

    def _on_Failed(self, ev: Failed) -> None:
        self.rec.log("log", rr.TextLog(f"failed ({ev.kind}): {ev.error}", level=rr.TextLogLevel.ERROR))


def _release(recorder: RerunRecorder) -> None:
    """Drop a closed recorder's native stream. The SDK keeps every stream in a registry of its own, so
    a dropped Python handle only moves it to an "orphaned" list whose batcher and sink threads (two per
    stream) and buffers live on: a server running one recording per job grew by 2 threads and tens of
    MB per job. ``flush_and_cleanup_orphaned_recordings`` (rerun's bindings) is what empties that list
    (it also clears the process-wide default recording, which GeGS never sets)."""
    rec = recorder.rec
    recorder.rec = None  # type: ignore[assignment]
    del rec  # RecordingStream.__del__ marks it orphaned
    try:
        from rerun import bindings

        bindings.flush_and_cleanup_orphaned_recordings()
    except (ImportError, AttributeError):  # another rerun version: nothing more we can do
        pass
    except Exception:
        log.warning("rerun: could not release a closed recording", exc_info=True)


@contextlib.contextmanager
def _blueprint_storage(app_id: str, blueprint: rrb.Blueprint):
    """A blueprint as the in-memory storage ``set_sinks`` / ``send_blueprint`` take, built on a stream
    we disconnect afterwards. Why: the SDK's own ``default_blueprint=`` path builds one blueprint stream
    per call and never disconnects it, so each recording left 2 native threads running for the process's
    life (measured: +2 threads per job, 137 threads after 20 jobs). This is what rerun 0.41's
    ``create_in_memory_blueprint`` does, plus the disconnect. Yields None when those internals are not
    there (another rerun version); the caller then uses the public API."""
    try:
        from rerun.recording_stream import RecordingStream

        stream = RecordingStream._from_native(rr.bindings.new_blueprint(
            application_id=app_id, make_default=False, make_thread_default=False, default_enabled=True))
        stream.set_time("blueprint", sequence=0)
        blueprint.to_blueprint()._log_to_stream(stream)
        memory = stream.memory_recording()
    except (ImportError, AttributeError, TypeError):
        yield None
        return
    try:
        yield memory.storage
    finally:
        stream.disconnect()
        del memory, stream
