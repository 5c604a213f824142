"""Input conditioning and superpoints: dense level, superpoint partition, Gaussians (eq. 4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gegs.config import PreprocessConfig, SuperpointConfig
from gegs.geometry.gaussians import GaussianSet, fit_gaussians
from gegs.geometry.subsample import Partition, grid_subsample, partition
from gegs.types import PointCloud


@dataclass
class SuperpointCloud:
    """One side after the coarse stage's preprocessing.

    Attributes:
        xyz (N, 3), rgb (N, 3): the dense level (grid-subsampled input; grey when the input had no color).
        has_color: whether rgb is real.
        superpoints (K, 3): superpoint positions (coarsest grid level).
        partition: dense points -> superpoints.
        gaussians: one Gaussian per superpoint (eq. 4).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    has_color: bool
    superpoints: np.ndarray
    partition: Partition
    gaussians: GaussianSet


def build_superpoints(cloud: PointCloud, pre: PreprocessConfig, sp: SuperpointConfig) -> SuperpointCloud:
    """Dense level (grid subsample at ``pre.voxel``, capped at ``pre.max_points`` by a fixed-seed random
    subset), superpoints (grid subsample at ``sp.voxel``), patches and their Gaussians."""
    xyz, rgb, _ = grid_subsample(cloud.xyz, cloud.colors_or_grey(), pre.voxel)
    if len(xyz) > pre.max_points:
        keep = np.sort(np.random.default_rng(0).choice(len(xyz), pre.max_points, replace=False))
        xyz, rgb = xyz[keep], rgb[keep]
    sp_xyz, _, _ = grid_subsample(xyz, None, sp.voxel)
    part = partition(xyz, sp_xyz, sp.patch_size)
    g = fit_gaussians(xyz, rgb, part, normal_lambda=sp.normal_lambda, lambda_mode=sp.lambda_mode,
                      min_scale=sp.min_scale)
    return SuperpointCloud(xyz, rgb, cloud.has_color, g.means.copy(), part, g)


class Superpoints:
    """Stage 1 of Fig. 2 (eq. 4), built once from the ``preprocess`` and ``superpoints`` config blocks:
    ``stage(cloud)`` -> :class:`SuperpointCloud`."""

    def __init__(self, pre: PreprocessConfig, sp: SuperpointConfig) -> None:
        self.pre, self.sp = pre, sp

    def __call__(self, cloud: PointCloud) -> SuperpointCloud:
        return build_superpoints(cloud, self.pre, self.sp)
