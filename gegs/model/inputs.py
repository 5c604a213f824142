"""What the network reads for one cloud, built from the pipeline's superpoints (no ground truth).

Two steps, so training can cache the expensive one:

1. :func:`scan_features` (numpy, ~0.1 s): from a :class:`~gegs.registration.superpoints.SuperpointCloud`
   (dense level, superpoints, eq. 4 Gaussians) the point level of the lite backbone (grid-subsampled at
   ``point_voxel``) with its FPFH descriptors, and the point-to-superpoint patches. FPFH and the
   partition do not change under a rigid motion, so training computes this once per scan.
2. :func:`side_inputs` (cheap): tensors for the network, optionally after a rigid motion ``A`` of the
   scan and with replaced colors (training's augmentations), and the KPConv pyramid when needed.

Inference (``gegs.registration.learned``) and training (``gegs.train``) both go through these two.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

import numpy as np
import torch

from gegs.geometry.color import convert, rgb_to_hsv
from gegs.geometry.se3 import apply
from gegs.geometry.subsample import partition


@dataclass
class ScanFeatures:
    """One scan in its own frame (numpy).

    dense (M, 3), dense_assign (M,): the dense level and each point's superpoint.
    points (N, 3), rgb (N, 3), fpfh (N, 33), patches (K, P) (-1 padded), assign (N,): the point level.
    sp_xyz (K, 3), sp_cov (K, 3, 3), sp_opacity (K,), sp_rgb (K, 3): superpoint Gaussians (eq. 4).
    normals (N, 3): point-level normals (sign arbitrary; the network reads them sign-invariantly).
    chist (N, 3 * bins): the training-free matcher's neighbourhood HSV histograms (L2-normalized).
    has_color: False when the cloud had no color (grey is used).
    """

    dense: np.ndarray
    dense_assign: np.ndarray
    points: np.ndarray
    rgb: np.ndarray
    fpfh: np.ndarray
    patches: np.ndarray
    assign: np.ndarray
    sp_xyz: np.ndarray
    sp_cov: np.ndarray
    sp_opacity: np.ndarray
    sp_rgb: np.ndarray
    normals: np.ndarray
    chist: np.ndarray
    has_color: bool = True

    def to_npz_dict(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}{f.name}": np.asarray(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_npz(cls, d, prefix: str) -> ScanFeatures:
        kw = {f.name: np.asarray(d[f"{prefix}{f.name}"]) for f in fields(cls)}
        kw["has_color"] = bool(kw["has_color"])
        return cls(**kw)


@dataclass
class SideInputs:
    """One cloud, as tensors.

    Attributes:
        points (N, 3): point level positions. fpfh (N, 33): L2-normalized FPFH. color (N, 3): color
            space vector in about [0, 1]. patches (K, P): point indices per superpoint (-1 padded);
            mask (K, P). assign (N,): each point's superpoint.
        sp_xyz (K, 3), sp_cov (K, 3, 3), sp_opacity (K,), sp_color (K, 3): the superpoint Gaussians
            (eq. 4) and their mean color in the color space; sp_hue (K,) hue in [0, 1) (eq. 23).
        voxel: superpoint grid voxel (m), the length unit of the Gaussian features.
        normals (N, 3): point normals (sign arbitrary). chist (N, 18): neighbourhood HSV histograms.
        desc (N, 51): the training-free matcher's descriptor, L2-normalized [FPFH, 0.6 chist] (the
            point matcher's prior).
        pyramid: KPConv neighbour structure (``backbone='kpconv'`` only), else None.
    """

    points: torch.Tensor
    fpfh: torch.Tensor
    color: torch.Tensor
    patches: torch.Tensor
    mask: torch.Tensor
    assign: torch.Tensor
    sp_xyz: torch.Tensor
    sp_cov: torch.Tensor
    sp_opacity: torch.Tensor
    sp_color: torch.Tensor
    sp_hue: torch.Tensor
    voxel: float
    normals: torch.Tensor
    chist: torch.Tensor
    desc: torch.Tensor
    pyramid: object | None = None

    def to(self, device) -> SideInputs:
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device) if hasattr(v, "to") else v
        return SideInputs(**kw)

    def transformed(self, T: np.ndarray) -> SideInputs:
        """The same cloud moved by the rigid ``T`` (features kept: they are rotation invariant)."""
        T = torch.as_tensor(np.asarray(T), dtype=torch.float32)
        R, t = T[:3, :3], T[:3, 3]
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        kw["points"] = self.points @ R.T + t
        kw["sp_xyz"] = self.sp_xyz @ R.T + t
        kw["sp_cov"] = R @ self.sp_cov @ R.T
        kw["normals"] = self.normals @ R.T
        if self.pyramid is not None:  # neighbour indices are invariant; only the positions move
            kw["pyramid"] = dataclasses.replace(self.pyramid, points=[p @ R.T + t for p in self.pyramid.points])
        return SideInputs(**kw)


def color_channels(space: str, hue_encoding: str = "circular") -> int:
    """Width of :func:`color_vector` for a color space."""
    return 4 if (space == "hsv" and hue_encoding == "circular") else 3


def color_vector(rgb: np.ndarray, space: str, hue_encoding: str = "circular") -> np.ndarray:
    """RGB in [0, 1] -> the network's color vector, each channel in about [-1, 1].

    - ``hsv``, ``hue_encoding='circular'`` (default): ``(s cos 2 pi h, s sin 2 pi h, s, v)``. Hue is an
      angle: as a scalar in [0, 1) it jumps from 1 to 0 at red (the kitchen is red), and it means
      nothing on grey, hence the weighting by saturation. ``'scalar'``: ``(h, s, v)`` (the weights
      shipped before issue #20 read this).
    - ``lab``: :func:`gegs.geometry.color.rgb_to_lab`'s scaling (L / 100, (a + 128) / 255, (b + 128) /
      255), used as is (it was divided by 100 a second time before, so white reached the network as
      ~0.01).
    - ``rgb``: as is.
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    c = convert(rgb, space).astype(np.float32)
    if space == "hsv" and hue_encoding == "circular":
        a = 2.0 * np.pi * c[..., 0]
        c = np.stack([c[..., 1] * np.cos(a), c[..., 1] * np.sin(a), c[..., 1], c[..., 2]], -1).astype(np.float32)
    return c


