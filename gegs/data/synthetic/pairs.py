"""Pairs: two scans of one scene at a requested overlap (a bracketed search on the camera path), the demo pair, the flat wall.

Part of :mod:`gegs.data.synthetic` (its docstring describes the whole generator)."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from gegs.data.synthetic.camera_paths import _make_path, _Path, _place_camera1
from gegs.data.synthetic.config import (
    _MAX_EVALS,
    _TOL_ACCEPT,
    _TOL_GOAL,
    _TOL_LAST,
    DEMO_OVERLAP,
    DEMO_SEED,
    Intrinsics,
    SynthConfig,
    _streams,
    is_eval_seed,
)
from gegs.data.synthetic.scan import scan
from gegs.data.synthetic.scene import _seed_of, make_scene
from gegs.data.synthetic.textures import fbm
from gegs.errors import ConfigError
from gegs.geometry.neighbors import OVERLAP_RADIUS, OVERLAP_VOXEL, overlap_bin, voxel_downsample
from gegs.geometry.se3 import invert
from gegs.types import CAMERA_FRAME, Pair, PointCloud


class _OverlapRef:
    """:func:`gegs.geometry.neighbors.overlap_ratio` against a fixed source, result for result
    identical (same voxelization, transform and radius test) but faster: the source voxelization
    is done once and KD-tree queries stop at the radius (an unbounded nearest-neighbour query from
    far-away points is what makes the plain version slow)."""

    def __init__(self, src_xyz: np.ndarray) -> None:
        self.src = np.asarray(voxel_downsample(src_xyz, None, OVERLAP_VOXEL)[0], dtype=np.float64)

    def ratio(self, tgt_xyz: np.ndarray, T: np.ndarray) -> tuple[float, float]:
        from scipy.spatial import cKDTree

        if len(self.src) == 0 or len(tgt_xyz) == 0:
            return 0.0, 0.0
        T = np.asarray(T, dtype=np.float64)
        tgt = np.asarray(voxel_downsample(tgt_xyz, None, OVERLAP_VOXEL)[0], dtype=np.float64)
        src_in_tgt = self.src @ T[:3, :3].T + T[:3, 3]
        bound = OVERLAP_RADIUS * 1.01 + 1e-6

        def frac(a: np.ndarray, b: np.ndarray) -> float:
            d, _ = cKDTree(b).query(a, k=1, workers=-1, distance_upper_bound=bound)
            return float(np.mean(d <= OVERLAP_RADIUS))

        return frac(src_in_tgt, tgt), frac(tgt, src_in_tgt)


def _exposure(rng: np.random.Generator, strength: float) -> tuple[np.ndarray, np.ndarray]:
    lg = math.log(1.25)
    common = rng.uniform(-0.6, 0.6) * lg
    chan = rng.uniform(-0.4, 0.4, 3) * lg
    offset = rng.uniform(-0.03, 0.03, 3)
    return np.exp(strength * (common + chan)), strength * offset


def make_pair(config: SynthConfig | None = None, **overrides: Any) -> Pair:
    """A synthetic pair of scans of one procedural room with the requested overlap.

    Args:
        config: a :class:`SynthConfig` (defaults when None); ``overrides`` replace its fields,
            e.g. ``make_pair(overlap=0.3, seed=4)``.
    Returns:
        Pair with ``src`` (camera 1), ``tgt`` (camera 2, with the exposure change), each in its own
        camera frame, ``T_gt = inv(P_tgt) @ P_src`` (src into tgt), name
        ``synth_ov{int(overlap*100)}_s{seed}`` and meta (dataset, seed, requested/measured overlap,
        overlap_bin, intrinsics, voxel_size, gt_kind, has_rgb, camera poses, exposure, search info).
    Raises:
        ConfigError: an unknown or out-of-range field, or an overlap this seed's camera paths
            cannot reach within 0.05.
    """
    config = config if config is not None else SynthConfig()
    if not isinstance(config, SynthConfig):
        raise ConfigError(f"make_pair: config must be a SynthConfig, got {type(config).__name__}")
    if overrides:
        names = {f.name for f in dataclasses.fields(SynthConfig)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ConfigError(f"make_pair: unknown SynthConfig field(s) {unknown}; known: {sorted(names)}")
        config = dataclasses.replace(config, **overrides)
    config.validate()
    t0 = time.perf_counter()
    seed = int(config.seed)
    streams = _streams(seed)
    scene = make_scene(seed, config)
    intr = Intrinsics.from_config(config)
    P1 = _place_camera1(scene, np.random.default_rng(streams["camera"]), config)
    src = scan(scene, P1, intr, np.random.default_rng(streams["noise_src"]), config, name=f"synth s{seed} src")
    path_streams = streams["motion"].spawn(config.max_paths)
    target = float(config.overlap)

    src_ov = _OverlapRef(src.xyz)

    def measure(path: _Path, s: float) -> tuple[float, float]:
        P2 = path.pose(s)
        tgt = scan(scene, P2, intr, np.random.default_rng(streams["noise_tgt"]), config, with_color=False)
        return src_ov.ratio(tgt.xyz, invert(P2) @ P1)

    n_evals = 0
    best: tuple[float, int, float, _Path, float] | None = None  # (|err|, path index, s, path, measured)
    for k in range(config.max_paths):
        path = _make_path(scene, P1, np.random.default_rng(path_streams[k]), config)
        cache: dict[float, float] = {}

        def g(s: float, k: int = k, path: _Path = path, cache: dict[float, float] = cache) -> float:
            nonlocal n_evals, best
            if s not in cache:
                n_evals += 1
                cache[s] = min(measure(path, s)) - target
                err = abs(cache[s])
                if best is None or err < best[0]:
                    best = (err, k, s, path, cache[s] + target)
            return cache[s]

        a, b = 0.0, 1.0
        fa, fb = g(a), g(b)
        if fa < 0 or fb > 0:  # the path cannot bracket the request
            if best is not None and best[0] <= _TOL_GOAL:
                break
            continue
        side = 0
        for _ in range(_MAX_EVALS):
            if best[0] <= _TOL_GOAL or b - a < 1e-4:
                break
            s = b - fb * (b - a) / (fb - fa)  # false position with the Illinois correction
            s = min(max(s, a + 0.02 * (b - a)), b - 0.02 * (b - a))
            fs = g(s)
            if fs > 0:
                a, fa = s, fs
                if side == 1:
                    fb *= 0.5
                side = 1
            else:
                b, fb = s, fs
                if side == -1:
                    fa *= 0.5
                side = -1
        if best[0] <= _TOL_ACCEPT:
            break
    if best is None or best[0] > _TOL_LAST:
        got = "nothing measurable" if best is None else f"closest measured {best[4]:.3f}"
        raise ConfigError(
            f"make_pair: overlap {target:.2f} cannot be reached for seed {seed} after "
            f"{config.max_paths} camera paths ({got}); try another seed or overlap"
        )
    _, path_index, s_best, path, _ = best
    P2 = path.pose(s_best)
    tgt = scan(scene, P2, intr, np.random.default_rng(streams["noise_tgt"]), config, name=f"synth s{seed} tgt")
    gains, offsets = _exposure(np.random.default_rng(streams["exposure"]), config.exposure_strength)
    if config.exposure_strength > 0:
        tgt.rgb = np.clip(tgt.rgb * gains.astype(np.float32) + offsets.astype(np.float32), 0.0, 1.0).astype(np.float32)
    wb = np.ones(3)
    if config.white_balance > 0:  # the source camera's own white balance (per channel, mean 1)
        wb = np.exp(config.white_balance * np.random.default_rng([seed, 77]).uniform(-0.17, 0.17, 3))
        src.rgb = np.clip(src.rgb * wb.astype(np.float32), 0.0, 1.0).astype(np.float32)
    T_gt = invert(P2) @ P1
    ov_src, ov_tgt = src_ov.ratio(tgt.xyz, T_gt)  # == overlap_ratio(src.xyz, tgt.xyz, T_gt)
    if abs(min(ov_src, ov_tgt) - target) > _TOL_LAST:  # cannot happen: same points as measured
        raise ConfigError(f"make_pair: final overlap {min(ov_src, ov_tgt):.3f} misses the request {target:.2f}")
    meta = {
        "dataset": "gegs synthetic",
        "seed": seed,
        "eval_seed": is_eval_seed(seed),
        "overlap_requested": target,
        "overlap_src": ov_src,
        "overlap_tgt": ov_tgt,
        "overlap": min(ov_src, ov_tgt),
        "overlap_bin": overlap_bin(min(ov_src, ov_tgt)),
        "intrinsics": intr.as_dict(),
        "voxel_size": float(config.voxel),
        "gt_kind": "exact (synthetic)",
        "has_rgb": True,
        "frame": CAMERA_FRAME,
        "cam_to_world_src": P1.tolist(),
        "cam_to_world_tgt": P2.tolist(),
        "exposure_gain": (gains if config.exposure_strength > 0 else np.ones(3)).tolist(),
        "exposure_offset": (offsets if config.exposure_strength > 0 else np.zeros(3)).tolist(),
        "room_size": list(scene.size),
        "n_objects": len(scene.objects),
        "depth_noise": [float(config.depth_noise), float(config.depth_noise_quad)],
        "color_noise": float(config.color_noise),
        "white_balance_src": wb.tolist(),
        "search": {"path": path_index, "s": s_best, "evals": n_evals, **path.as_dict()},
        "n_src": len(src),
        "n_tgt": len(tgt),
        "gen_seconds": time.perf_counter() - t0,
    }
    return Pair(src, tgt, T_gt, meta, name=f"synth_ov{int(round(target * 100))}_s{seed}")


def demo_pair() -> Pair:
    """The app's built-in demo: a fixed-seed pair at 50% overlap, ~30-60k points per side."""
    return make_pair(SynthConfig(overlap=DEMO_OVERLAP, seed=DEMO_SEED))


