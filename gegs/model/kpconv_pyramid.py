"""The KPConv-FPN backbone's neighbour graph (:mod:`gegs.model.kpconv`): the pyramid of grid-subsampled
levels and their padded radius-neighbour, pooling and upsampling indices, built once per cloud with SciPy
on the CPU. Separate from the network because it is data preparation (numpy in, index tensors out):
training caches it, and the network's forward pass only gathers along it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy.spatial import cKDTree

from gegs.geometry.subsample import grid_subsample


@dataclass
class Pyramid:
    """Points per level and the index tensors KPConv needs.

    Level 0 = input points (voxel v), level l = grid-subsampled at v * 2**l; the LAST level's points are
    the given superpoints (not a grid subsample). Index rows are sorted nearest first and padded at the
    end with the sentinel ``N`` of the level they index into.

    Attributes:
        points: [(N_l, 3) float32].
        neighbors: [(N_l, H_l) int64] radius neighbours of level-l points within level l, padded with N_l.
        subsampling: [(N_{l+1}, H) int64] neighbours in level l of level-(l+1) points (strided conv and
            pooling), padded with N_l.
        upsampling: [(N_l, 1) int64] the nearest level-(l+1) point of each level-l point (decoder).
    """

    points: list[torch.Tensor]
    neighbors: list[torch.Tensor]
    subsampling: list[torch.Tensor]
    upsampling: list[torch.Tensor]

    @property
    def num_levels(self) -> int:
        return len(self.points)

    def to(self, device: torch.device | str) -> Pyramid:
        """A copy with every tensor on ``device``."""
        return Pyramid(**{f.name: [t.to(device) for t in getattr(self, f.name)] for f in fields(self)})


def radius_neighbors(
    queries: np.ndarray, support: np.ndarray, radius: float, max_neighbors: int, at_least_one: bool = False
) -> np.ndarray:
    """Support points within ``radius`` of each query, nearest first, at most ``max_neighbors``.

    A bounded k-NN query (cKDTree marks a missing neighbour with index ``len(support)``, which is the
    sentinel convention). Columns that are padding in every row are dropped, as in GeoTransformer's
    stacked neighbour lists, so H <= max_neighbors is the largest neighbour count that occurs.

    Args:
        queries: (N_q, 3). support: (N_s, 3). radius: search radius (m).
        at_least_one: a query with no support point in the radius keeps its single nearest one, so a
            strided row is never empty (a superpoint can sit in a gap between surfaces).
    Returns:
        (N_q, H) int64 indices into ``support``, padded with N_s; H >= 1.
    """
    n = len(support)
    tree = cKDTree(np.asarray(support, dtype=np.float64))
    q = np.asarray(queries, dtype=np.float64)
    k = max(1, min(max_neighbors, n))
    _, idx = tree.query(q, k=k, distance_upper_bound=radius, workers=-1)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(q), k)
    if at_least_one and len(q):
        empty = idx[:, 0] == n
        if empty.any():
            _, nearest = tree.query(q[empty], k=1, workers=-1)
            idx[empty, 0] = nearest
    width = max(1, int((idx < n).sum(1).max(initial=0)))
    return np.ascontiguousarray(idx[:, :width])


def build_pyramid(
    xyz: np.ndarray,
    superpoints: np.ndarray,
    voxel: float,
    num_stages: int = 4,
    radius: float = 2.5,
    max_neighbors: int = 32,
) -> Pyramid:
    """The KPConv-FPN pyramid of one cloud.

    Args:
        xyz: (N, 3) points already grid-subsampled at ``voxel``; they are level 0 as given.
        superpoints: (K, 3) the last level (level ``num_stages - 1``).
        voxel: level-0 voxel (m). Levels 1..num_stages-2 are voxel-mean grid subsamples of ``xyz`` at
            ``voxel * 2**l``.
        radius: neighbour radius at level l is ``radius * voxel * 2**l`` (GeoTransformer: 2.5 voxels,
            doubling per level, the same radius as the KPConv kernels of that level).
        max_neighbors: neighbour lists keep the nearest this many.
    Returns:
        A :class:`Pyramid` on the CPU. ``subsampling[l]`` searches level l with the level-l radius
        (the strided block convolves on the finer level) and keeps the nearest level-l point for a
        query with none in the radius, so no row is all padding; ``upsampling[l]`` is a plain
        nearest-neighbour query, so it is never padded.
    """
    if num_stages < 2:
        raise ValueError(f"num_stages must be >= 2, got {num_stages}")
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    superpoints = np.asarray(superpoints, dtype=np.float32).reshape(-1, 3)
    if len(xyz) == 0 or len(superpoints) == 0:
        raise ValueError(f"need points and superpoints, got {len(xyz)} and {len(superpoints)}")
    levels = [xyz]
    for level in range(1, num_stages - 1):
        levels.append(grid_subsample(xyz, None, voxel * 2**level)[0])
    levels.append(superpoints)

    neighbors, subsampling, upsampling = [], [], []
    for level, pts in enumerate(levels):
        r = radius * voxel * 2**level
        neighbors.append(radius_neighbors(pts, pts, r, max_neighbors))
        if level + 1 < len(levels):
            coarse = levels[level + 1]
            subsampling.append(radius_neighbors(coarse, pts, r, max_neighbors, at_least_one=True))
            _, up = cKDTree(coarse.astype(np.float64)).query(pts.astype(np.float64), k=1, workers=-1)
            upsampling.append(np.asarray(up, dtype=np.int64).reshape(-1, 1))

    def tensors(arrays: list[np.ndarray]) -> list[torch.Tensor]:
        return [torch.from_numpy(a) for a in arrays]

    return Pyramid(tensors(levels), tensors(neighbors), tensors(subsampling), tensors(upsampling))


# ------------------------------------------------------------------------------------- primitives