def descriptor(fpfh: np.ndarray, chist: np.ndarray, color_weight: float = 0.6) -> np.ndarray:
    """The training-free matcher's point descriptor from its parts (``features.compute_descriptors``): unit
    [FPFH, color_weight * histogram]; grey clouds (zero histograms) give FPFH alone."""
    d = np.concatenate([fpfh, color_weight * chist], 1)
    return (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-8)).astype(np.float32)


def scan_features(sc, *, point_voxel: float, patch_size: int) -> ScanFeatures:
    """``sc``: a SuperpointCloud. FPFH radii follow the training-free matcher (2 and 5 voxels)."""
    from gegs.geometry.features import compute_descriptors

    d = compute_descriptors(sc.xyz, sc.rgb, voxel=point_voxel, color_bins=0)
    part = partition(d.xyz, sc.superpoints, patch_size)
    g = sc.gaussians
    return ScanFeatures(
        dense=sc.xyz.astype(np.float32), dense_assign=sc.partition.assign.astype(np.int32),
        points=d.xyz.astype(np.float32), rgb=d.rgb.astype(np.float32), fpfh=d.desc[:, :33].astype(np.float32),
        patches=part.patches.astype(np.int32), assign=part.assign.astype(np.int32),
        sp_xyz=g.means.astype(np.float32), sp_cov=g.covariances.astype(np.float32),
        sp_opacity=g.opacity.astype(np.float32), sp_rgb=g.rgb.astype(np.float32),
        normals=d.normals.astype(np.float32), chist=neighbourhood_histograms(d.xyz, d.rgb, point_voxel),
        has_color=bool(sc.has_color),
    )


def neighbourhood_histograms(xyz: np.ndarray, rgb: np.ndarray, point_voxel: float) -> np.ndarray:
    """The training-free matcher's color block at the point level (same radius and bins as
    ``FPFHMatcherConfig``'s defaults: 5 voxels, 6 bins per HSV channel). (N, 18) float32."""
    from gegs.geometry.features import color_histograms

    return color_histograms(np.asarray(xyz), np.clip(np.asarray(rgb), 0, 1), point_voxel * 5.0, 6)


