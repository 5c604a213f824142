""":func:`describe`: a JSON-ready summary of a loaded cloud (what ``gegs info`` prints).

Separate because it reads no file: it only summarises a :class:`PointCloud`. The module is named
``summary`` rather than ``describe`` so that the submodule does not shadow the function
``gegs.io.describe`` re-exported by the package.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gegs.types import PointCloud


def describe(cloud: PointCloud) -> dict[str, Any]:
    """JSON-ready summary of a cloud (used by ``gegs info``).

    Keys: ``name``, ``num_points``, ``bounds_min``/``bounds_max``/``extent``/``centroid`` (3 floats each, None
    when empty), ``has_color``, ``color_mean``/``color_std`` (per channel, None without color), ``warnings``.
    """
    xyz = np.asarray(cloud.xyz, dtype=np.float64).reshape(-1, 3)
    n = int(xyz.shape[0])

    def vec(a: np.ndarray) -> list[float]:
        return [float(v) for v in a]

    out: dict[str, Any] = {
        "name": cloud.name,
        "num_points": n,
        "bounds_min": vec(xyz.min(0)) if n else None,
        "bounds_max": vec(xyz.max(0)) if n else None,
        "extent": vec(xyz.max(0) - xyz.min(0)) if n else None,
        "centroid": vec(xyz.mean(0)) if n else None,
        "has_color": cloud.rgb is not None,
        "color_mean": None,
        "color_std": None,
        "warnings": list(cloud.warnings),
    }
    if cloud.rgb is not None and n:
        rgb = np.asarray(cloud.rgb, dtype=np.float64)
        out["color_mean"] = vec(rgb.mean(0))
        out["color_std"] = vec(rgb.std(0))
    return out
