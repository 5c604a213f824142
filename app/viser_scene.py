"""The viser scene of a job: an observer of pipeline events (in-process), one viser server per job.

Why one server per job: viser's scene is shared by every browser on a server, so one server per job
lets two people look at two jobs at once, and closing the server releases the job's scene at once.
A server starts in ~30 ms; :class:`SceneManager` keeps the scenes of running jobs and the most recent
finished ones, and rebuilds an evicted or pre-restart scene from the job's ``events.jsonl``.

Scene tree (the world frame is the target's frame)::

    /tgt/cloud  /tgt/gaussians          the target cloud and its superpoint Gaussians (splats)
    /src                                a frame holding the source pose of the selected step
    /src/cloud  /src/gaussians          the source cloud and Gaussians in the *source* frame (never re-sent)
    /matches/superpoint  /matches/point correspondences; green/red by ground truth, else a score ramp
    /attention/{lines,keys}             the picked superpoint's top-k keys (width/size ~ weight)
    /cameras/view{k}                    the fixed render views, showing the selected step's source render

GUI: a "Step" slider over the pose history [input, coarse (estimator), coarse (Gaussian registration),
fine iteration 1..N] that moves ``/src`` and swaps the renders without re-sending any cloud; the loss
plot (x = fine iteration); layer toggles; attention picking (a number, or click near a superpoint).
"""

from __future__ import annotations