def side_inputs(f: ScanFeatures, *, sp_voxel: float, color_space: str = "hsv", use_color: bool = True,
                A: np.ndarray | None = None, rgb: np.ndarray | None = None, sp_rgb: np.ndarray | None = None,
                backbone: str = "lite", kpconv_voxel: float = 0.025, patch_size: int = 32,
                hue_encoding: str = "circular", point_voxel: float = 0.06) -> SideInputs:
    """Tensors for the network from cached features, the scan moved by ``A`` (4x4, optional) and its
    colors replaced by ``rgb`` / ``sp_rgb`` (optional; the neighbourhood histograms are then
    recomputed from the new colors)."""
    points, dense, sp_xyz, sp_cov, normals = f.points, f.dense, f.sp_xyz, f.sp_cov, f.normals
    if A is not None:
        A = np.asarray(A, dtype=np.float64)
        points, dense, sp_xyz = apply(A, points), apply(A, dense), apply(A, sp_xyz)
        sp_cov = (A[:3, :3] @ sp_cov @ A[:3, :3].T).astype(np.float32)
        normals = (normals @ A[:3, :3].T).astype(np.float32)
    chist = f.chist
    if rgb is not None and use_color and f.has_color:
        chist = neighbourhood_histograms(f.points, rgb, point_voxel)
    rgb = f.rgb if rgb is None else rgb
    sp_rgb = f.sp_rgb if sp_rgb is None else sp_rgb
    if not (use_color and f.has_color):
        rgb, sp_rgb = np.full_like(rgb, 0.5), np.full_like(sp_rgb, 0.5)
        chist = np.zeros_like(chist)
    patches, assign, fpfh, pyramid = f.patches, f.assign, f.fpfh, None
    if backbone == "kpconv":
        from gegs.geometry.subsample import grid_subsample
        from gegs.model.kpconv import build_pyramid

        level0, _, _ = grid_subsample(dense, None, kpconv_voxel)  # build_pyramid expects points at its voxel
        pyramid = build_pyramid(level0, sp_xyz, kpconv_voxel, num_stages=4)
        from scipy.spatial import cKDTree

        nn = cKDTree(points).query(pyramid.points[1].numpy())[1]  # features of the nearest lite-level point
        fpfh, rgb, chist, normals = fpfh[nn], rgb[nn], chist[nn], normals[nn]
        points = pyramid.points[1].numpy()
        part = partition(points, sp_xyz, patch_size)
        patches, assign = part.patches, part.assign
    t = lambda a, dt=torch.float32: torch.as_tensor(np.ascontiguousarray(a), dtype=dt)  # noqa: E731
    patches = np.asarray(patches, dtype=np.int64)
    return SideInputs(
        points=t(points), fpfh=t(fpfh), color=t(color_vector(rgb, color_space, hue_encoding)),
        patches=t(patches, torch.int64), mask=t(patches >= 0, torch.bool), assign=t(assign, torch.int64),
        sp_xyz=t(sp_xyz), sp_cov=t(sp_cov), sp_opacity=t(f.sp_opacity),
        sp_color=t(color_vector(sp_rgb, color_space, hue_encoding)),
        sp_hue=t(rgb_to_hsv(np.clip(sp_rgb, 0, 1))[:, 0]), voxel=float(sp_voxel), normals=t(normals),
        chist=t(chist), desc=t(descriptor(fpfh, chist)), pyramid=pyramid,
    )


def side_kwargs(mcfg) -> dict:
    """The ModelConfig fields :func:`side_inputs` reads (one place for inference and training)."""
    return dict(color_space=mcfg.color_space, use_color=mcfg.use_color, backbone=mcfg.backbone,
                kpconv_voxel=mcfg.kpconv_voxel, patch_size=mcfg.patch_size, hue_encoding=mcfg.hue_encoding,
                point_voxel=mcfg.point_voxel)


def prepare_side(sc, mcfg, sp_voxel: float) -> tuple[ScanFeatures, SideInputs]:
    """Inference: a SuperpointCloud and a ModelConfig -> (its ScanFeatures, the network's inputs)."""
    f = scan_features(sc, point_voxel=mcfg.point_voxel, patch_size=mcfg.patch_size)
    return f, side_inputs(f, sp_voxel=sp_voxel, **side_kwargs(mcfg))
