"""Plain data carried between stages: a colored cloud and a registration pair.

Conventions used everywhere in GeGS:

- ``xyz`` is ``(N, 3) float32`` in metres; ``rgb`` is ``(N, 3) float32`` in ``[0, 1]`` or ``None``
  for a geometry-only cloud.
- ``T_gt`` maps the **source into the target frame**: ``x_tgt = T[:3, :3] @ x_src + T[:3, 3]``
  (the convention of ``shared/data/pairs`` and of 3DMatch's ``gt.log`` after inversion where noted).

Open3D interop: :meth:`PointCloud.from_open3d` and :meth:`PointCloud.to_open3d` (Open3D is imported only
there). :func:`cloud_from_arrays` is the one place in-memory arrays are checked and turned into a
:class:`PointCloud` (``gegs.register`` and ``from_open3d`` use it); file readers have their own rules.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gegs.errors import InputError
from gegs.geometry.se3 import apply

COLOR_RULE = ("integer colors are 0-255; float colors are [0, 1], unless some value is above 1: then the "
              "whole array is read as 0-255 (negative, NaN or > 255 values are refused)")
"""How in-memory colors are scaled (:func:`cloud_from_arrays`); pass ``uint8`` to leave no doubt."""
CAMERA_FRAME = "each cloud in its own camera frame (x right, y down, z forward)"
"""``Pair.meta["frame"]`` of a pair whose clouds are single scans in their cameras' frames (RGB-D frames
back-projected, synthetic scans): :func:`gegs.data.pairs.load_pair` gives both clouds the identity
``sensor``."""
_COLOR_TOL = 1e-6  # a float overshoot of [0, 1] this small is arithmetic noise, not 0-255 colors


@dataclass
class PointCloud:
    """A colored point cloud.

    Attributes:
        xyz: (N, 3) float32 positions.
        rgb: (N, 3) float32 colors in [0, 1], or None when the file had no color.
        name: where it came from (file name or label), used in messages.
        warnings: non-fatal problems met while reading (dropped NaN points, missing color, ...).
        sensor: (4, 4) float64 pose of the camera that took this scan, in the cloud's frame (camera x
            right, y down, z forward: OpenCV), or None when unknown (a fused map, a file that does not
            say). An RGB-D frame back-projected in its own camera frame has the identity
            (:data:`CAMERA_FRAME`). Only the free-space check reads it
            (:mod:`gegs.registration.visibility`): a scan also says the space in front of its surfaces
            is empty.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    name: str = ""
    warnings: list[str] = field(default_factory=list)
    sensor: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float32)
        if self.rgb is not None:
            self.rgb = np.ascontiguousarray(self.rgb, dtype=np.float32)
        if self.sensor is not None:
            self.sensor = np.asarray(self.sensor, dtype=np.float64).reshape(4, 4)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def has_color(self) -> bool:
        return self.rgb is not None

    def colors_or_grey(self) -> np.ndarray:
        """Colors, or a constant 0.5 grey for geometry-only clouds (the shared pairs' convention)."""
        if self.rgb is not None:
            return self.rgb
        return np.full_like(self.xyz, 0.5)

    def transformed(self, T: np.ndarray) -> PointCloud:
        """A copy with ``T`` (4x4) applied to the positions."""
        T = np.asarray(T, dtype=np.float64)
        xyz = apply(T, self.xyz.astype(np.float64)).astype(np.float32)
        return PointCloud(xyz, None if self.rgb is None else self.rgb.copy(), self.name, list(self.warnings),
                          None if self.sensor is None else T @ self.sensor)

    @classmethod
    def from_open3d(cls, pc: Any, *, name: str = "") -> PointCloud:
        """A :class:`PointCloud` from an ``open3d.geometry.PointCloud`` (or ``open3d.t.geometry.PointCloud``).

        Colors are used when the cloud has them (Open3D keeps them as floats in [0, 1]; the tensor
        API's ``uint8`` colors are divided by 255; see :data:`COLOR_RULE`); normals are not carried.
        Positions become float32. The point count and range are not checked here (``gegs.register``
        checks them).

        Raises:
            InputError: labelled ``pc``: not an Open3D point cloud, NaN/Inf positions (Open3D's
                ``pc.remove_non_finite_points()`` drops them), colors out of range.
        """
        xyz, rgb = open3d_arrays(pc, "pc")
        return cloud_from_arrays(xyz, rgb, "pc", name=name, min_points=0, max_abs_coord=np.inf)

    def to_open3d(self) -> Any:
        """This cloud as an ``open3d.geometry.PointCloud`` (float64 points; colors when it has them)."""
        import open3d as o3d

        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3))
        if self.rgb is not None:
            pc.colors = o3d.utility.Vector3dVector(np.asarray(self.rgb, dtype=np.float64).reshape(-1, 3))
        return pc


@dataclass
class Pair:
    """A registration problem: move ``src`` onto ``tgt``.

    Attributes:
        src, tgt: the two clouds, each in its own frame.
        T_gt: (4, 4) float64 mapping src into tgt's frame, or None when unknown. Inference never
            reads it; metrics do.
        meta: free-form provenance (dataset, frame ids, voxel size, gt_kind, has_rgb, overlap, ...).
        name: a short label for listings.
    """

    src: PointCloud
    tgt: PointCloud
    T_gt: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        if self.T_gt is not None:
            self.T_gt = np.asarray(self.T_gt, dtype=np.float64).reshape(4, 4)

    @property
    def has_gt(self) -> bool:
        return self.T_gt is not None