import base64
import contextlib
import io
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from gegs import metrics
from gegs.events import (
    Attention,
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
from gegs.geometry.se3 import apply, quat_from_R  # (w, x, y, z): viser's order
from gegs.viz import downsample_idx, line_colors, point_spacing, to_u8

log = logging.getLogger(__name__)

MAX_POINTS = 200_000
COLOR_MODES = ("own colors", "source orange / target blue", "residual (source to target)")
COLOR_KEYS = {"own": COLOR_MODES[0], "two": COLOR_MODES[1], "residual": COLOR_MODES[2]}  # the API's names
RESIDUAL_BINS_CM = (0.5, 1.0, 2.0, 5.0, 10.0)  # histogram edges shown beside the heat map
FLAT = {"src": (255, 180, 0), "tgt": (0, 166, 237)}  # Open3D's draw_registration_result colors
TOP_N = 100  # match lines drawn by default (the best by score)
MATCH_FILTERS = (f"top {TOP_N} by score", "all", "true matches only (ground truth)")
TOP_K = 8
LAYERS = (("src_cloud", "source cloud", True), ("tgt_cloud", "target cloud", True),
          ("src_gaussians", "source Gaussians", False), ("tgt_gaussians", "target Gaussians", False),
          ("superpoint_matches", "superpoint matches", True), ("point_matches", "point matches", False),
          ("attention", "attention", True), ("cameras", "virtual cameras", False),  # frustums cover the data
          ("gt_ghost", "ground-truth source (ghost)", False))
GHOST = (150, 255, 150)  # the source at its ground-truth pose: pale green, a color no other mode uses


DIFF_GAIN = 3  # the difference image's contrast: a 0.1 color gap shows at 0.3


def render_pane(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """(H, 3W + 4, 3) uint8: the source render, the target render and |source - target| x DIFF_GAIN, side
    by side with 2 px white gaps, so a misaligned step shows as bright edges in the third panel. Pixels
    only one cloud covers (the other black: the renders are premultiplied on black) are grey: there is
    nothing to compare there."""
    diff = np.clip(np.abs(src.astype(np.int16) - tgt.astype(np.int16)) * DIFF_GAIN, 0, 255).astype(np.uint8)
    one_side = (src.max(axis=-1) == 0) | (tgt.max(axis=-1) == 0)
    diff[one_side] = 128
    gap = np.full((src.shape[0], 2, 3), 255, np.uint8)
    return np.concatenate([src, gap, tgt, gap, diff], axis=1)


def _png_b64(img: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, np.uint8)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


_SERIES = ({"label": "iteration"}, {"label": "total", "stroke": "#222", "width": 2},
           {"label": "photo", "stroke": "#d62728", "width": 1}, {"label": "geo", "stroke": "#1f77b4", "width": 1})


_QUIET = threading.Lock()


@contextlib.contextmanager
def _quiet():
    with _QUIET, contextlib.redirect_stdout(io.StringIO()):
        yield


@dataclass
class Step:
    """One entry of the pose history the slider walks."""

    label: str
    T: np.ndarray  # (4, 4) src -> tgt
    iteration: int = 0  # fine iteration (0 before the fine stage)
    renders: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    loss_total: float | None = None


class JobScene:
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
        self.steps: list[Step] = []
        self.shown = -1
        self._follow = True
        self._losses: list[tuple[int, float, float, float]] = []
        self._corr: dict[str, Correspondences] = {}
        self._atts: dict[str, Attention] = {}  # dropdown label -> the latest event of that map
        self._sp: dict[str, np.ndarray] = {}  # side -> superpoint centers (own frame)
        self._handles: dict[str, Any] = {}
        self._layer_of: dict[str, str] = {}  # handle key -> its layer checkbox
        self._scale = 1.0
        self._T_gt: np.ndarray | None = None  # with ground truth, every step shows its own RRE / RTE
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
        self._build_gui()
        self._handles["src_frame"] = self.server.scene.add_frame("/src", show_axes=False)

    # -- GUI --------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        self._md_status = gui.add_markdown(f"**Job `{self.job_id}`**: waiting for events")
        with gui.add_folder("Step"):
            self.slider = gui.add_slider("step", min=0, max=1, step=1, initial_value=0, disabled=True,
                                         hint="pose history: input, coarse, then each fine iteration")
            self._md_step = gui.add_markdown("showing: -")
            self._fit = gui.add_button("fit to data", hint="the camera back to the view of the whole target")
            self._fit.on_click(lambda _: self.fit_camera())
        self.slider.on_update(lambda _: self._on_slider())
        # closed by default: the page draws the same loss (one chart in view); open here for the scene's own tab
        self._loss_folder = gui.add_folder("Loss", expand_by_default=False)
        self.plot = None
        self._plot_at = 0.0
        with self._loss_folder:
            self._md_loss = gui.add_markdown("the loss curve appears with the fine stage")
        with gui.add_folder("Layers"):
            self.colors = gui.add_dropdown("colors", COLOR_MODES, initial_value=COLOR_MODES[0],
                                           hint="'source orange / target blue' (Open3D's draw_registration_result "
                                                "convention) makes a misalignment visible; the default for grey pairs")
            self.colors.on_update(lambda _: self._apply_colors())
            self.res_thresh = gui.add_slider("inlier threshold (cm)", min=0.2, max=20.0, step=0.1, initial_value=2.0,
                                             hint="residual mode: source points farther than this from the target "
                                                  "are shown magenta; the inlier fraction and RMSE below update")
            self.res_thresh.on_update(lambda _: self._apply_colors())
            self._md_res = gui.add_markdown("")
            self.layers = {}
            for key, label, on in LAYERS:
                cb = gui.add_checkbox(label, on)
                cb.on_update(lambda _, k=key: self._apply_visibility(k))
                self.layers[key] = cb
            self.matches_shown = gui.add_dropdown(
                "matches shown", MATCH_FILTERS, initial_value=MATCH_FILTERS[0],
                hint=f"all matches cover the data (over a thousand lines): the {TOP_N} best by score, every one, or "
                     "only those the ground truth calls true")
            self.matches_shown.on_update(lambda _: self._redraw_matches())
            self._md_matches = gui.add_markdown("")
        with gui.add_folder("Attention"):
            self.att_sel = gui.add_dropdown("map", ("none yet",), disabled=True,
                                            hint="which attention (layer, kind, query side) to show")
            self.att_sel.on_update(lambda _: self._draw_attention())
            self.query = gui.add_number("query superpoint", -1, min=-1, step=1,
                                        hint="-1: none. Or click 'pick' then click near a superpoint of the query side")
            self.query.on_update(lambda _: self._draw_attention())
            self.pick = gui.add_button("pick in scene")
            self.pick.on_click(lambda ev: self._start_pick(ev.client))
            self._md_att = gui.add_markdown("")
        self._renders_folder = gui.add_folder("Renders", expand_by_default=False)
        with self._renders_folder:
            self._md_renders = gui.add_markdown("renders appear with the fine stage")
            self._render_imgs: dict[str, Any] = {}  # view -> its markdown handle
            self.render_panes: dict[str, np.ndarray] = {}  # view -> the pane it shows (uint8)
            self._renders_shown: dict | None = None  # the renders the panel shows (skip re-sending them)
            self._renders_sent_at = -1e9
            self._render_timer: threading.Timer | None = None

    def _apply_colors(self) -> None:
        """Both clouds in their own colors, one flat color per cloud, or the residual heat map on the
        source (assigned on the existing handles)."""
        with self._lock:
            mode = self.colors.value
            if mode == COLOR_MODES[2]:
                self._apply_residual()
                return
            self.residual = None
            self._md_res.content = ""
            own = mode == COLOR_MODES[0]
            with self.server.atomic():
                for side in ("src", "tgt"):
                    h = self._handles.get(f"{side}_cloud")
                    if h is not None and side in self._own_colors:
                        c = self._own_colors[side]
                        h.colors = c if own else np.broadcast_to(np.asarray(FLAT[side], np.uint8), c.shape).copy()

    def _apply_residual(self) -> None:
        """The view a registration debugger exists for: each shown source point colored by its distance
        to the target after the shown step's pose (blue 0 -> yellow at the threshold), points beyond the
        threshold magenta, the target light grey; the inlier fraction, the inliers' RMSE and a histogram
        in the panel (and in :meth:`state`). Recomputed on each step, mode or threshold change."""
        src, tgt = self._pts.get("src"), self._pts.get("tgt")
        h_src, h_tgt = self._handles.get("src_cloud"), self._handles.get("tgt_cloud")
        if src is None or tgt is None or h_src is None or not len(src) or not len(tgt):
            return
        if self._tgt_tree is None:
            self._tgt_tree = cKDTree(tgt)
        step = self.steps[self.shown] if 0 <= self.shown < len(self.steps) else None
        T = step.T if step is not None else np.eye(4)
        d, _ = self._tgt_tree.query(apply(T, src.astype(np.float64)), k=1, workers=-1)
        tau = float(self.res_thresh.value) / 100.0
        inl = d < tau
        t = np.clip(d / max(tau, 1e-9), 0.0, 1.0)[:, None]
        blue, yellow = np.array([40, 90, 220.0]), np.array([250, 220, 40.0])
        col = (blue * (1 - t) + yellow * t).astype(np.uint8)
        col[~inl] = (230, 30, 200)
        cm = d * 100
        edges = (0.0, *RESIDUAL_BINS_CM, np.inf)
        hist = np.histogram(cm, bins=edges)[0]
        rmse = float(np.sqrt(np.mean(cm[inl] ** 2))) if inl.any() else None
        self.residual = {"threshold_cm": round(tau * 100, 3), "inlier_fraction": float(inl.mean()),
                         "rmse_cm": rmse, "median_cm": float(np.median(cm)), "n": int(len(d)),
                         "histogram": {"edges_cm": list(edges[:-1]), "counts": hist.tolist()},
                         "step": self.shown}
        with self.server.atomic():
            h_src.colors = col
            if h_tgt is not None:
                h_tgt.colors = np.broadcast_to(np.asarray((200, 200, 200), np.uint8), (len(tgt), 3)).copy()
        rows = [f"{lo:g}-{hi:g} cm {'#' * int(round(30 * n / len(d)))} {n / len(d):.0%}"
                for lo, hi, n in zip(edges[:-1], edges[1:], hist, strict=True)]
        self._md_res.content = (f"**inliers < {tau * 100:g} cm: {inl.mean():.1%}**, their RMSE "
                                f"{'-' if rmse is None else f'{rmse:.2f}'} cm, median distance {np.median(cm):.2f} cm"
                                "\n\n```\n" + "\n".join(rows) + "\n```")

    def set_colors(self, mode: str, threshold_cm: float | None = None) -> None:
        """The API's color control (``mode``: a key of COLOR_KEYS); what the page's select does."""
        with self._lock:
            if threshold_cm is not None:
                self.res_thresh.value = float(np.clip(threshold_cm, 0.2, 20.0))
            self.colors.value = COLOR_KEYS[mode]
            self._apply_colors()

    def _apply_visibility(self, layer: str | None = None) -> None:
        """Show or hide the nodes of ``layer`` (all layers when None) as its checkbox says."""
        with self._lock:
            for key, lay in self._layer_of.items():
                if layer is None or lay == layer:
                    self._handles[key].visible = bool(self.layers[lay].value)
            for side in ("src", "tgt"):
                if layer in (None, f"{side}_gaussians"):
                    self._add_gaussians(side)
            if layer == "cameras" and self.layers["cameras"].value and 0 <= self.shown < len(self.steps):
                self._renders_shown = None  # the frustums' images were not sent while they were hidden
                self._show_renders(self.steps[self.shown])

    def _put(self, key: str, handle: Any, layer: str | None = None) -> None:
        """Keep ``handle`` under ``key`` (in ``layer``); viser already dropped the older node of that name."""
        self._handles[key] = handle
        if layer is not None:
            self._layer_of[key] = layer
            handle.visible = bool(self.layers[layer].value)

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
        sc = self.server.scene
        tgt = np.asarray(ev.tgt_xyz, np.float32)
        self._scale = float(np.linalg.norm(np.ptp(tgt, axis=0))) if len(tgt) else 1.0
        spacing = point_spacing(tgt)
        size = 1.2 * spacing
        # nearest-neighbour distances between two samplings of one surface are ~half their spacing:
        # a default threshold of twice the spacing calls a well-aligned point an inlier
        self.res_thresh.value = float(np.clip(round(200 * spacing, 1), 0.2, 20.0))
        for side, xyz, rgb, seed in (("tgt", ev.tgt_xyz, ev.tgt_rgb, 1), ("src", ev.src_xyz, ev.src_rgb, 0)):
            idx = downsample_idx(len(xyz), self.max_points, seed)
            x = np.asarray(xyz if idx is None else xyz[idx], np.float32)
            c = to_u8(rgb if idx is None else rgb[idx])
            h = sc.add_point_cloud(f"/{side}/cloud", x, c, point_size=size, point_shape="rounded",
                                   precision="float32")
            self._put(f"{side}_cloud", h, f"{side}_cloud")
            self._own_colors[side] = np.asarray(c, np.uint8)
            self._pts[side] = x
        self._tgt_tree = None
        grey = all(float(np.ptp(np.asarray(rgb, np.float32), axis=0).max(initial=0.0)) < 1e-6
                   for rgb in (ev.src_rgb, ev.tgt_rgb))
        if grey:  # no colors to look at: the two-color mode is the one that shows anything
            self.colors.value = COLOR_MODES[1]
        self._apply_colors()
        if len(tgt):
            self._set_initial_camera(tgt)
        self.status = "running"
        self._T_gt = None if ev.T_gt is None else np.asarray(ev.T_gt, np.float64)
        if self._T_gt is not None:
            # a layer, not a step: it stays in place while the slider moves, so any step can be compared
            # with where the source should be (a step would show the truth only instead of the step)
            ghost = apply(self._T_gt, self._pts["src"]).astype(np.float32)
            h = sc.add_point_cloud("/gt_ghost", ghost, np.broadcast_to(np.asarray(GHOST, np.uint8), ghost.shape).copy(),
                                   point_size=0.6 * size, point_shape="rounded", precision="float32")
            self._put("gt_ghost", h, "gt_ghost")
        self._md_status.content = (f"**{ev.name}**: {len(ev.src_xyz):,} source / {len(ev.tgt_xyz):,} target points"
                                   + (" (ground truth known)" if ev.T_gt is not None else ""))
        self._add_step(Step("input (as given)", np.eye(4)))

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

    def _on_SuperpointGaussians(self, ev: SuperpointGaussians) -> None:
        means = np.asarray(ev.means, np.float32)
        self._sp[ev.side] = means
        if not len(means):
            return
        self._gaussians[ev.side] = ev
        self._add_gaussians(ev.side)

    def _add_gaussians(self, side: str) -> None:
        """The superpoint Gaussians of ``side`` as splats, made when their layer is first turned on.

        Why lazily (measured with a 0.1 s prev/next script in Chromium): a splat node in the scene, even
        hidden, made viser 1.1's client log "computeBoundingSphere(): Computed radius is NaN" once a page
        (all the splat data is finite; the NaN arises in the client). The layers are off by default, so
        the default page now has no splat node and no such error."""
        ev = self._gaussians.get(side)
        key = f"{side}_gaussians"
        if ev is None or key in self._handles or not self.layers[key].value:
            return
        op = np.clip(np.asarray(ev.opacity, np.float32).reshape(-1, 1), 0, 1) * 0.8
        h = self.server.scene.add_gaussian_splats(f"/{side}/gaussians", centers=np.asarray(ev.means, np.float32),
                                                  covariances=np.asarray(ev.covariances, np.float32),
                                                  rgbs=np.clip(np.asarray(ev.rgb, np.float32), 0, 1), opacities=op)
        self._put(key, h, key)

    def _on_Correspondences(self, ev: Correspondences) -> None:
        self._corr[ev.kind] = ev
        self._draw_matches(ev.kind)

    def _on_Attention(self, ev: Attention) -> None:
        """Keep one map per (kind, layer, side); the dropdown picks which one is drawn. The training-free
        matcher sends one 'descriptor' map (similarity of a superpoint's descriptor to the other side's);
        the learned network sends its self/cross attention layers through the same event."""
        what = {"descriptor": "descriptor similarity", "match": "superpoint match scores"}.get(
            ev.kind, f"{ev.kind} attention, layer {ev.layer}")
        label = f"{what} ({ev.side} queries)"
        first = not self._atts
        self._atts[label] = ev
        self.att_sel.options = tuple(self._atts)
        self.att_sel.disabled = len(self._atts) < 2
        if first:
            self.att_sel.value = label
            best = self._corr.get("superpoint")
            if int(self.query.value) < 0 and len(ev.query_idx):
                on_src = best is not None and len(best.src_idx) and ev.side == "src"
                self.query.value = int(best.src_idx[int(np.argmax(best.scores))]) if on_src else int(ev.query_idx[0])
        self._draw_attention()

    def _on_CoarsePose(self, ev: CoarsePose) -> None:
        label = {"gaussian": "coarse (Gaussian registration, eq. 6-9)"}.get(ev.method, f"coarse ({ev.method})")
        if ev.kept is False:  # shown as what happened: the step ran, its pose was not kept
            label += " - not kept (no tighter than its seed; seed pose shown)"
        self._add_step(Step(f"{label}: {ev.n_inliers} inliers", np.asarray(ev.T, np.float64)))

    def _on_RenderViews(self, ev: RenderViews) -> None:
        fy = float(ev.Ks[0][1, 1])
        fov = 2.0 * np.arctan(0.5 * ev.height / fy)
        for name, V in zip(ev.names, ev.viewmats, strict=True):
            c2w = np.linalg.inv(np.asarray(V, np.float64))
            h = self.server.scene.add_camera_frustum(f"/cameras/{name}", fov=float(fov),
                                                     aspect=ev.width / ev.height, scale=0.03 * self._scale,
                                                     color=(250, 160, 20), wxyz=quat_from_R(c2w[:3, :3]),
                                                     position=c2w[:3, 3])
            self._put(f"camera_{name}", h, "cameras")

    def _on_RefineStep(self, ev: RefineStep) -> None:
        renders = None
        if ev.renders:
            renders = {v: (to_u8(a), to_u8(b)) for v, (a, b) in ev.renders.items()
                       if isinstance(a, np.ndarray) and isinstance(b, np.ndarray)}
        self._add_step(Step(f"fine iteration {ev.iteration}", np.asarray(ev.T, np.float64), int(ev.iteration),
                            renders or None, _finite(ev.loss_total)))
        self._losses.append((int(ev.iteration), _nan(ev.loss_total), _nan(ev.loss_photo), _nan(ev.loss_geo)))
        self._update_plot()

    def _update_plot(self, force: bool = False) -> None:
        """Redraw the loss plot (x: fine iteration). Two viser 1.1.1 client quirks shape this: a uPlot
        whose ``data`` is replaced while a browser is connected is not redrawn (so the plot is re-created,
        at most every 0.5 s and once at the end), and a series holding NaN draws nothing (so only the
        terms that were computed are plotted; the photometric one is off where the geometry is well
        constrained, see FineConfig.photometric)."""
        if not self._losses or (not force and time.monotonic() - self._plot_at < 0.5):
            return
        self._plot_at = time.monotonic()
        a = np.asarray(self._losses, np.float64)
        cols = [0] + [i for i in (1, 2, 3) if np.isfinite(a[:, i]).all()]
        old = self.plot
        with self._loss_folder:
            self.plot = self.server.gui.add_uplot(
                data=tuple(a[:, i] for i in cols), series=tuple(_SERIES[i] for i in cols),
                scales={"x": {"time": False}}, aspect=1.6, title="fine-stage loss",
                order=old.order if old is not None else None)
        if old is not None:
            old.remove()
        self._md_loss.content = f"{len(a)} iterations; last total loss {a[-1, 1]:.5g}"

    def _on_Finished(self, ev: Finished) -> None:
        self._update_plot(force=True)
        res = ev.result
        get = (lambda k, d=None: res.get(k, d)) if isinstance(res, dict) else (lambda k, d=None: getattr(res, k, d))
        T = get("transform")
        if T is not None and self.steps and not np.allclose(np.asarray(T, np.float64), self.steps[-1].T):
            polished = ((get("details") or {}).get("fine") or {}).get("polish", {}).get("kept")
            label = "final (1 cm colored-ICP polish, kept)" if polished else "final (best iterate)"
            self._add_step(Step(label, np.asarray(T, np.float64), self.steps[-1].iteration))
        ok = bool(get("success", False))
        self.status = "done"
        metrics = get("metrics") or {}
        extra = ""
        if metrics.get("rre_deg") is not None:
            rte = metrics.get("rte_m")
            extra = f" RRE {metrics['rre_deg']:.3f} deg" + (f", RTE {100 * rte:.2f} cm." if rte is not None else ".")
        self._md_status.content += f"\n\n**{'registered' if ok else 'not registered'}**: {get('reason', '')}.{extra}"

    def _on_Failed(self, ev: Failed) -> None:
        self._update_plot(force=True)
        self.status = "failed"
        self._md_status.content += f"\n\n**failed** ({ev.kind}): {ev.error}"

    # -- steps ------------------------------------------------------------------------------------
    def _add_step(self, step: Step) -> None:
        self.steps.append(step)
        n = len(self.steps)
        if n >= 2:
            self.slider.max = n - 1
            self.slider.disabled = False
        if self._follow:
            self._show(n - 1, move_slider=True)

    def _on_slider(self) -> None:
        with self._lock:
            k = int(self.slider.value)
            if k == self.shown:
                return
            self._follow = k >= len(self.steps) - 1
            self._show(k)

    def _show(self, k: int, move_slider: bool = False) -> None:
        """Show step ``k``: one batch of property updates (viser's ``atomic``), so the client never draws a
        half-updated step."""
        with self.server.atomic():
            self._show_now(k, move_slider)

    def _show_now(self, k: int, move_slider: bool) -> None:
        k = int(np.clip(k, 0, len(self.steps) - 1))
        step = self.steps[k]
        self.shown = k
        if move_slider and int(self.slider.value) != k:
            self.slider.value = k
        frame = self._handles["src_frame"]
        frame.wxyz = quat_from_R(step.T[:3, :3])
        frame.position = step.T[:3, 3]
        loss = "" if step.loss_total is None else f", loss {step.loss_total:.5g}"
        err = self._step_error(step)
        err = "" if err is None else f"; vs ground truth: RRE {err[0]:.3f} deg, RTE {err[1]:.2f} cm"
        self._md_step.content = f"showing {k} / {len(self.steps) - 1}: **{step.label}**{loss}{err}"
        for kind in self._corr:
            self._draw_matches(kind)
        self._draw_attention()
        self._throttled_renders()
        if self.colors.value == COLOR_MODES[2]:
            self._apply_residual()

    def _step_error(self, step: Step) -> tuple[float, float] | None:
        """(RRE deg, RTE cm) of a step's pose when the ground truth is known, so a step that makes the
        pose worse shows at once."""
        if self._T_gt is None:
            return None
        return float(metrics.rre(step.T, self._T_gt)), float(metrics.rte(step.T, self._T_gt) * 100)

    RENDER_INTERVAL = 0.3  # s between two render updates sent to the client

    def _throttled_renders(self) -> None:
        """The shown step's renders, at most every RENDER_INTERVAL s, the last one always (a trailing timer).

        Why: each update is four PNGs (one a view) the client decodes; playing or a held key would send
        them for every step. (The console errors once blamed on this race were viser's image component
        revoking its blob URL on every update: the renders are data-URI markdown now, see _show_renders.)
        """
        now = time.monotonic()
        if self._render_timer is not None:
            self._render_timer.cancel()
            self._render_timer = None
        if now - self._renders_sent_at >= self.RENDER_INTERVAL:
            self._renders_sent_at = now
            self._show_renders(self.steps[self.shown])
            return
        self._render_timer = threading.Timer(self.RENDER_INTERVAL - (now - self._renders_sent_at), self._renders_later)
        self._render_timer.daemon = True
        self._render_timer.start()

    def _renders_later(self) -> None:
        with self._lock:
            self._render_timer = None
            if self._closed or not 0 <= self.shown < len(self.steps):
                return
            self._renders_sent_at = time.monotonic()
            self._show_renders(self.steps[self.shown])

    def _show_renders(self, step: Step) -> None:
        renders = step.renders
        if renders is None:  # a pre-fine step (or the final one): show the nearest fine step's renders
            for s in reversed(self.steps[: self.shown + 1]):
                if s.renders:
                    renders = s.renders
                    break
        if not renders or renders is self._renders_shown:  # stepping between steps that share renders
            return
        self._renders_shown = renders
        gui = self.server.gui
        cameras_on = bool(self.layers["cameras"].value)
        for name, (src, tgt) in sorted(renders.items()):
            pane = render_pane(src, tgt)
            self.render_panes[name] = pane
            # markdown with a data-URI PNG, not gui.add_image: viser 1.1's image component revokes its blob
            # URL while its <img> still shows it, so every update logged ERR_FILE_NOT_FOUND (4 a step here)
            md = f"{name}: source | target | difference x{DIFF_GAIN}\n\n![{name}](data:image/png;base64,{_png_b64(pane)})"
            img = self._render_imgs.get(name)
            if img is None:
                with self._renders_folder:
                    # image_root only silences viser's warning for relative paths; a data URI needs none
                    self._render_imgs[name] = gui.add_markdown(md, image_root=Path(__file__).parent)
            else:
                img.content = md
            cam = self._handles.get(f"camera_{name}")
            if cam is not None and cameras_on:  # hidden frustums get no images (each one a blob to decode)
                cam.image = src
        self._md_renders.content = (f"renders of step {self.shown}: the source moved by that step's pose | the target | "
                                    f"their per-pixel color difference x{DIFF_GAIN} (black where they agree, grey where "
                                    "only one cloud is seen: what eq. 10's photometric term compares)")

    # -- matches and attention --------------------------------------------------------------------
    def _T(self) -> np.ndarray:
        return self.steps[self.shown].T if 0 <= self.shown < len(self.steps) else np.eye(4)

    def _match_subset(self, ev: Correspondences) -> np.ndarray:
        """Indices of ``ev``'s matches the 'matches shown' choice keeps."""
        mode = self.matches_shown.value
        if mode == MATCH_FILTERS[2] and ev.inlier_mask is not None:
            return np.flatnonzero(np.asarray(ev.inlier_mask, bool))
        if mode == MATCH_FILTERS[0]:
            return np.argsort(-np.nan_to_num(np.asarray(ev.scores, np.float64), nan=-np.inf), kind="stable")[:TOP_N]
        return np.arange(len(ev.src_xyz))

    def _redraw_matches(self) -> None:
        with self._lock, self.server.atomic():
            self._match_keys.clear()  # a new subset: re-create the nodes
            for kind in self._corr:
                self._draw_matches(kind)

    def _draw_matches(self, kind: str) -> None:
        ev = self._corr[kind]
        if not len(ev.src_xyz):
            return
        keep = self._match_subset(ev)
        T = self._T()
        a = np.asarray(ev.src_xyz, np.float64)[keep] @ T[:3, :3].T + T[:3, 3]
        seg = np.stack([a, np.asarray(ev.tgt_xyz, np.float64)[keep]], axis=1).astype(np.float32)
        old = self._handles.get(f"matches_{kind}")
        key = (self.matches_shown.value, len(keep))
        if old is not None and self._match_keys.get(kind) == key and len(keep):  # a new step: source ends only
            old.points = seg
            return
        # a new subset (first draw, another filter): its counts and the legend change with it, not per step
        self.matches_count[kind] = (len(keep), len(ev.src_xyz))
        self._md_matches.content = self._matches_legend()
        if not len(keep):  # nothing to draw (an empty geometry has a NaN bounding sphere in three.js)
            if old is not None:
                old.remove()
                self._handles.pop(f"matches_{kind}")
                self._layer_of.pop(f"matches_{kind}", None)
            self._match_keys[kind] = key
            return
        self._match_keys[kind] = key
        col = line_colors(np.asarray(ev.scores)[keep], None if ev.inlier_mask is None else np.asarray(ev.inlier_mask)[keep])
        h = self.server.scene.add_line_segments(f"/matches/{kind}", seg, np.repeat(col[:, None], 2, axis=1),
                                                thickness=2.0 if kind == "superpoint" else 1.0,
                                                thickness_units="screen")
        self._put(f"matches_{kind}", h, f"{kind}_matches")

    def _matches_legend(self) -> str:
        gt = any(ev.inlier_mask is not None for ev in self._corr.values())
        colors = ("green: a true match by the ground truth, red: a false one" if gt else
                  "color: the match score, red (lowest) to green (highest)")
        counts = ", ".join(f"{k} {n} of {m}" for k, (n, m) in self.matches_count.items())
        return f"match lines: {colors}; shown: {counts}"

    def _att(self) -> Attention | None:
        return self._atts.get(str(self.att_sel.value))

    @staticmethod
    def _key_side(att: Attention) -> str:
        """Self attention looks at its own side; cross attention and descriptor similarity at the other."""
        other = "tgt" if att.side == "src" else "src"
        return att.side if att.kind == "self" else other

    def _world(self, side: str, x: np.ndarray) -> np.ndarray:
        """Superpoint centers of ``side`` in the scene's world (target) frame at the shown step."""
        x = np.asarray(x, np.float64)
        if side != "src":
            return x
        T = self._T()
        return x @ T[:3, :3].T + T[:3, 3]

    def _draw_attention(self) -> None:
        with self._lock:
            att = self._att()
            q = int(self.query.value)
            if att is None or q < 0 or att.side not in self._sp or self._key_side(att) not in self._sp:
                return
            rows = np.flatnonzero(np.asarray(att.query_idx) == q)
            if not len(rows):
                self._md_att.content = f"{att.side} superpoint {q}: not among this map's recorded queries"
                return
            r = int(rows[0])
            qs, key_side = self._sp[att.side], self._key_side(att)
            ks = self._sp[key_side]
            if q >= len(qs):
                return
            keys = np.asarray(att.key_idx[r], np.int64).reshape(-1)
            w = np.asarray(att.weights[r], np.float64).reshape(-1)
            ok = (keys >= 0) & (keys < len(ks))
            keys, w = keys[ok], w[ok]
            p = self._world(att.side, qs[q][None])[0]
            kx = self._world(key_side, ks[keys])
            u = (w - w.min()) / (np.ptp(w) + 1e-12) if len(w) else w
            col = np.stack([255 * np.ones_like(u), 200 * (1 - u), 40 * np.ones_like(u)], axis=1).astype(np.uint8)
            seg = np.stack([np.repeat(p[None], len(kx), 0), kx], axis=1).astype(np.float32)
            sc = self.server.scene
            pts = np.concatenate([p[None], kx]).astype(np.float32)
            pc = np.concatenate([np.array([[30, 120, 255]], np.uint8), col])
            lines, keys_h = self._handles.get("att_lines"), self._handles.get("att_keys")
            lc = np.repeat(col[:, None], 2, 1)
            if lines is not None and keys_h is not None and lines.points.shape == seg.shape and len(seg):
                with self.server.atomic():  # same number of keys: assign, do not re-create the nodes
                    lines.points, lines.colors = seg, lc
                    keys_h.points, keys_h.colors = pts, pc
            elif len(seg):
                self._put("att_lines", sc.add_line_segments("/attention/lines", seg, lc, thickness=3.0,
                                                            thickness_units="screen"), "attention")
                self._put("att_keys", sc.add_point_cloud("/attention/keys", pts, pc, point_size=0.02 * self._scale,
                                                         point_shape="circle", precision="float32"), "attention")
            order = np.argsort(-w, kind="stable")  # strongest first: the text lists keys by rank
            top = ", ".join(f"{int(keys[i])} ({w[i]:.3g})" for i in order[:5])  # 3 digits: match scores are ~1e-4
            spread = f"{w.min():.3g} to {w.max():.3g}" if len(w) else "-"
            # the weights of one query often sit within a few thousandths (descriptor similarity ~0.99):
            # the colors span this query's own range, so the ranks stay visible; the legend says so
            self._md_att.content = (f"superpoint {q} -> {key_side} superpoints {top}"
                                    + (" ..." if len(keys) > 5 else "")
                                    + f"\n\nlegend: blue disc = the query; its {len(keys)} keys by rank, red = "
                                      f"strongest, yellow = weakest (colors span this query's weights, {spread})")

    def _start_pick(self, client) -> None:
        if client is None:
            return

        @client.scene.on_pointer_event(event_type="click")
        def _(ev) -> None:
            client.scene.remove_pointer_callback()
            if ev.ray_origin is None or ev.ray_direction is None:
                return
            with self._lock:
                att = self._att()
                side = att.side if att is not None else "src"
                sp = self._sp.get(side)
                if sp is None or not len(sp):
                    return
                x = self._world(side, sp)
                o, d = np.asarray(ev.ray_origin, np.float64), np.asarray(ev.ray_direction, np.float64)
                d /= max(np.linalg.norm(d), 1e-12)
                v = x - o
                dist = np.linalg.norm(v - (v @ d)[:, None] * d[None], axis=1)  # distance to the ray
                self.query.value = int(np.argmin(dist))
                self.n_picks += 1
            self._draw_attention()

    # -- API --------------------------------------------------------------------------------------
    def select(self, k: int) -> None:
        """Show step ``k`` (what moving the slider does)."""
        with self._lock:
            self._follow = k >= len(self.steps) - 1
            self._show(k, move_slider=True)

    def state(self) -> dict[str, Any]:
        with self._lock:
            step = self.steps[self.shown] if 0 <= self.shown < len(self.steps) else None
            return {"job_id": self.job_id, "port": self.port, "status": self.status, "n_events": self.n_events,
                    "first_event_at": self.first_event_at, "n_steps": len(self.steps), "shown": self.shown,
                    "shown_label": step.label if step else None,
                    "src_pose": step.T.tolist() if step else None,
                    "steps": [s.label for s in self.steps], "clients": len(self.server.get_clients()),
                    "step_errors": [self._step_error(s) for s in self.steps],
                    "attention_query": int(self.query.value), "attention_text": self._md_att.content,
                    "color_mode": next(k for k, v in COLOR_KEYS.items() if v == self.colors.value),
                    "residual": self.residual,
                    "picks": self.n_picks, "camera": self._camera(),
                    "matches_shown": self.matches_shown.value,
                    "matches_count": {k: list(v) for k, v in self.matches_count.items()}}

    def _camera(self) -> dict[str, list[float]] | None:
        """The first connected client's camera (position, look-at): stepping must not move it."""
        for client in self.server.get_clients().values():
            cam = client.camera
            return {"position": np.asarray(cam.position, float).round(6).tolist(),
                    "look_at": np.asarray(cam.look_at, float).round(6).tolist()}
        return None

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


def _nan(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return f


def _finite(v: Any) -> float | None:
    f = _nan(v)
    return f if np.isfinite(f) else None


class SceneManager:
    """The viser scenes of the jobs: at most ``keep`` scenes of finished jobs stay open (oldest closed
    first, releasing their memory and port); scenes of running jobs are never closed under them.

    ``replay(job_id)`` gives a job's scene, rebuilding it from ``events(job_id)`` (the stored JSON
    records) when it is not open (evicted, or from before a restart)."""

    def __init__(self, host: str = "127.0.0.1", keep: int = 4,
                 events: Callable[[str], Iterable[dict[str, Any]]] | None = None,
                 load_renders: Callable[[str, dict[str, Any]], dict | None] | None = None) -> None:
        self.host = host
        self.keep = int(keep)
        self._events = events
        self._load_renders = load_renders
        self._lock = threading.Lock()
        self._scenes: OrderedDict[str, JobScene] = OrderedDict()
        self._active: set[str] = set()

    def create(self, job_id: str) -> JobScene:
        """The scene for a job about to run: an empty one already opened for it (a page that asked while
        the job was queued keeps its URL), else a fresh one (replacing an old one of that id)."""
        with self._lock:
            old = self._scenes.get(job_id)
            if old is not None and old.n_events == 0 and not old._closed:
                self._active.add(job_id)
                return old
        scene = JobScene(job_id, host=self.host)
        with self._lock:
            old = self._scenes.pop(job_id, None)
            self._scenes[job_id] = scene
            self._active.add(job_id)
        if old is not None:
            old.close()
        return scene

    def finished(self, job_id: str) -> None:
        with self._lock:
            self._active.discard(job_id)
        self._evict()

    def get(self, job_id: str) -> JobScene | None:
        with self._lock:
            scene = self._scenes.get(job_id)
            if scene is not None:
                self._scenes.move_to_end(job_id)
            return scene

    def replay(self, job_id: str) -> JobScene:
        scene = self.get(job_id)
        if scene is not None:
            return scene
        if self._events is None:
            raise KeyError(job_id)
        from gegs.events import event_from_json

        records = list(self._events(job_id))  # KeyError for an unknown job
        scene = JobScene(job_id, host=self.host)
        for rec in records:
            data = dict(rec.get("data") or {})
            if rec.get("type") == "RefineStep" and self._load_renders is not None:
                data["renders"] = self._load_renders(job_id, data)
            elif rec.get("type") == "RefineStep":
                data["renders"] = None
            try:
                scene(event_from_json(data))
            except Exception:  # a damaged line must not stop the rest of the replay
                log.exception("job %s: could not replay event %s", job_id, rec.get("seq"))
        with self._lock:
            other = self._scenes.get(job_id)
            if other is None:
                self._scenes[job_id] = scene
        if other is not None:  # someone else replayed it meanwhile
            scene.close()
            return other
        self._evict()
        return scene

    def _evict(self) -> None:
        closing = []
        with self._lock:
            idle = [j for j in self._scenes if j not in self._active]
            while len(idle) > self.keep:
                j = idle.pop(0)
                closing.append(self._scenes.pop(j))
        for s in closing:
            s.close()

    def close(self) -> None:
        with self._lock:
            scenes = list(self._scenes.values())
            self._scenes.clear()
        for s in scenes:
            s.close()

    def __len__(self) -> int:
        with self._lock:
            return len(self._scenes)
