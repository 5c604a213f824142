"""Manual alignment in a job's scene: a start pose set by hand, for "refine from here".

Two ways, as in Open3D's tools: a transform gizmo on the source cloud (viser's transform controls,
placed at the source's centroid so it turns the cloud about its middle), or point pairs picked in the
scene (a click on a source point, then a click on its target point; from 3 pairs on, their rigid fit,
:func:`fit_pairs`, is the pose). The API sets the same pose (``POST /api/jobs/{id}/scene/manual``):
what the gizmo's callback does, so a test need not drag a three.js gizmo.

While a pose is *pinned* (the manual pose, or another job's final pose shown for a comparison,
:mod:`app.routes.compare`), the source frame shows it instead of the selected step; matches, attention
and the residual colors follow it (``_pose``). Picking a step (the slider, prev / next) unpins it.

:func:`parse_pose` and :func:`fit_pairs` have no viser: the job routes validate ``init`` with the first,
``POST /api/pairs/{id}/fit`` answers with the second.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.scene.layers import COLOR_MODES
from gegs import metrics
from gegs.errors import InputError, clip_token
from gegs.geometry.rigid import kabsch
from gegs.geometry.se3 import RIGID_EXPECTED, apply, quat_from_R, quat_to_R, rigid_problem

MAX_COORD = 1e4  # m: any coordinate of a pose or a picked point (the clouds are rooms, fragments, streets)
POSE_TOL = 1e-3  # rigidity tolerance: a 4x4 typed at 4 decimals passes (the rotation is re-orthonormalized)
MIN_PAIRS, MAX_PAIRS = 3, 100
PICK_COLORS = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                        [145, 30, 180], [70, 240, 240], [240, 50, 230]], np.uint8)  # pair k: the same color twice


def _got(value: Any) -> str:
    return clip_token(repr(value), 60)


def _matrix(value: Any, field: str, rows: int | None, cols: int, what: str) -> np.ndarray:
    """``value`` as a finite (rows, cols) float array with every entry within ``MAX_COORD``, or an
    ``InputError`` naming ``field``; ``rows`` None: any number of rows."""
    if not isinstance(value, list | tuple) or not all(isinstance(r, list | tuple) for r in value):
        raise InputError(field, f"not {what}", expected=f"{what} (a list of rows of numbers)",
                         got=_got(value) if not isinstance(value, list | tuple) else "a list that is not of rows")
    if (rows is not None and len(value) != rows) or any(len(r) != cols for r in value):
        lens = sorted({len(r) for r in value})
        lens = "/".join(map(str, lens[:4])) + ("/..." if len(lens) > 4 else "")
        raise InputError(field, f"not {what}", expected=what, got=f"{len(value)} rows of {lens or 0} values")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for r in value for v in r):
        bad = next(v for r in value for v in r if not isinstance(v, int | float) or isinstance(v, bool))
        raise InputError(field, "a value is not a number", expected="numbers", got=_got(bad))
    a = np.asarray(value, dtype=np.float64).reshape(len(value), cols)
    if not np.isfinite(a).all():
        raise InputError(field, "values must be finite", expected="finite numbers",
                         got=f"{int((~np.isfinite(a)).sum())} NaN or infinite values")
    if a.size and np.abs(a).max() > MAX_COORD:
        raise InputError(field, "a value is out of range", expected=f"|value| <= {MAX_COORD:g} (metres)",
                         got=f"{np.abs(a).max():.6g}")
    return a


def parse_pose(value: Any, field: str = "init") -> np.ndarray:
    """A client's 4x4 pose (src -> tgt) as float64 with an exactly orthonormal rotation, or an
    ``InputError`` naming ``field``: the shape, a non-number, NaN / inf, a value past ``MAX_COORD``, or a
    matrix that is not rigid (``gegs.geometry.se3.rigid_problem`` at ``POSE_TOL``)."""
    T = _matrix(value, field, 4, 4, "a 4x4 matrix")
    problem = rigid_problem(T, POSE_TOL)
    if problem is not None:
        raise InputError(field, "not a rigid transform", expected=f"{RIGID_EXPECTED} (tol {POSE_TOL:g})",
                         got=problem)
    out = np.eye(4)
    out[:3, :3] = quat_to_R(quat_from_R(T[:3, :3]))  # round-off of a JSON or quaternion trip removed
    out[:3, 3] = T[:3, 3]
    return out


def parse_points(value: Any, field: str) -> np.ndarray:
    """(n, 3) picked points, ``MIN_PAIRS <= n <= MAX_PAIRS``, or an ``InputError`` naming ``field``."""
    if isinstance(value, list | tuple) and not MIN_PAIRS <= len(value) <= MAX_PAIRS:
        raise InputError(field, "wrong number of points", expected=f"{MIN_PAIRS} to {MAX_PAIRS} points [x, y, z]",
                         got=f"{len(value)} points")
    return _matrix(value, field, None, 3, "a list of points [x, y, z]")


def fit_pairs(src: Any, tgt: Any) -> dict[str, Any]:
    """The rigid transform (src -> tgt) that best maps the picked source points onto their target points
    (least squares, :func:`gegs.geometry.rigid.kabsch`): ``{"T", "rmse", "residuals", "n"}`` (metres).
    ``InputError`` naming ``src`` / ``tgt`` for a bad list, unequal counts, or picks that do not fix a
    rotation (fewer than 3 distinct points, or all on one line)."""
    P, Q = parse_points(src, "src"), parse_points(tgt, "tgt")
    if len(P) != len(Q):
        raise InputError("tgt", "one target point per source point", expected=f"{len(P)} points (as src)",
                         got=f"{len(Q)} points")
    for name, X in (("src", P), ("tgt", Q)):
        s = np.linalg.svd(X - X.mean(0), compute_uv=False)
        spread = float(s[0]) / np.sqrt(len(X))
        if spread < 1e-3 or float(s[1]) < 1e-2 * float(s[0]):  # a 1 mm cluster, or width < 1% of the length
            raise InputError(name, "degenerate picks: the points do not fix a rotation",
                             expected=f"at least {MIN_PAIRS} points not all on one line",
                             got="all points at one place" if spread < 1e-3 else "all points on one line")
    T = kabsch(P, Q)
    r = np.linalg.norm(apply(T, P) - Q, axis=1)
    return {"T": T.tolist(), "rmse": float(np.sqrt(np.mean(r ** 2))), "residuals": r.round(6).tolist(), "n": len(P)}


class ManualMixin:
    """The pinned pose (``_pin``: the manual one or a comparison's), the gizmo, and the picked pairs.
    A part of :class:`app.scene.JobScene`; uses its ``server``, ``_lock``, ``_handles``, ``_pts``,
    ``history``, ``_scale`` and its GUI (``_md_manual``, built by :mod:`app.scene.panels`)."""

    def _init_manual(self) -> None:
        self._pin: tuple[np.ndarray, str] | None = None  # (T, label) shown instead of the selected step
        self.manual: np.ndarray | None = None  # the manual pose while manual alignment is on
        self.manual_via: str | None = None  # what set it last: 'gizmo' (a drag, the scene's button), 'api', 'pairs'
        self._gizmo = None
        self.picking = False
        self._pick_cb = None
        self.picks: dict[str, list[list[float]]] = {"src": [], "tgt": []}  # src: own frame, tgt: world
        self.pair_fit: dict[str, Any] | None = None

    # -- the pose the scene shows -----------------------------------------------------------------
    def _pose(self) -> np.ndarray:
        """The pose the source is drawn at: the pinned one, else the selected step's."""
        return self._pin[0] if self._pin is not None else self.history.pose()

    def _centre(self) -> np.ndarray:
        src = self._pts.get("src")
        return np.asarray(src, np.float64).mean(0) if src is not None and len(src) else np.zeros(3)

    def pin(self, T: np.ndarray, label: str) -> None:
        """Show ``T`` (src -> tgt) as the source's pose until a step is picked (a comparison's pose)."""
        with self._lock:
            if label != "manual":
                self._stop_manual()
            self._pin = (np.asarray(T, np.float64), label)
            with self.server.atomic():
                self._place_source(self._pin[0])
            self._redraw_for_pose()

    def unpin(self) -> None:
        """Back to the selected step (ends manual alignment too: ``JobScene._show`` unpins)."""
        with self._lock:
            if self.history.current is not None:
                self._show(self.history.shown)
            else:
                self._stop_manual()
                self._pin = None

    def _place_source(self, T: np.ndarray) -> None:
        """The source frame at ``T`` (its picks are its children: they ride with it)."""
        frame = self._handles["src_frame"]
        frame.wxyz = quat_from_R(T[:3, :3])
        frame.position = T[:3, 3]

    def _redraw_for_pose(self) -> None:
        """Matches, attention and residual colors at the pinned pose; the panels' text."""
        if self._pin is not None:
            T, label = self._pin
            err = ""
            if self.history.T_gt is not None:
                err = (f"; vs ground truth: RRE {metrics.rre(T, self.history.T_gt):.3f} deg, "
                       f"RTE {100 * metrics.rte(T, self.history.T_gt):.2f} cm")
            what = "the manual pose (drag the gizmo)" if label == "manual" else label
            self._md_step.content = f"showing **{what}**{err}; pick a step to leave it"
        for kind in self._corr:
            self._draw_matches(kind)
        self._draw_attention()
        if self.colors.value == COLOR_MODES[2]:
            self._apply_residual()
        self._md_manual.content = self._manual_text()

    # -- manual alignment -------------------------------------------------------------------------
    def set_manual(self, T: np.ndarray | None = None, via: str = "api") -> None:
        """Start (or move) manual alignment at ``T`` (None: the pose shown now): the gizmo appears at the
        source's centroid and the source follows it."""
        with self._lock:
            T = self._pose() if T is None else np.asarray(T, np.float64)
            self.manual, self.manual_via = T.copy(), via
            self._pin = (self.manual, "manual")
            G = T @ _translation(self._centre())
            with self.server.atomic():
                if self._gizmo is None:
                    self._gizmo = self.server.scene.add_transform_controls(
                        "/manual/gizmo", scale=max(0.25 * self._scale, 0.05), depth_test=False,
                        wxyz=quat_from_R(G[:3, :3]), position=G[:3, 3])
                    self._gizmo.on_update(self._on_gizmo)
                else:
                    self._gizmo.wxyz, self._gizmo.position = quat_from_R(G[:3, :3]), G[:3, 3]
                self._place_source(T)
            self._redraw_for_pose()

    def _on_gizmo(self, ev) -> None:
        """The gizmo was dragged: the source follows at once; the matches, attention and residual at the
        release (a residual per drag update would be one KD-tree query per mouse move)."""
        with self._lock:
            if self._gizmo is None or self.manual is None:
                return
            G = np.eye(4)
            G[:3, :3] = quat_to_R(np.asarray(ev.target.wxyz, np.float64))
            G[:3, 3] = np.asarray(ev.target.position, np.float64)
            self.manual = G @ _translation(-self._centre())
            self.manual_via = "gizmo"
            self._pin = (self.manual, "manual")
            with self.server.atomic():
                self._place_source(self.manual)
            if getattr(ev, "phase", "end") == "end":
                self._redraw_for_pose()

    def end_manual(self) -> None:
        """Manual alignment off: the gizmo and the picks go, the selected step shows again."""
        with self._lock:
            if self._pin is not None and self._pin[1] == "manual":
                self.unpin()
            else:
                self._stop_manual()

    def _stop_manual(self) -> None:
        self.set_picking(False)
        if self._gizmo is not None:
            self._gizmo.remove()
            self._gizmo = None
        self.manual = None
        self.manual_via = None
        if self._pin is not None and self._pin[1] == "manual":
            self._pin = None
        self._md_manual.content = self._manual_text()

    # -- picked point pairs -----------------------------------------------------------------------
    def set_picking(self, on: bool) -> None:
        """Pick mode: each click in the scene picks the point nearest its ray, source then target, in
        turns; from 3 pairs on, every new pair re-fits the manual pose."""
        with self._lock:
            if on and self._pick_cb is None:
                self._pick_cb = self.server.scene.on_click()(self._on_pick_click)
            elif not on and self._pick_cb is not None:
                self.server.scene.remove_click_callback(self._pick_cb)
                self._pick_cb = None
            self.picking = bool(on)
            self._md_manual.content = self._manual_text()

    def clear_picks(self) -> None:
        with self._lock:
            self.picks = {"src": [], "tgt": []}
            self.pair_fit = None
            with self.server.atomic():
                self._draw_picks()
            self._md_manual.content = self._manual_text()

    def _on_pick_click(self, ev) -> None:
        with self._lock:
            side = "src" if len(self.picks["src"]) == len(self.picks["tgt"]) else "tgt"
            pts = self._pts.get(side)
            if pts is None or not len(pts) or len(self.picks["tgt"]) >= 100:
                return
            T = self._pose()
            x = apply(T, pts) if side == "src" else np.asarray(pts, np.float64)
            k = _nearest_to_ray(x, ev.ray_origin, ev.ray_direction)
            if k is None:
                return
            self.add_pick(side, np.asarray(pts[k], np.float64) if side == "src" else x[k])

    def add_pick(self, side: str, p: np.ndarray) -> None:
        """One picked point (``src``: in the source's own frame; ``tgt``: the target's); a completed
        3rd, 4th, ... pair re-fits the manual pose to all pairs."""
        with self._lock:
            self.picks[side].append([float(v) for v in p])
            n = len(self.picks["tgt"])
            with self.server.atomic():
                self._draw_picks()
            if side == "tgt" and n >= 3:
                try:
                    fit = fit_pairs(self.picks["src"], self.picks["tgt"])
                except InputError as e:  # collinear so far: keep picking
                    self.pair_fit = {"error": str(e), "n": n}
                else:
                    self.pair_fit = {k: fit[k] for k in ("rmse", "n")}
                    self.set_manual(np.asarray(fit["T"]), via="pairs")
                    return
            self._md_manual.content = self._manual_text()

    def set_pairs(self, src: Any, tgt: Any) -> dict[str, Any]:
        """The API's pick path: these pairs replace the picks, their fit becomes the manual pose."""
        fit = fit_pairs(src, tgt)
        with self._lock:
            self.picks = {"src": np.asarray(src, np.float64).tolist(), "tgt": np.asarray(tgt, np.float64).tolist()}
            self.pair_fit = {k: fit[k] for k in ("rmse", "n")}
            with self.server.atomic():
                self._draw_picks()
            self.set_manual(np.asarray(fit["T"]), via="pairs")
        return fit

    def _draw_picks(self) -> None:
        size = max(0.01 * self._scale, 0.005)
        for side in ("src", "tgt"):
            key, p = f"picks_{side}", np.asarray(self.picks[side], np.float64).reshape(-1, 3)
            old = self._handles.pop(key, None)
            if old is not None:
                old.remove()
            if not len(p):
                continue
            col = PICK_COLORS[np.arange(len(p)) % len(PICK_COLORS)]
            # the source's picks in its own frame, under /src: they move with it
            self._handles[key] = self.server.scene.add_point_cloud(
                "/src/manual_picks" if side == "src" else "/manual/picks_tgt", p.astype(np.float32), col, point_size=size,
                point_shape="diamond" if side == "src" else "circle", precision="float32")

    # -- what the API and the panel say -----------------------------------------------------------
    def manual_state(self) -> dict[str, Any]:
        with self._lock:
            T = self.manual
            err = None
            if T is not None and self.history.T_gt is not None:
                err = {"rre_deg": float(metrics.rre(T, self.history.T_gt)),
                       "rte_m": float(metrics.rte(T, self.history.T_gt))}
            return {"active": T is not None, "T": None if T is None else T.tolist(), "via": self.manual_via,
                    "error": err, "picking": self.picking,
                    "picks": {"src": [list(p) for p in self.picks["src"]], "tgt": [list(p) for p in self.picks["tgt"]]},
                    "next_pick": "src" if len(self.picks["src"]) == len(self.picks["tgt"]) else "tgt",
                    "pair_fit": self.pair_fit,
                    "pinned": None if self._pin is None else self._pin[1]}

    def _manual_text(self) -> str:
        if self.manual is None:
            return ("off: 'move source' puts a gizmo on the source (drag its arrows / rings); 'pick pairs' "
                    "takes clicks: a source point, then its target point, 3 pairs or more")
        st = self.manual_state()
        e = st["error"]
        err = f"; vs ground truth RRE {e['rre_deg']:.2f} deg, RTE {100 * e['rte_m']:.1f} cm" if e else ""
        n = len(self.picks["tgt"])
        picks = f"; {n} pairs picked" + (f" (fit RMSE {100 * self.pair_fit['rmse']:.1f} cm)"
                                         if self.pair_fit and "rmse" in self.pair_fit else "") if n else ""
        mode = f", picking: click a {st['next_pick']} point" if self.picking else ""
        return f"manual pose (set by {self.manual_via}){err}{picks}{mode}"


def _translation(t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _nearest_to_ray(x: np.ndarray, origin, direction) -> int | None:
    """The point of ``x`` a click's ray hits: among those near the ray (within twice the nearest one's
    distance, at least 1 cm), the closest to the camera; None for a ray without points ahead."""
    if origin is None or direction is None:
        return None
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    d = d / max(float(np.linalg.norm(d)), 1e-12)
    v = x - o
    t = v @ d
    dist = np.linalg.norm(v - t[:, None] * d[None], axis=1)
    ahead = t > 0
    if not ahead.any():
        return None
    near = ahead & (dist <= max(2.0 * float(dist[ahead].min()), 0.01))
    idx = np.flatnonzero(near)
    return int(idx[np.argmin(t[idx])])


__all__ = ["MAX_COORD", "MAX_PAIRS", "MIN_PAIRS", "ManualMixin", "fit_pairs", "parse_points", "parse_pose"]
