"""Free-space consistency of a pose: does it put one scan where the other camera saw empty space?

A depth camera says more than where surfaces are: along every ray it also says the space in front of
the surface is empty. Under a wrong pose, part of one scan often lands in that empty space of the other
(a kitchen laid onto another part of itself, two rooms whose floors touch); under the right pose only
depth noise and moving things do. Measured on the calibration rows (issue #21,
``benchmarks/free_space.py``): at correct 7-Scenes poses the violation is a few percent, at wrong ones
tens of percent (ROC AUC 1.000 against the shipped confidence's 0.984-0.995 on 570 kitchen poses); the
issue's example, a pose 56 cm off called "registered, 50% of the source on the target", had 23% of its
points in space the other camera saw through (2% at the true pose).

It needs each scan's viewpoint (:attr:`gegs.types.PointCloud.sensor`): RGB-D frames and synthetic scans
carry it; a fused map has no single viewpoint and a plain cloud file does not say, so there the check
does not apply (NaN) and the confidence reads the other evidence alone.

A camera's "depth image" here is a grid over the ray directions ``(x/z, y/z)`` of ``cell`` tangent units
(0.004 ~ 0.23 deg, a few pixels of a 640 x 480 Kinect) holding the nearest point's depth: no intrinsics
are needed, only the viewpoint.

Silhouette edges: a pose a few centimetres off (correct by the bench's 15 deg / 30 cm) shifts a foreground
object's points onto the background rays beside it, in front of the background: a violation by the
letter, but the same scene. So a point counts only if it lies in front of the *nearest* surface within
``reach`` cells of its ray (a min filter over the depth image). Chosen on the calibration's select split
(``benchmarks/success_gate.py --refresh-free-space``, ``--reach``): ROC AUC of wrong vs correct poses
0.918 at 0 cells, 0.932 at 1, 0.940 at 2, 0.951 at 4. On ICL-NUIM (noise-free depth, a cluttered room)
the ground truth read 4-6% ray by ray, ~0 at 4 cells.
"""

from __future__ import annotations

import numpy as np

from gegs.geometry.se3 import apply, invert

CELL = 0.004
MARGIN = 0.05  # m: a point this far in front of the seen surface (plus REL x its depth) is in free space
REL = 0.02  # Kinect-like depth noise is ~1.5% of z
REACH = 4  # cells: the angular slack at silhouette edges (4 x 0.23 deg; a 3.2 cm shift at 2 m)
MAX_POINTS = 300_000  # per cloud (FreeSpace reads a larger one on an even stride)
TAN_LIMIT = 3.0  # rays beyond 72 deg off the axis are ignored: no depth camera sees there, and the grid stays
#                  at most (2 x 3 / CELL)^2 = 2.25 M cells (18 MB) whatever the cloud


