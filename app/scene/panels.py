"""The GUI panels of a job's scene: status, the "Step" slider, the loss plot, the layer and color
controls, the attention controls, and the renders panel (source | target | difference, throttled).

:class:`PanelsMixin` is one part of :class:`app.scene.JobScene`; the callbacks it wires call the
scene's other parts (``_on_slider``, ``fit_camera``, ``_apply_colors``, ``_apply_visibility``,
``_redraw_matches``, ``_draw_attention``, ``_start_pick``, and :mod:`app.scene.manual`'s ``set_manual``,
``set_picking``, ``clear_picks``, ``end_manual``).
"""

from __future__ import annotations

import base64
import io
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.scene.history import Step
from app.scene.layers import COLOR_MODES, LAYERS, MATCH_FILTERS, TOP_N

DIFF_GAIN = 3  # the difference image's contrast: a 0.1 color gap shows at 0.3
_SERIES = ({"label": "iteration"}, {"label": "total", "stroke": "#222", "width": 2},
           {"label": "photo", "stroke": "#d62728", "width": 1}, {"label": "geo", "stroke": "#1f77b4", "width": 1})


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


class PanelsMixin:
    """The GUI handles (``slider``, ``colors``, ``res_thresh``, ``layers``, ``matches_shown``, ``att_sel``,
    ``query``, ``pick``, ``plot``, the ``_md_*`` texts) and the renders panel's state."""

    RENDER_INTERVAL = 0.3  # s between two render updates sent to the client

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
        with gui.add_folder("Manual alignment", expand_by_default=False):  # app.scene.manual
            self._manual_btn = gui.add_button("move source (gizmo)",
                                              hint="a gizmo on the source, starting at the pose shown: drag its "
                                                   "arrows and rings; the page's 'refine from here' starts a job there")
            self._manual_btn.on_click(lambda _: self.set_manual(None, via="gizmo"))
            self._pick_btn = gui.add_button("pick pairs (on / off)",
                                            hint="clicks pick a source point, then its target point; from 3 pairs "
                                                 "on their rigid fit is the manual pose")
            self._pick_btn.on_click(lambda _: self.set_picking(not self.picking))
            self._clear_btn = gui.add_button("clear picks")
            self._clear_btn.on_click(lambda _: self.clear_picks())
            self._end_btn = gui.add_button("end manual alignment", hint="back to the step shown")
            self._end_btn.on_click(lambda _: self.end_manual())
            self._md_manual = gui.add_markdown(self._manual_text())
        self._renders_folder = gui.add_folder("Renders", expand_by_default=False)
        with self._renders_folder:
            self._md_renders = gui.add_markdown("renders appear with the fine stage")
            self._render_imgs: dict[str, Any] = {}  # view -> its markdown handle
            self.render_panes: dict[str, np.ndarray] = {}  # view -> the pane it shows (uint8)
            self._renders_shown: dict | None = None  # the renders the panel shows (skip re-sending them)
            self._renders_sent_at = -1e9
            self._render_timer: threading.Timer | None = None

    # -- the loss plot ----------------------------------------------------------------------------
    def _update_plot(self, force: bool = False) -> None:
        """Redraw the loss plot (x: fine iteration). Two viser 1.1.1 client quirks shape this: a uPlot
        whose ``data`` is replaced while a browser is connected is not redrawn (so the plot is re-created,
        at most every 0.5 s and once at the end), and a series holding NaN draws nothing (so only the
        terms that were computed are plotted; the photometric one is off where the geometry is well
        constrained, see FineConfig.photometric)."""
        if not self.history.losses or (not force and time.monotonic() - self._plot_at < 0.5):
            return
        self._plot_at = time.monotonic()
        a, cols = self.history.loss_table()
        old = self.plot
        with self._loss_folder:
            self.plot = self.server.gui.add_uplot(
                data=tuple(a[:, i] for i in cols), series=tuple(_SERIES[i] for i in cols),
                scales={"x": {"time": False}}, aspect=1.6, title="fine-stage loss",
                order=old.order if old is not None else None)
        if old is not None:
            old.remove()
        self._md_loss.content = f"{len(a)} iterations; last total loss {a[-1, 1]:.5g}"

    # -- the renders panel ------------------------------------------------------------------------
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
            self._show_renders(self.history.current)
            return
        self._render_timer = threading.Timer(self.RENDER_INTERVAL - (now - self._renders_sent_at), self._renders_later)
        self._render_timer.daemon = True
        self._render_timer.start()

    def _renders_later(self) -> None:
        with self._lock:
            self._render_timer = None
            step = self.history.current
            if self._closed or step is None:
                return
            self._renders_sent_at = time.monotonic()
            self._show_renders(step)

    def _show_renders(self, step: Step) -> None:
        renders = self.history.renders_for(step)  # a pre-fine (or the final) step: the nearest fine step's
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
        self._md_renders.content = (f"renders of step {self.history.shown}: the source moved by that step's pose | "
                                    f"the target | their per-pixel color difference x{DIFF_GAIN} (black where they "
                                    "agree, grey where only one cloud is seen: what eq. 10's photometric term compares)")