def open3d_arrays(pc: Any, label: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Positions and colors (None without) of an Open3D point cloud, legacy or tensor API, as numpy.

    Raises:
        InputError: labelled ``label`` when ``pc`` is not an Open3D point cloud.
    """
    o3d = sys.modules.get("open3d")  # an Open3D object exists only once open3d is imported
    if o3d is not None and isinstance(pc, o3d.geometry.PointCloud):
        xyz = np.asarray(pc.points, dtype=np.float64).reshape(-1, 3)
        return xyz, (np.asarray(pc.colors).copy() if pc.has_colors() else None)
    if o3d is not None and isinstance(pc, o3d.t.geometry.PointCloud):
        if "positions" not in pc.point:
            return np.zeros((0, 3)), None
        xyz = pc.point.positions.cpu().numpy()
        return xyz, (pc.point.colors.cpu().numpy() if "colors" in pc.point else None)
    raise InputError(label, "not an Open3D point cloud", expected="open3d.geometry.PointCloud",
                     got=type(pc).__name__)


def cloud_from_arrays(
    xyz: Any,
    rgb: Any | None,
    label: str,
    *,
    name: str = "",
    min_points: int = 16,
    max_abs_coord: float = 1e4,
) -> PointCloud:
    """Check in-memory positions and colors and build a :class:`PointCloud` (float32; colors in [0, 1]).

    Stricter than the file readers, which drop NaN points with a warning: an array in memory is the
    caller's to fix, so NaN/Inf positions or colors are refused. Colors follow :data:`COLOR_RULE`
    (0-255 floats are noted in ``warnings``).

    Raises:
        InputError: labelled ``label`` (the argument), naming ``xyz`` or ``rgb``: not numeric, wrong
            shape, NaN/Inf, fewer than ``min_points`` points, ``|coord| > max_abs_coord`` (metres
            expected), colors out of range or of another length.
    """
    xyz = np.asarray(xyz)
    if xyz.dtype.kind not in "iuf":
        raise InputError(label, "positions are not numbers", expected="a float or integer array",
                         got=f"dtype {xyz.dtype}", field="xyz")
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(label, "positions have the wrong shape", expected="(N, 3)", got=f"shape {xyz.shape}",
                         field="xyz")
    n = int(xyz.shape[0])
    xyz64 = xyz.astype(np.float64, copy=False)
    bad = ~np.isfinite(xyz64).all(axis=1)
    if bad.any():
        raise InputError(label, "positions contain NaN/Inf", expected="finite coordinates",
                         got=f"{int(bad.sum())} of {n} points non-finite", field="xyz")
    if n < min_points:
        raise InputError(label, "too few points", expected=f"at least {min_points}", got=n, field="xyz")
    if n and (max_abs := float(np.abs(xyz64).max())) > max_abs_coord:
        raise InputError(label, "coordinates out of range (metres expected; subtract a common origin from "
                         "georeferenced clouds)", expected=f"|coord| <= {max_abs_coord:g}",
                         got=f"max |coord| {max_abs:.4g}", field="xyz")
    warnings: list[str] = []
    out_rgb = None if rgb is None else unit_colors(rgb, label, warnings, n=n)
    return PointCloud(xyz64.astype(np.float32), out_rgb, name, warnings)


def unit_colors(rgb: Any, label: str, warnings: list[str], *, n: int | None = None, field: str = "rgb",
                nonfinite: str = "refuse") -> np.ndarray:
    """The one color rule (:data:`COLOR_RULE`) for every way colors enter (in-memory arrays, pair files,
    cloud files): -> float32 in [0, 1], a note in ``warnings`` when floats were read as 0-255.

    ``nonfinite``: ``'refuse'`` (arrays in memory are the caller's to fix) or ``'grey'`` (a file's NaN
    colors become 0.5 grey, noted: the position is still good). ``n``: the expected row count.
    Raises InputError labelled ``label`` naming ``field``."""
    rgb = np.asarray(rgb)
    if rgb.dtype.kind not in "iuf":
        raise InputError(label, "colors are not numbers", expected="float or integer colors",
                         got=f"dtype {rgb.dtype}", field=field)
    n = rgb.shape[0] if n is None and rgb.ndim == 2 else n
    if rgb.shape != (n, 3):
        raise InputError(label, "colors do not match the positions", expected=f"shape ({n}, 3)",
                         got=f"shape {rgb.shape}", field=field)
    if n == 0:
        return rgb.astype(np.float32)
    c = rgb.astype(np.float64)
    bad = ~np.isfinite(c).all(axis=1)
    if bad.any():
        if nonfinite == "refuse":
            raise InputError(label, "colors contain NaN/Inf", expected="finite colors",
                             got=f"{int(bad.sum())} of {n} points non-finite", field=field)
        c[bad] = 0.5
    good = c[~bad]
    integer = rgb.dtype.kind in "iu"
    lo, hi = (float(good.min()), float(good.max())) if good.size else (0.5, 0.5)
    if lo < -_COLOR_TOL or hi > 255.0:
        raise InputError(label, "colors out of range", expected="0..255" if integer else "[0, 1] or 0..255",
                         got=f"min {lo:.4g}, max {hi:.4g}", field=field)
    if integer or hi > 1.0 + _COLOR_TOL:
        c[~bad] /= 255.0
        if not integer:
            warnings.append(f"colors read as 0-255 (max {hi:.4g} > 1): scaled by 1/255")
    if bad.any():
        warnings.append(f"set {int(bad.sum())} of {n} points with NaN/Inf colors to grey 0.5")
    return np.clip(c, 0.0, 1.0).astype(np.float32)
