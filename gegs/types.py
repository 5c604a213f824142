"""Plain data carried between stages: a colored cloud and a registration pair.

Conventions used everywhere in GeGS:

- ``xyz`` is ``(N, 3) float32`` in metres; ``rgb`` is ``(N, 3) float32`` in ``[0, 1]`` or ``None``
  for a geometry-only cloud.
- ``T_gt`` maps the **source into the target frame**: ``x_tgt = T[:3, :3] @ x_src + T[:3, 3]``
  (the convention of ``shared/data/pairs`` and of 3DMatch's ``gt.log`` after inversion where noted).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class PointCloud:
    """A colored point cloud.

    Attributes:
        xyz: (N, 3) float32 positions.
        rgb: (N, 3) float32 colors in [0, 1], or None when the file had no color.
        name: where it came from (file name or label), used in messages.
        warnings: non-fatal problems met while reading (dropped NaN points, missing color, ...).
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    name: str = ""
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float32)
        if self.rgb is not None:
            self.rgb = np.ascontiguousarray(self.rgb, dtype=np.float32)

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
        xyz = (self.xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        return PointCloud(xyz, None if self.rgb is None else self.rgb.copy(), self.name, list(self.warnings))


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
