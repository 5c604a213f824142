"""One RGB-D scan of a scene: a pinhole camera casts a ray per pixel; depth and color noise; back-projection; voxel grid.

Part of :mod:`gegs.data.synthetic` (its docstring describes the whole generator)."""

from __future__ import annotations

import numpy as np

from gegs.data.synthetic.config import Intrinsics, SynthConfig
from gegs.data.synthetic.scene import Scene
from gegs.errors import ConfigError
from gegs.geometry.neighbors import voxel_downsample
from gegs.geometry.se3 import rigid_problem
from gegs.types import PointCloud


def _as_intrinsics(intrinsics: Intrinsics | np.ndarray | dict, config: SynthConfig) -> Intrinsics:
    if isinstance(intrinsics, Intrinsics):
        return intrinsics
    if isinstance(intrinsics, dict):
        return Intrinsics(**intrinsics)
    K = np.asarray(intrinsics, dtype=np.float64)
    if K.shape != (3, 3):
        raise ConfigError(f"scan: intrinsics must be Intrinsics, a dict or a 3x3 K, got shape {K.shape}")
    return Intrinsics(config.width, config.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def scan(
    scene: Scene,
    cam_to_world: np.ndarray,
    intrinsics: Intrinsics | np.ndarray | dict,
    rng: np.random.Generator | np.random.SeedSequence | int | None,
    config: SynthConfig | None = None,
    *,
    with_color: bool = True,
    name: str = "synthetic scan",
) -> PointCloud:
    """One simulated RGB-D scan, as a voxel-downsampled colored cloud in the camera's own frame.

    Args:
        scene: from :func:`make_scene`.
        cam_to_world: 4x4 camera pose (OpenCV camera: x right, y down, z forward).
        intrinsics: :class:`Intrinsics`, its dict, or a 3x3 K (size then from ``config``).
        rng: noise stream. Depth noise is drawn first as one value per pixel, then color noise as
            three per pixel, so the noise at a pixel does not depend on what the other pixels hit
            and a geometry-only scan (``with_color=False``) has the same points as a full one.
        config: noise levels, depth range and voxel (defaults: ``SynthConfig()``).
        with_color: evaluate textures (else ``rgb`` is None; positions are unchanged).
    Returns:
        PointCloud with float32 xyz (camera frame, metres) and rgb in [0, 1].
    """
    config = config or SynthConfig()
    intr = _as_intrinsics(intrinsics, config)
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    P = np.asarray(cam_to_world, dtype=np.float64)
    problem = rigid_problem(P)
    if problem is not None:
        raise ConfigError(f"scan: cam_to_world must be a 4x4 rigid transform ({problem})")
    d_cam = intr.ray_dirs()
    d_world = d_cam @ P[:3, :3].T
    origins = np.broadcast_to(P[:3, 3], d_world.shape)
    hit = scene.cast(origins, d_world)
    z = hit["t"]  # ray directions have unit z, so the hit parameter is the depth
    n_pix = len(z)
    finite = np.isfinite(z)
    z_true = np.where(finite, z, 0.0)
    if config.depth_noise > 0 or config.depth_noise_quad > 0:
        sigma = config.depth_noise + config.depth_noise_quad * z_true**2
        z_meas = z_true + sigma * rng.standard_normal(n_pix)
    else:
        z_meas = z_true
    if config.depth_quantization > 0:  # structured light measures disparity (1/z) in steps: depth steps ~ q z^2
        q = config.depth_quantization
        disp = np.round(1.0 / np.maximum(z_meas, 1e-6) / q) * q
        z_meas = np.where(disp > 0, 1.0 / np.maximum(disp, 1e-12), np.inf)
    keep = finite & (z_meas > config.min_depth) & (z_meas < config.max_depth)
    dropout = config.grazing_dropout > 0 or config.dark_dropout > 0
    if dropout:  # drawn after the noises above, so a scan without dropout is unchanged
        u_drop = rng.random(n_pix)
    if config.grazing_dropout > 0:
        d_unit = d_world / np.linalg.norm(d_world, axis=1, keepdims=True)
        cos_inc = np.abs(np.einsum("ij,ij->i", d_unit, np.where(finite[:, None], hit["normal"], 0.0)))
        keep &= u_drop >= config.grazing_dropout * np.clip((0.35 - cos_inc) / 0.35, 0.0, 1.0)
    rgb = None
    if with_color or config.dark_dropout > 0:
        cnoise = rng.standard_normal((n_pix, 3)) if (with_color and config.color_noise > 0) else None
        p_world = P[:3, 3] + d_world[keep] * z_true[keep, None]
        obj = hit["obj"][keep]
        normals = hit["normal"][keep]
        rgb = np.zeros((len(p_world), 3))
        for oi in np.unique(obj):
            m = obj == oi
            rgb[m] = scene.objects[int(oi)].texture.evaluate(p_world[m])
        if config.lighting > 0:
            s = scene.shade(p_world, normals)
            rgb *= (1.0 + config.lighting * (s - 1.0))[:, None]
        if config.dark_dropout > 0:  # low-albedo surfaces return too little IR
            lum = rgb @ np.array([0.299, 0.587, 0.114])
            lost = u_drop[keep] < config.dark_dropout * np.clip((0.15 - lum) / 0.15, 0.0, 1.0)
            idx = np.nonzero(keep)[0]
            keep[idx[lost]] = False
            rgb = rgb[~lost]
        if cnoise is not None:
            rgb += config.color_noise * cnoise[keep]
        rgb = np.clip(rgb, 0.0, 1.0)
        if not with_color:
            rgb = None
    xyz = d_cam[keep] * z_meas[keep, None]
    if len(xyz) == 0:
        return PointCloud(np.zeros((0, 3), np.float32), None if rgb is None else np.zeros((0, 3), np.float32), name)
    xyz_d, rgb_d = voxel_downsample(xyz, rgb, config.voxel)
    if rgb_d is not None:
        rgb_d = np.clip(rgb_d, 0.0, 1.0)
    return PointCloud(xyz_d, rgb_d, name, sensor=np.eye(4))  # camera frame: the camera at the origin