def flat_wall_pair(seed: int = 0, n_points: int = 40_000, size: tuple[float, float] = (3.0, 2.0),
                   distance: float = 2.0, slide: tuple[float, float] = (0.06, -0.04), spin_deg: float = 2.0,
                   depth_noise: float = 0.001) -> tuple[Pair, np.ndarray]:
    """A textured flat wall scanned twice with different sampling: geometry alone cannot tell where
    on the wall the source sits (two translations and the in-plane rotation are free); color can.

    Returns the pair (T_gt = identity: both scans in one frame) and a start pose slid along the wall
    by ``slide`` (m) and spun by ``spin_deg`` about the wall's normal, for refinement tests.
    """
    rng = np.random.default_rng(seed)
    w, h = size
    sd = _seed_of(rng)

    def scan_wall(k: int) -> PointCloud:
        r = np.random.default_rng([seed, k])
        uv = (r.random((n_points, 2)) - 0.5) * np.array([w, h])
        xyz = np.c_[uv, distance + depth_noise * r.standard_normal(n_points)]
        p = np.c_[uv, np.zeros(n_points)]
        rgb = np.stack([0.15 + 0.7 * fbm(p, 1.2, sd + c, octaves=3) for c in range(3)], 1)
        return PointCloud(xyz.astype(np.float32), np.clip(rgb, 0, 1).astype(np.float32), name=f"wall_{k}")

    src, tgt = scan_wall(1), scan_wall(2)
    a = np.radians(spin_deg)
    c, s = np.cos(a), np.sin(a)
    center = np.array([0.0, 0.0, distance])
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    T0 = np.eye(4)
    T0[:3, :3] = R
    T0[:3, 3] = center - R @ center + np.array([slide[0], slide[1], 0.0])
    meta = {"dataset": "gegs synthetic flat wall", "seed": seed, "gt_kind": "exact (synthetic)", "has_rgb": True}
    return Pair(src, tgt, np.eye(4), meta, name=f"flat_wall_s{seed}"), T0
