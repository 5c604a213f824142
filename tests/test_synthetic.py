"""Synthetic colored indoor scans (gegs.data.synthetic): overlap control, determinism, exact ground
truth, exposure change, textured flat areas and config errors. No mocks: every case ray-casts real
scenes."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gegs.data.synthetic import (
    EVAL_SEED_START,
    Intrinsics,
    SynthConfig,
    demo_pair,
    is_eval_seed,
    look_at_cam_to_world,
    make_pair,
    make_scene,
    scan,
    training_seeds,
)
from gegs.errors import ConfigError
from gegs.geometry.neighbors import OVERLAP_RADIUS, overlap_ratio
from gegs.geometry.se3 import invert, is_rigid, make_T, so3_exp


@functools.cache
def _pair(seed: int, overlap: float, **kw):
    return make_pair(seed=seed, overlap=overlap, **kw)


def _nn(a: np.ndarray, b: np.ndarray, bound: float = 0.2) -> np.ndarray:
    d, _ = cKDTree(np.asarray(b, np.float64)).query(np.asarray(a, np.float64), k=1, distance_upper_bound=bound)
    return d


@pytest.mark.parametrize("overlap", [0.15, 0.3, 0.6])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_measured_overlap_matches_request(seed: int, overlap: float) -> None:
    p = _pair(seed, overlap)
    ov_src, ov_tgt = overlap_ratio(p.src.xyz, p.tgt.xyz, p.T_gt)  # independent measurement
    assert abs(min(ov_src, ov_tgt) - overlap) <= 0.05, (ov_src, ov_tgt)
    assert abs(min(ov_src, ov_tgt) - overlap) <= 0.02, (ov_src, ov_tgt)  # the aim
    assert (ov_src, ov_tgt) == pytest.approx((p.meta["overlap_src"], p.meta["overlap_tgt"]), abs=1e-9)
    assert p.meta["overlap_requested"] == overlap
    assert p.meta["overlap_bin"] == ("3DMatch" if min(ov_src, ov_tgt) >= 0.3 else "3DLoMatch")
    assert p.name == f"synth_ov{int(round(overlap * 100))}_s{seed}"
    assert 10_000 < len(p.src) < 120_000 and 5_000 < len(p.tgt) < 120_000


def test_same_seed_same_bytes_different_seed_differs() -> None:
    a = make_pair(seed=5, overlap=0.4)
    b = make_pair(seed=5, overlap=0.4)
    for x, y in [(a.src.xyz, b.src.xyz), (a.src.rgb, b.src.rgb), (a.tgt.xyz, b.tgt.xyz), (a.tgt.rgb, b.tgt.rgb)]:
        assert x.tobytes() == y.tobytes()
    assert a.T_gt.tobytes() == b.T_gt.tobytes()
    assert a.meta["exposure_gain"] == b.meta["exposure_gain"]
    c = make_pair(seed=6, overlap=0.4)
    assert c.src.xyz.shape != a.src.xyz.shape or c.src.xyz.tobytes() != a.src.xyz.tobytes()
    assert not np.allclose(c.T_gt, a.T_gt)


def test_scan_is_deterministic_and_in_camera_frame() -> None:
    """A noise-free scan looking straight down at the empty floor from 1.5 m: every point has depth
    1.5 in the camera frame; repeated casts are bit-identical."""
    cfg = SynthConfig(n_furniture=(0, 0), depth_noise=0.0, depth_noise_quad=0.0, color_noise=0.0)
    scene = make_scene(3, cfg)
    Lx, Ly, _ = scene.size
    eye = np.array([Lx / 2, Ly / 2, 1.5])
    pose = look_at_cam_to_world(eye, eye + np.array([1e-3, 0.0, -1.0]))
    intr = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)  # narrow enough to see only the floor
    a = scan(scene, pose, intr, np.random.default_rng(0), cfg)
    b = scan(scene, pose, intr, np.random.default_rng(0), cfg)
    assert a.xyz.tobytes() == b.xyz.tobytes() and a.rgb.tobytes() == b.rgb.tobytes()
    assert len(a) > 1000
    assert np.allclose(a.xyz[:, 2], 1.5, atol=2e-3)
    world = a.xyz.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    assert np.allclose(world[:, 2], 0.0, atol=2e-3)  # on the floor plane
    # geometry-only scans give the same points
    g = scan(scene, pose, intr, np.random.default_rng(0), cfg, with_color=False)
    assert g.rgb is None and g.xyz.tobytes() == a.xyz.tobytes()


def test_make_scene_is_deterministic() -> None:
    s1, s2, s3 = make_scene(11), make_scene(11), make_scene(12)
    assert s1.size == s2.size and len(s1.objects) == len(s2.objects)
    for o1, o2 in zip(s1.objects, s2.objects, strict=True):
        assert o1.name == o2.name and o1.texture.kind == o2.texture.kind
        v1 = np.concatenate([np.asarray(m.vertices) for m in o1.meshes])
        v2 = np.concatenate([np.asarray(m.vertices) for m in o2.meshes])
        assert v1.tobytes() == v2.tobytes()
    assert s1.size != s3.size


def test_T_gt_is_rigid_and_aligns_the_clouds() -> None:
    p = _pair(0, 0.3)
    T = p.T_gt
    assert is_rigid(T)
    P_src = np.asarray(p.meta["cam_to_world_src"])
    P_tgt = np.asarray(p.meta["cam_to_world_tgt"])
    assert np.allclose(T, invert(P_tgt) @ P_src)
    voxel = p.meta["voxel_size"]
    d = _nn(p.src.transformed(T).xyz, p.tgt.xyz)
    close = d < OVERLAP_RADIUS
    assert close.mean() > 0.2
    assert np.median(d[close]) < voxel  # overlapping points coincide to about a voxel
    # a wrong pose (2 deg, 5 cm off) visibly breaks the alignment: the test can fail
    wrong = make_T(so3_exp(np.deg2rad([0.0, 2.0, 0.0])), [0.05, 0.0, 0.0]) @ T
    d_wrong = _nn(p.src.transformed(wrong).xyz, p.tgt.xyz)
    assert np.mean(d_wrong < OVERLAP_RADIUS) < 0.6 * close.mean()
    assert np.median(d_wrong[d_wrong < OVERLAP_RADIUS]) > np.median(d[close]) * 1.3


def test_colors_and_dtypes() -> None:
    p = _pair(1, 0.3)
    for c in (p.src, p.tgt):
        assert c.xyz.dtype == np.float32 and c.rgb.dtype == np.float32
        assert c.xyz.shape == c.rgb.shape and c.xyz.shape[1] == 3
        assert np.all(np.isfinite(c.xyz))
        assert c.rgb.min() >= 0.0 and c.rgb.max() <= 1.0
        assert c.rgb.std(axis=0).min() > 0.05  # the scans are colorful, not grey
        assert np.all(c.xyz[:, 2] > 0.05) and np.all(c.xyz[:, 2] < SynthConfig().max_depth + 0.05)
    m = p.meta
    assert m["dataset"] == "gegs synthetic" and m["gt_kind"] == "exact (synthetic)" and m["has_rgb"] is True
    assert m["seed"] == 1 and m["voxel_size"] == SynthConfig().voxel
    assert set(m["intrinsics"]) == {"width", "height", "fx", "fy", "cx", "cy"}


def test_exposure_change_applies_to_target_only() -> None:
    with_exp = _pair(2, 0.3)
    no_exp = _pair(2, 0.3, exposure_change=0.0)
    gain = np.asarray(with_exp.meta["exposure_gain"])
    offset = np.asarray(with_exp.meta["exposure_offset"])
    assert np.all((gain >= 0.8) & (gain <= 1.25))
    assert np.abs(gain - 1).max() > 0.01
    assert no_exp.meta["exposure_gain"] == [1.0, 1.0, 1.0]
    # exposure draws from its own stream: geometry and the source are unchanged
    assert with_exp.src.rgb.tobytes() == no_exp.src.rgb.tobytes()
    assert with_exp.tgt.xyz.tobytes() == no_exp.tgt.xyz.tobytes()
    expected = np.clip(no_exp.tgt.rgb * gain.astype(np.float32) + offset.astype(np.float32), 0, 1)
    assert np.allclose(with_exp.tgt.rgb, expected, atol=1e-6)
    assert not np.allclose(with_exp.tgt.rgb, no_exp.tgt.rgb, atol=1e-3)


def _cell_mean_std(xyz: np.ndarray, rgb: np.ndarray, cell: float = 0.2) -> float:
    """Spread of the mean color over 20 cm cells (>= 10 points each): spatial color variation,
    with per-point noise averaged away."""
    key = np.floor(xyz / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = np.bincount(inv)
    means = np.stack([np.bincount(inv, rgb[:, c]) / n for c in range(3)], axis=1)[n >= 10]
    assert len(means) >= 20
    return float(means.std(axis=0).max())


def _largest_plane(cloud) -> np.ndarray:
    import open3d as o3d

    o3d.utility.random.seed(0)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz.astype(np.float64)))
    _, inliers = pcd.segment_plane(distance_threshold=0.02, ransac_n=3, num_iterations=300)
    return np.asarray(inliers)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_large_flat_region_with_varying_color(seed: int) -> None:
    p = _pair(seed, 0.3)
    inliers = _largest_plane(p.src)
    assert len(inliers) > 0.25 * len(p.src)  # a big geometrically featureless area
    colors = p.src.rgb[inliers]
    assert colors.std(axis=0).max() > 0.05
    assert _cell_mean_std(p.src.xyz[inliers], colors) > 0.05  # color tells places on it apart


def test_flat_region_texture_is_not_noise_or_lighting() -> None:
    p = _pair(1, 0.3, color_noise=0.0, lighting=0.0)
    inliers = _largest_plane(p.src)
    assert len(inliers) > 0.25 * len(p.src)
    assert _cell_mean_std(p.src.xyz[inliers], p.src.rgb[inliers]) > 0.05


def test_out_of_range_requests_raise_config_error() -> None:
    for bad in (0.05, 0.95, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="overlap"):
            make_pair(overlap=bad)
    with pytest.raises(ConfigError, match="voxel"):
        make_pair(voxel=0.0)
    with pytest.raises(ConfigError, match="unknown"):
        make_pair(overlapp=0.3)
    with pytest.raises(ConfigError, match="max_depth"):
        make_pair(min_depth=2.0, max_depth=1.0)
    with pytest.raises(ConfigError, match="exposure_change"):
        make_pair(exposure_change=2.0)
    assert SynthConfig(exposure_change=True).exposure_strength == 1.0
    assert SynthConfig(exposure_change=False).exposure_strength == 0.0


def test_unreachable_overlap_raises_config_error() -> None:
    # with very noisy depth even an identical second view cannot reach 90% overlap
    with pytest.raises(ConfigError, match="cannot be reached"):
        make_pair(overlap=0.9, seed=0, depth_noise=0.04, max_paths=2, width=80, height=60)


def test_eval_seeds_are_reserved() -> None:
    assert EVAL_SEED_START == 9000
    assert not is_eval_seed(0) and not is_eval_seed(8999)
    assert is_eval_seed(9000) and is_eval_seed(123456)
    assert training_seeds(3, start=10) == [10, 11, 12]
    assert not any(is_eval_seed(s) for s in training_seeds(100, start=8900))
    with pytest.raises(ConfigError):
        training_seeds(10, start=8995)
    assert make_pair(seed=9001, overlap=0.5, width=80, height=60).meta["eval_seed"] is True


def test_demo_pair() -> None:
    p = demo_pair()
    assert len(p.src) >= 30_000 and len(p.tgt) >= 30_000
    assert abs(min(p.meta["overlap_src"], p.meta["overlap_tgt"]) - 0.5) <= 0.02
    assert not is_eval_seed(p.meta["seed"])
    assert p.has_gt and p.src.has_color and p.tgt.has_color
