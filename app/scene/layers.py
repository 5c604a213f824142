"""What a job's scene draws: the two clouds (and their color modes), the ground-truth ghost, the
superpoint Gaussians, the cameras, the match lines (filtered) and the picked superpoint's attention
(with picking it in the scene).

:class:`LayersMixin` is one part of :class:`app.scene.JobScene`; it uses the scene's ``server``,
``_lock``, ``history`` and the GUI handles :class:`app.scene.panels.PanelsMixin` builds (``layers``,
``colors``, ``res_thresh``, ``matches_shown``, ``att_sel``, ``query`` and the ``_md_*`` texts). Updates
that must reach the client together (both clouds' colors, the attention lines and keys, a redraw of the
matches; a whole step in ``JobScene._show``) are batched in ``server.atomic()``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from app.scene.residual import TARGET_GREY, residual
from gegs.events import Attention, Correspondences, PairLoaded, RenderViews, SuperpointGaussians
from gegs.geometry.se3 import apply, quat_from_R  # (w, x, y, z): viser's order
from gegs.viz import downsample_idx, line_colors, point_spacing, to_u8

COLOR_MODES = ("own colors", "source orange / target blue", "residual (source to target)")
COLOR_KEYS = {"own": COLOR_MODES[0], "two": COLOR_MODES[1], "residual": COLOR_MODES[2]}  # the API's names
FLAT = {"src": (255, 180, 0), "tgt": (0, 166, 237)}  # Open3D's draw_registration_result colors
TOP_N = 100  # match lines drawn by default (the best by score)
MATCH_FILTERS = (f"top {TOP_N} by score", "all", "true matches only (ground truth)")
TOP_K = 8  # (unused here: the keys drawn are those the Attention event carries)
LAYERS = (("src_cloud", "source cloud", True), ("tgt_cloud", "target cloud", True),
          ("src_gaussians", "source Gaussians", False), ("tgt_gaussians", "target Gaussians", False),
          ("superpoint_matches", "superpoint matches", True), ("point_matches", "point matches", False),
          ("attention", "attention", True), ("cameras", "virtual cameras", False),  # frustums cover the data
          ("gt_ghost", "ground-truth source (ghost)", False))
GHOST = (150, 255, 150)  # the source at its ground-truth pose: pale green, a color no other mode uses


class LayersMixin:
    """The scene's nodes (``_handles``: key -> viser handle, ``_layer_of``: key -> its layer checkbox)."""

    # -- nodes and visibility ---------------------------------------------------------------------
    def _put(self, key: str, handle: Any, layer: str | None = None) -> None:
        """Keep ``handle`` under ``key`` (in ``layer``); viser already dropped the older node of that name."""
        self._handles[key] = handle
        if layer is not None:
            self._layer_of[key] = layer
            handle.visible = bool(self.layers[layer].value)

    def _apply_visibility(self, layer: str | None = None) -> None:
        """Show or hide the nodes of ``layer`` (all layers when None) as its checkbox says."""
        with self._lock:
            with self.server.atomic():  # one update for all the layer's nodes
                for key, lay in self._layer_of.items():
                    if layer is None or lay == layer:
                        self._handles[key].visible = bool(self.layers[lay].value)
            for side in ("src", "tgt"):
                if layer in (None, f"{side}_gaussians"):
                    self._add_gaussians(side)
            if layer == "cameras" and self.layers["cameras"].value and self.history.current is not None:
                self._renders_shown = None  # the frustums' images were not sent while they were hidden
                self._show_renders(self.history.current)

    # -- clouds and their colors ------------------------------------------------------------------
    def _draw_clouds(self, ev: PairLoaded) -> float:
        """Both clouds (at most ``max_points`` each), the residual threshold from the target's point
        spacing, and the first color mode (two colors for a colorless pair); returns the point size."""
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
        return size

    def _draw_ghost(self, size: float) -> None:
        """The source at its ground-truth pose. A layer, not a step: it stays in place while the slider
        moves, so any step can be compared with where the source should be (a step would show the truth
        only instead of the step)."""
        ghost = apply(self.history.T_gt, self._pts["src"]).astype(np.float32)
        h = self.server.scene.add_point_cloud("/gt_ghost", ghost,
                                              np.broadcast_to(np.asarray(GHOST, np.uint8), ghost.shape).copy(),
                                              point_size=0.6 * size, point_shape="rounded", precision="float32")
        self._put("gt_ghost", h, "gt_ghost")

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
        r = residual(src, self._tgt_tree, self._pose(), float(self.res_thresh.value), self.history.shown)
        self.residual = r.stats
        with self.server.atomic():
            h_src.colors = r.colors
            if h_tgt is not None:
                h_tgt.colors = np.broadcast_to(np.asarray(TARGET_GREY, np.uint8), (len(tgt), 3)).copy()
        self._md_res.content = r.text

    def set_colors(self, mode: str, threshold_cm: float | None = None) -> None:
        """The API's color control (``mode``: a key of COLOR_KEYS); what the page's select does."""
        with self._lock:
            if threshold_cm is not None:
                self.res_thresh.value = float(np.clip(threshold_cm, 0.2, 20.0))
            self.colors.value = COLOR_KEYS[mode]
            self._apply_colors()

    # -- Gaussians and cameras --------------------------------------------------------------------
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
        the default page has no splat node and no such error."""
        ev = self._gaussians.get(side)
        key = f"{side}_gaussians"
        if ev is None or key in self._handles or not self.layers[key].value:
            return
        op = np.clip(np.asarray(ev.opacity, np.float32).reshape(-1, 1), 0, 1) * 0.8
        h = self.server.scene.add_gaussian_splats(f"/{side}/gaussians", centers=np.asarray(ev.means, np.float32),
                                                  covariances=np.asarray(ev.covariances, np.float32),
                                                  rgbs=np.clip(np.asarray(ev.rgb, np.float32), 0, 1), opacities=op)
        self._put(key, h, key)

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

    # -- matches ----------------------------------------------------------------------------------
    def _on_Correspondences(self, ev: Correspondences) -> None:
        self._corr[ev.kind] = ev
        self._draw_matches(ev.kind)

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
        T = self._pose()  # the shown step's, or a pinned one (app.scene.manual)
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

    # -- attention and picking --------------------------------------------------------------------
    def _on_Attention(self, ev: Attention) -> None:
        """Keep one map per (kind, layer, side); the dropdown picks which one is drawn. The training-free
        matcher sends one 'descriptor' map (similarity of a superpoint's descriptor to the other side's);
        the learned matcher sends a 'match' map (its superpoint match scores) and then each of its
        self/cross attention layers, through the same event."""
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

    def _att(self) -> Attention | None:
        return self._atts.get(str(self.att_sel.value))

    @staticmethod
    def _key_side(att: Attention) -> str:
        """Self attention looks at its own side; cross attention and descriptor similarity at the other."""
        other = "tgt" if att.side == "src" else "src"
        return att.side if att.kind == "self" else other

    def _world(self, side: str, x: np.ndarray) -> np.ndarray:
        """Superpoint centers of ``side`` in the scene's world (target) frame at the shown step (or pose)."""
        x = np.asarray(x, np.float64)
        if side != "src":
            return x
        T = self._pose()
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
                self._put("att_keys", sc.add_point_cloud("/attention/keys", pts, pc, point_size=self._sp_disc(ks),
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

    def _sp_disc(self, sp: np.ndarray) -> float:
        """Attention disc size: half the superpoints' spacing (median nearest-neighbour distance), so
        neighbouring keys stay apart whatever the scene's extent (a 30 m fragment or a 1 m tabletop)."""
        if len(sp) < 2:
            return 0.02 * self._scale
        from scipy.spatial import cKDTree

        d, _ = cKDTree(sp).query(sp, k=2)
        return float(0.5 * np.median(d[:, 1]))

    def _start_pick(self, client) -> None:
        """The next click of ``client`` in the scene picks the query superpoint nearest to its ray (on the
        shown map's query side)."""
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
