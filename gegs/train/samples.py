"""Training samples: a ground-truth pair of cached scans, augmented, as network inputs plus targets.

Augmentations (issue #9 / the paper's setup): a random rotation of the source about a random axis (up
to ``rotation_deg``) and a random translation; a random swap of source and target; extra depth noise
along each point's viewing ray (sigma = ``depth_noise`` * z^2, on the positions; the cached FPFH is
that of the clean scan); and a per-channel exposure gain/offset on one side's colors. The network is
rotation-invariant by construction, so the rotation mostly guards the implementation (it is cheap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gegs.geometry.se3 import apply, invert, make_T, random_rotation
from gegs.model.inputs import ScanFeatures, SideInputs, side_inputs, side_kwargs
from gegs.model.losses import patch_overlaps

OVERLAP_RADIUS = 0.0375  # 3DMatch convention at the 2.5 cm dense level


@dataclass
class TrainSample:
    """src, tgt: network inputs; T (4, 4) src -> tgt; overlaps (Ks, Kt) patch overlaps under T."""

    src: SideInputs
    tgt: SideInputs
    T: torch.Tensor
    overlaps: torch.Tensor
    overlap: float
    name: str


def _jitter(f: ScanFeatures, rng: np.random.Generator, sigma: float) -> ScanFeatures:
    if sigma <= 0:
        return f

    def move(p: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(p, axis=1, keepdims=True)
        z = np.abs(p[:, 2:3])
        return (p * (1.0 + rng.normal(0.0, sigma, (len(p), 1)) * z**2 / np.maximum(r, 1e-6))).astype(np.float32)

    return ScanFeatures(**{**f.__dict__, "points": move(f.points), "dense": move(f.dense)})


def crop(f: ScanFeatures, keep: np.ndarray) -> ScanFeatures:
    """Only the superpoints ``keep`` (sorted indices) and the points of their cells."""
    K = len(f.sp_xyz)
    new_sp = -np.ones(K, np.int64)
    new_sp[keep] = np.arange(len(keep))
    kp = new_sp[f.assign] >= 0
    new_pt = -np.ones(len(f.points), np.int64)
    new_pt[kp] = np.arange(int(kp.sum()))
    kd = new_sp[f.dense_assign] >= 0
    patches = f.patches[keep]
    patches = np.where(patches >= 0, new_pt[np.maximum(patches, 0)], -1)
    return ScanFeatures(dense=f.dense[kd], dense_assign=new_sp[f.dense_assign[kd]].astype(np.int32),
                        points=f.points[kp], rgb=f.rgb[kp], fpfh=f.fpfh[kp], patches=patches.astype(np.int32),
                        assign=new_sp[f.assign[kp]].astype(np.int32), sp_xyz=f.sp_xyz[keep], sp_cov=f.sp_cov[keep],
                        sp_opacity=f.sp_opacity[keep], sp_rgb=f.sp_rgb[keep], normals=f.normals[kp],
                        chist=f.chist[kp], has_color=f.has_color)


def crop_pair(src: ScanFeatures, tgt: ScanFeatures, T: np.ndarray, cap: int, rng: np.random.Generator
              ) -> tuple[ScanFeatures, ScanFeatures]:
    """A spatial crop to at most ``cap`` superpoints per side around one anchor: a source superpoint
    with a target superpoint within 20 cm under ``T`` (so the crop keeps overlap), its ``cap`` nearest
    superpoints in each cloud. Bounds the N x N attention of large scans (synthetic rooms reach 1,250)."""
    if len(src.sp_xyz) <= cap and len(tgt.sp_xyz) <= cap:
        return src, tgt
    from scipy.spatial import cKDTree

    s_in_t = apply(T, src.sp_xyz.astype(np.float64))
    tree_t = cKDTree(tgt.sp_xyz)
    d, _ = tree_t.query(s_in_t, k=1)
    cand = np.nonzero(d < 0.2)[0]
    a = int(rng.choice(cand)) if len(cand) else int(rng.integers(len(src.sp_xyz)))
    out = []
    for f, tree, c in ((src, cKDTree(src.sp_xyz), src.sp_xyz[a]), (tgt, tree_t, s_in_t[a])):
        if len(f.sp_xyz) <= cap:
            out.append(f)
            continue
        _, keep = tree.query(c, k=cap)
        out.append(crop(f, np.sort(keep)))
    return out[0], out[1]


def _exposure(rgb: np.ndarray, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    return np.clip(rgb * gain + offset, 0.0, 1.0).astype(np.float32)


def make_sample(src: ScanFeatures, tgt: ScanFeatures, T: np.ndarray, rng: np.random.Generator, *, sp_voxel: float,
                mcfg, rotation_deg: float = 180.0, depth_noise: float = 0.0, exposure: float = 0.0,
                overlap: float = float("nan"), name: str = "", max_superpoints: int = 0) -> TrainSample:
    """One augmented sample. ``T`` maps src into tgt's frame."""
    T = np.asarray(T, dtype=np.float64)
    if rng.random() < 0.5:
        src, tgt, T = tgt, src, invert(T)
    if max_superpoints:
        src, tgt = crop_pair(src, tgt, T, max_superpoints, rng)
    src, tgt = _jitter(src, rng, depth_noise), _jitter(tgt, rng, depth_noise)
    ov = patch_overlaps(src.dense, src.dense_assign, len(src.sp_xyz), tgt.dense, tgt.dense_assign, len(tgt.sp_xyz),
                        T, OVERLAP_RADIUS)
    A = make_T(random_rotation(rng, np.radians(rotation_deg) * rng.random()), rng.normal(0, 1.0, 3))
    T_new = T @ invert(A)  # the source moved by A: x' = A x, so x_tgt = T A^-1 x'
    colors = {}
    if exposure > 0:
        gain = rng.uniform(1 - exposure, 1 + exposure, 3)
        off = rng.uniform(-exposure / 4, exposure / 4, 3)
        side = src if rng.random() < 0.5 else tgt
        colors[id(side)] = (_exposure(side.rgb, gain, off), _exposure(side.sp_rgb, gain, off))
    kw = dict(sp_voxel=sp_voxel, **side_kwargs(mcfg))
    cs, ct = colors.get(id(src), (None, None)), colors.get(id(tgt), (None, None))
    s_in = side_inputs(src, A=A, rgb=cs[0], sp_rgb=cs[1], **kw)
    t_in = side_inputs(tgt, rgb=ct[0], sp_rgb=ct[1], **kw)
    return TrainSample(s_in, t_in, torch.as_tensor(T_new, dtype=torch.float32), torch.from_numpy(ov),
                       float(overlap), name)