def _thin(xyz: np.ndarray, n: int) -> np.ndarray:
    """At most about ``n`` points of ``xyz`` (an even stride), as float64."""
    step = max(1, -(-len(xyz) // n))
    return np.asarray(xyz[::step], dtype=np.float64)


def _rays(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which points lie in front of a camera at the origin looking along +z, and their ray directions
    ``(x/z, y/z)`` (the depth image's coordinates), (N,) bool and (n, 2)."""
    ok = xyz[:, 2] > 1e-6
    return ok, xyz[ok, :2] / xyz[ok, 2:3]


def nearest_within(img: np.ndarray, reach: int) -> np.ndarray:
    """Each cell's smallest value within ``reach`` cells (a (2 reach + 1)^2 window, separable min filter;
    outside the image counts as nothing seen)."""
    if reach <= 0:
        return img
    H, W = img.shape
    pad = np.pad(img, reach, constant_values=np.inf)
    rows = pad[:H, reach:reach + W].copy()
    for d in range(1, 2 * reach + 1):
        np.minimum(rows, pad[d:d + H, reach:reach + W], out=rows)
    cols = np.pad(rows, ((0, 0), (reach, reach)), constant_values=np.inf)
    out = cols[:, :W].copy()
    for d in range(1, 2 * reach + 1):
        np.minimum(out, cols[:, d:d + W], out=out)
    return out


def depth_image(xyz: np.ndarray, cell: float = CELL, reach: int = REACH):
    """The nearest surface along each ray of a camera at the origin looking along +z: ``(img, lo)``, a
    grid over (x/z, y/z) of ``cell`` with the smallest z of the points in each cell, or within ``reach``
    cells of it (:func:`nearest_within`; inf: none), and its lower corner; None when no point lies in
    front of the camera (not a scan in its camera's frame)."""
    ok, uv = _rays(xyz)
    keep = (np.abs(uv) <= TAN_LIMIT).all(1)
    ok[ok] = keep
    if not ok.any():
        return None
    uv = uv[keep]
    lo = uv.min(0)
    ij = np.floor((uv - lo) / cell).astype(np.int64)
    shape = ij.max(0) + 1
    img = np.full(int(shape[0]) * int(shape[1]), np.inf)
    np.minimum.at(img, ij[:, 0] * shape[1] + ij[:, 1], xyz[ok, 2])
    return nearest_within(img.reshape(shape), reach), lo


def violations_into(points: np.ndarray, depth, cell: float = CELL, margin: float = MARGIN,
                    rel: float = REL) -> tuple[int, int]:
    """Of ``points`` (N, 3) in the camera's frame that fall on a ray where the camera saw a surface
    (``depth``: :func:`depth_image`), how many lie in front of it by more than ``margin + rel * z`` (in the
    space the camera saw through), and how many fell on such a ray."""
    if depth is None:
        return 0, 0
    img, lo = depth
    ok, uv = _rays(points)
    ij = np.floor((uv - lo) / cell).astype(np.int64)
    inside = (ij >= 0).all(1) & (ij[:, 0] < img.shape[0]) & (ij[:, 1] < img.shape[1])
    zs = points[ok, 2][inside]
    zt = img[ij[inside, 0], ij[inside, 1]]
    seen = np.isfinite(zt)
    front = zs[seen] < zt[seen] - (margin + rel * zt[seen])
    return int(front.sum()), int(seen.sum())


def free_space_violation(src_xyz: np.ndarray, tgt_xyz: np.ndarray, T: np.ndarray, cell: float = CELL,
                         margin: float = MARGIN, rel: float = REL, reach: int = REACH) -> float:
    """The larger of two fractions: source points (moved by ``T``, src -> tgt) in the space the target
    camera saw through, and target points (moved by ``T^-1``) in the source camera's. Both clouds in
    their own camera frames (camera at the origin looking along +z). NaN when no point of either cloud
    falls on a ray the other camera saw (nothing to say)."""
    return FreeSpace(src_xyz, tgt_xyz, cell=cell, margin=margin, rel=rel, reach=reach)(T)


class FreeSpace:
    """``FreeSpace(src_xyz, tgt_xyz, src_sensor, tgt_sensor)(T)`` -> :func:`free_space_violation` of pose
    ``T`` (src -> tgt, the clouds' own frames). The sensors (4x4 camera poses in each cloud's frame,
    identity by default) move the clouds into their cameras' frames once; both depth images are built
    once, so each pose read (coarse, then refined) costs two projections."""

    def __init__(self, src_xyz: np.ndarray, tgt_xyz: np.ndarray, src_sensor: np.ndarray | None = None,
                 tgt_sensor: np.ndarray | None = None, *, cell: float = CELL, margin: float = MARGIN,
                 rel: float = REL, reach: int = REACH) -> None:
        self.S_src = np.eye(4) if src_sensor is None else np.asarray(src_sensor, np.float64)
        self.S_tgt = np.eye(4) if tgt_sensor is None else np.asarray(tgt_sensor, np.float64)
        # camera frames; a cloud above MAX_POINTS is read on an even stride of it (the calibration's clouds
        # have 12-65k points, so nothing it read changes; a 10M-point scan costs what a 300k one does)
        self.src = apply(invert(self.S_src), _thin(np.asarray(src_xyz), MAX_POINTS))
        self.tgt = apply(invert(self.S_tgt), _thin(np.asarray(tgt_xyz), MAX_POINTS))
        self.cell, self.margin, self.rel = cell, margin, rel
        self.depth_src, self.depth_tgt = depth_image(self.src, cell, reach), depth_image(self.tgt, cell, reach)

    def __call__(self, T: np.ndarray) -> float:
        Tc = invert(self.S_tgt) @ np.asarray(T, np.float64) @ self.S_src  # source camera -> target camera
        a = violations_into(apply(Tc, self.src), self.depth_tgt, self.cell, self.margin, self.rel)
        b = violations_into(apply(invert(Tc), self.tgt), self.depth_src, self.cell, self.margin, self.rel)
        if a[1] == 0 and b[1] == 0:
            return float("nan")
        return max(a[0] / max(a[1], 1), b[0] / max(b[1], 1))

    @classmethod
    def of(cls, pair, mode: str = "auto") -> FreeSpace | None:
        """The check for ``pair`` under ``estimator.free_space``: ``'auto'``: where both clouds carry
        their ``sensor``; ``'camera'``: also where they do not (each taken as a scan in its camera's
        frame); ``'off'``: never. None where it does not apply."""
        if mode == "off":
            return None
        s, t = pair.src.sensor, pair.tgt.sensor
        if mode == "auto" and (s is None or t is None):
            return None
        return cls(pair.src.xyz, pair.tgt.xyz, s, t)
