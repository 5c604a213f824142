"""The viser scene of one job: a pipeline observer (in-process) that owns one viser server.

:class:`JobScene` turns events into steps (:mod:`app.scene.history`) and nodes
(:mod:`app.scene.layers`), shows the selected step in one batch, keeps the camera, and reports its
``state()`` to the API; its GUI is :mod:`app.scene.panels`.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from app.scene.history import Step, StepHistory, _finite, coarse_label
from app.scene.layers import COLOR_KEYS, COLOR_MODES, LayersMixin
from app.scene.manual import ManualMixin
from app.scene.panels import PanelsMixin
from gegs.events import (
    Attention,
    CoarsePose,
    Correspondences,
    Event,
    Failed,
    Finished,
    PairLoaded,
    RefineStep,
    SuperpointGaussians,
)
from gegs.geometry.se3 import quat_from_R  # (w, x, y, z): viser's order
from gegs.viz import to_u8

log = logging.getLogger(__name__)

MAX_POINTS = 200_000

_QUIET = threading.Lock()


@contextlib.contextmanager
def _quiet():
    with _QUIET, contextlib.redirect_stdout(io.StringIO()):
        yield


class JobScene(LayersMixin, PanelsMixin, ManualMixin):
    """A viser server showing one job; call it with events (it is a pipeline observer).

    Thread-safe: events arrive on the pipeline's (or a queue's) thread, GUI callbacks on viser's.
    ``first_event_at`` is the wall-clock time the first event reached the scene (for the latency figure).
    """

    def __init__(self, job_id: str, host: str = "127.0.0.1", max_points: int = MAX_POINTS) -> None:
        import viser

        self.job_id = job_id
        self.max_points = int(max_points)
        with _quiet():  # viser prints a banner per server (verbose=False does not stop it); the app logs the port
            self.server = viser.ViserServer(host=host, port=0, label=f"GeGS job {job_id}", verbose=False)
        log.info("job %s: viser scene on %s:%d", job_id, host, self.server.get_port())
        self.port = self.server.get_port()
        self.server.gui.configure_theme(show_share_button=False, control_width="small", control_layout="collapsible")
        self._lock = threading.RLock()
        self.first_event_at: float | None = None
        self.n_events = 0
        self.status = "waiting"
        self.history = StepHistory()  # the steps, the shown one, following, T_gt, the loss rows
        self._corr: dict[str, Correspondences] = {}
        self._atts: dict[str, Attention] = {}  # dropdown label -> the latest event of that map
        self._sp: dict[str, np.ndarray] = {}  # side -> superpoint centers (own frame)
        self._handles: dict[str, Any] = {}
        self._layer_of: dict[str, str] = {}  # handle key -> its layer checkbox
        self._scale = 1.0
        self._own_colors: dict[str, np.ndarray] = {}  # side -> its cloud's colors (uint8), for the color modes
        self._pts: dict[str, np.ndarray] = {}  # side -> the shown points (own frame), for the residual mode
        self._tgt_tree: cKDTree | None = None
        self.residual: dict[str, Any] | None = None
        self._closed = False
        self.n_picks = 0
        self.matches_count: dict[str, tuple[int, int]] = {}  # kind -> (shown, all)
        self._gaussians: dict[str, SuperpointGaussians] = {}  # side -> its event (splats made on demand)
        self._home_view: tuple | None = None  # (eye, look_at, up) that fits the data
        self._match_keys: dict[str, tuple] = {}  # kind -> (filter, count) its line node was made for
        self._init_manual()  # a pinned pose (manual alignment, a comparison) and the picked pairs
        self._build_gui()
        self._handles["src_frame"] = self.server.scene.add_frame("/src", show_axes=False)

    @property
    def steps(self) -> list[Step]:
        """The pose history (``history.steps``)."""
        return self.history.steps

    @property
    def shown(self) -> int:
        """The index of the shown step (-1 before any)."""
        return self.history.shown

    # -- events -----------------------------------------------------------------------------------
    def __call__(self, event: Event) -> None:
        with self._lock:
            if self._closed:
                return
            handler = getattr(self, f"_on_{type(event).__name__}", None)
            if handler is not None:
                handler(event)
            self.n_events += 1
            if self.first_event_at is None:
                self.first_event_at = time.time()

    def _on_PairLoaded(self, ev: PairLoaded) -> None:
        tgt = np.asarray(ev.tgt_xyz, np.float32)
        size = self._draw_clouds(ev)
        if len(tgt):
            self._set_initial_camera(tgt)
        self.status = "running"
        self.history.T_gt = None if ev.T_gt is None else np.asarray(ev.T_gt, np.float64)
        if self.history.T_gt is not None:
            self._draw_ghost(size)
        self._md_status.content = (f"**{ev.name}**: {len(ev.src_xyz):,} source / {len(ev.tgt_xyz):,} target points"
                                   + (" (ground truth known)" if ev.T_gt is not None else ""))
        self._add_step(Step("input (as given)", np.eye(4)))

    def _on_CoarsePose(self, ev: CoarsePose) -> None:
        self._add_step(Step(coarse_label(ev.method, ev.n_inliers, ev.kept), np.asarray(ev.T, np.float64)))

    def _on_RefineStep(self, ev: RefineStep) -> None:
        renders = None
        if ev.renders:
            renders = {v: (to_u8(a), to_u8(b)) for v, (a, b) in ev.renders.items()
                       if isinstance(a, np.ndarray) and isinstance(b, np.ndarray)}
        self._add_step(Step(f"fine iteration {ev.iteration}", np.asarray(ev.T, np.float64), int(ev.iteration),
                            renders or None, _finite(ev.loss_total)))
        self.history.add_loss(ev.iteration, ev.loss_total, ev.loss_photo, ev.loss_geo)
        self._update_plot()

    def _on_Finished(self, ev: Finished) -> None:
        self._update_plot(force=True)
        res = ev.result
        get = (lambda k, d=None: res.get(k, d)) if isinstance(res, dict) else (lambda k, d=None: getattr(res, k, d))
        T = get("transform")
        if self.history.ends_elsewhere(T):
            fine = (get("details") or {}).get("fine") or {}
            polished = fine.get("polish", {}).get("kept")
            self._add_step(self.history.final_step(T, bool(polished), coarse_kept=bool(fine.get("kept_coarse"))))
        ok = bool(get("success", False))
        label = get("outcome") or ("registered" if ok else "not registered")
        conf = get("confidence")
        label += f" {conf:.2f}" if isinstance(conf, int | float) else ""
        self.status = "done"
        metrics = get("metrics") or {}
        extra = ""
        if metrics.get("rre_deg") is not None:
            rte = metrics.get("rte_m")
            extra = f" RRE {metrics['rre_deg']:.3f} deg" + (f", RTE {100 * rte:.2f} cm." if rte is not None else ".")
        self._md_status.content += f"\n\n**{label}**: {get('reason', '')}.{extra}"

    def _on_Failed(self, ev: Failed) -> None:
        self._update_plot(force=True)
        self.status = "failed"
        self._md_status.content += f"\n\n**failed** ({ev.kind}): {ev.error}"

    # -- camera -----------------------------------------------------------------------------------
    def _set_initial_camera(self, tgt: np.ndarray) -> None:
        """Look at the target's centroid from where its scan was taken: a sensor-frame cloud (RGB-D,
        3DMatch fragments, the synthetic scans) has its sensor at the origin, looking along +z with
        -y up (OpenCV); a cloud far from its origin is looked at from outside instead."""
        c = np.median(tgt, axis=0).astype(np.float64)
        d = float(np.linalg.norm(c))
        if 0.05 * self._scale < d < 2.0 * self._scale:
            eye = c * -0.3  # a little behind the sensor, so the scan's edges are in view
        else:
            eye = c + np.array([0.0, -0.5, -1.0]) * self._scale
        self._home_view = (tuple(float(v) for v in eye), tuple(float(v) for v in c), (0.0, -1.0, 0.0))
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = self._home_view

    def fit_camera(self) -> None:
        """Every connected client's camera back to the view that fits the data (the initial one)."""
        with self._lock:
            if self._home_view is None:
                return
            eye, c, up = self._home_view
            with self.server.atomic():
                for client in self.server.get_clients().values():
                    client.camera.up_direction = up
                    client.camera.position = eye
                    client.camera.look_at = c

    def _camera(self) -> dict[str, list[float]] | None:
        """The first connected client's camera (position, look-at): stepping must not move it."""
        for client in self.server.get_clients().values():
            cam = client.camera
            return {"position": np.asarray(cam.position, float).round(6).tolist(),
                    "look_at": np.asarray(cam.look_at, float).round(6).tolist()}
        return None

    # -- steps ------------------------------------------------------------------------------------
    def _add_step(self, step: Step) -> None:
        show = self.history.add(step)
        n = len(self.history)
        if n >= 2:
            self.slider.max = n - 1
            self.slider.disabled = False
        if show is not None and self._pin is None:  # a pinned pose (manual, compared) stays until a step is picked
            self._show(show, move_slider=True)

    def _on_slider(self) -> None:
        with self._lock:
            k = int(self.slider.value)
            if k == self.history.shown:
                return
            self.history.choose(k)
            self._show(k)

    def _show(self, k: int, move_slider: bool = False) -> None:
        """Show step ``k``: one batch of property updates (viser's ``atomic``), so the client never draws a
        half-updated step."""
        with self.server.atomic():
            self._show_now(k, move_slider)

    def _show_now(self, k: int, move_slider: bool) -> None:
        k, step = self.history.show(k)
        if self._pin is not None:  # a step picked: the manual (or compared) pose gives way
            self._stop_manual()
            self._pin = None
        if move_slider and int(self.slider.value) != k:
            self.slider.value = k
        frame = self._handles["src_frame"]
        frame.wxyz = quat_from_R(step.T[:3, :3])
        frame.position = step.T[:3, 3]
        loss = "" if step.loss_total is None else f", loss {step.loss_total:.5g}"
        err = self.history.error(step)
        err = "" if err is None else f"; vs ground truth: RRE {err[0]:.3f} deg, RTE {err[1]:.2f} cm"
        self._md_step.content = f"showing {k} / {len(self.history) - 1}: **{step.label}**{loss}{err}"
        for kind in self._corr:
            self._draw_matches(kind)
        self._draw_attention()
        self._throttled_renders()
        if self.colors.value == COLOR_MODES[2]:
            self._apply_residual()

    # -- API --------------------------------------------------------------------------------------
    def select(self, k: int) -> None:
        """Show step ``k`` (what moving the slider does)."""
        with self._lock:
            self.history.choose(k)
            self._show(k, move_slider=True)

    def state(self) -> dict[str, Any]:
        with self._lock:
            h = self.history
            step = h.current
            return {"job_id": self.job_id, "port": self.port, "status": self.status, "n_events": self.n_events,
                    "first_event_at": self.first_event_at, "n_steps": len(h), "shown": h.shown,
                    "shown_label": step.label if step else None,
                    "src_pose": step.T.tolist() if step else None,
                    "steps": h.labels(), "clients": len(self.server.get_clients()),
                    "step_errors": h.errors(),
                    "attention_query": int(self.query.value), "attention_text": self._md_att.content,
                    "color_mode": next(k for k, v in COLOR_KEYS.items() if v == self.colors.value),
                    "residual": self.residual,
                    "picks": self.n_picks, "camera": self._camera(),
                    "matches_shown": self.matches_shown.value,
                    "matches_count": {k: list(v) for k, v in self.matches_count.items()},
                    "pinned": None if self._pin is None else self._pin[1],
                    "pinned_pose": None if self._pin is None else self._pin[0].tolist(),
                    "manual": self.manual_state()}

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._render_timer is not None:
                self._render_timer.cancel()
        try:
            self.server.stop()
        except Exception:
            log.exception("viser server of job %s did not stop cleanly", self.job_id)
