"""KPConv-FPN backbone: pyramid indices, the convolution itself, invariances, gradients, devices, timing."""

from __future__ import annotations

import inspect
import resource
import time

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gegs.geometry.subsample import grid_subsample
from gegs.model import kpconv
from gegs.model.kpconv import (
    KPConv,
    KPConvFPN,
    Pyramid,
    build_pyramid,
    kernel_points,
    max_pool,
    nearest_upsample,
)

VOXEL = 0.05


def room_corner(n: int, size: float, seed: int = 0) -> np.ndarray:
    """(n, 3) random points on a floor and two walls (size x size each), slightly noisy, kept off the
    z = 0 / y = 0 / x = 0 voxel boundaries so a plane is one voxel thick."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, size, (n, 2))
    k = n // 3
    floor = np.c_[uv[:k], np.zeros(k)]
    wall_a = np.c_[uv[k : 2 * k, 0], np.zeros(k), uv[k : 2 * k, 1]]
    wall_b = np.c_[np.zeros(n - 2 * k), uv[2 * k :, 0], uv[2 * k :, 1]]
    return np.concatenate([floor, wall_a, wall_b]) + 0.01 + rng.normal(0, 0.002, (n, 3))


def small_cloud(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """About 1.2k points at 5 cm and their 30 cm superpoints."""
    xyz = grid_subsample(room_corner(20000, 1.0, seed), None, VOXEL)[0]
    return xyz, grid_subsample(xyz, None, 0.3)[0]


@pytest.fixture(scope="module")
def cloud() -> tuple[np.ndarray, np.ndarray]:
    return small_cloud()


@pytest.fixture(scope="module")
def pyr(cloud) -> Pyramid:
    return build_pyramid(*cloud, voxel=VOXEL)


def row_sets(neighbors: torch.Tensor) -> list[frozenset[int]]:
    n = int(neighbors.max())  # at least one row is padded in these clouds
    return [frozenset(int(i) for i in row if i < n) for row in neighbors]


def test_kernel_points_spread_and_deterministic():
    k = kernel_points(15)
    assert k.shape == (15, 3)
    assert np.allclose(k[0], 0)
    r = np.linalg.norm(k, axis=1)
    assert r.max() <= 1.0 and abs(r[1:].mean() - kpconv.KERNEL_RATIO) < 1e-9
    d = np.linalg.norm(k[:, None] - k[None], axis=-1) + 10 * np.eye(15)
    assert d.min() > 0.5  # 14 points on a 0.66 shell: the Thomson optimum spacing is about 0.59
    kernel_points.cache_clear()
    assert np.array_equal(kernel_points(15), k)
    assert kernel_points(1).shape == (1, 3)
    assert not k.flags.writeable


def test_pyramid_levels_shapes_and_padding(cloud, pyr):
    xyz, sp = cloud
    assert pyr.num_levels == 4
    assert (len(pyr.neighbors), len(pyr.subsampling), len(pyr.upsampling)) == (4, 3, 3)
    assert np.array_equal(pyr.points[0].numpy(), xyz.astype(np.float32))
    assert np.array_equal(pyr.points[-1].numpy(), sp.astype(np.float32))
    for level in (1, 2):
        assert np.array_equal(pyr.points[level].numpy(), grid_subsample(xyz, None, VOXEL * 2**level)[0])
    sizes = [len(p) for p in pyr.points]
    assert sizes[0] > sizes[1] > sizes[2] > 0 and sizes[3] == len(sp)

    for level, (pts, nb) in enumerate(zip(pyr.points, pyr.neighbors)):
        n = len(pts)
        assert pts.dtype == torch.float32 and pts.shape == (n, 3)
        assert nb.dtype == torch.int64 and nb.shape[0] == n and 1 <= nb.shape[1] <= 32
        assert int(nb.min()) >= 0 and int(nb.max()) <= n
        idx = nb.numpy()
        valid = idx < n
        assert (valid[:, 1:] <= valid[:, :-1]).all()  # the sentinel only pads the tail of a row
        assert np.array_equal(idx[:, 0], np.arange(n))  # nearest neighbour of a point is itself
        radius = 2.5 * VOXEL * 2**level
        p = pts.double().numpy()
        dist = np.linalg.norm(p[np.where(valid, idx, 0)] - p[:, None], axis=-1)
        assert (dist[valid] <= radius + 1e-9).all()
        assert (np.diff(dist, axis=1)[valid[:, 1:]] >= 0).all()  # nearest first
        # every point within the radius is kept, up to the 32 nearest
        expected = [min(32, len(r)) for r in cKDTree(p).query_ball_point(p, radius * (1 - 1e-9))]
        assert (valid.sum(1) >= np.array(expected)).all()
        assert idx.shape[1] == valid.sum(1).max()

    for level in range(3):
        sub, up = pyr.subsampling[level], pyr.upsampling[level]
        n_fine, n_coarse = sizes[level], sizes[level + 1]
        assert sub.shape[0] == n_coarse and int(sub.max()) <= n_fine and (sub[:, 0] < n_fine).all()
        assert up.shape == (n_fine, 1) and int(up.max()) < n_coarse
        nearest = cKDTree(pyr.points[level + 1].numpy()).query(pyr.points[level].numpy())[1]
        assert np.array_equal(up[:, 0].numpy(), nearest)


def test_kpconv_matches_formula_and_ignores_padding():
    torch.manual_seed(0)
    radius, sigma = 0.1, 0.08
    conv = KPConv(4, 3, kernel_size=15, radius=radius, sigma=sigma)
    s_points = torch.rand(6, 3) * 0.1
    q_points = torch.rand(2, 3) * 0.1
    feats = torch.randn(6, 4)
    neighbors = torch.tensor([[0, 2, 5, 6], [1, 6, 6, 6]])  # 6 = sentinel
    out = conv(feats, q_points, s_points, neighbors)

    kernel = kernel_points(15) * radius
    w = conv.weight.detach().double().numpy()
    for q, row in enumerate(neighbors.tolist()):
        real = [j for j in row if j < 6]
        acc = np.zeros(3)
        for j in real:
            rel = (s_points[j] - q_points[q]).double().numpy()
            h = np.maximum(0, 1 - np.linalg.norm(rel - kernel, axis=1) / sigma)
            acc += np.einsum("k,c,kco->o", h, feats[j].double().numpy(), w)
        assert np.allclose(out[q].detach().numpy(), acc / len(real), atol=1e-5)

    wider = torch.cat([neighbors, torch.full((2, 3), 6)], 1)
    assert torch.allclose(conv(feats, q_points, s_points, wider), out)
    assert torch.equal(conv.influence(q_points, s_points, wider)[:, 4:], torch.zeros(2, 3, 15))


def test_pooling_and_upsampling_padding():
    feats = -torch.rand(3, 2) - 1  # all negative: a zero pad row would win the max
    pooled = max_pool(feats, torch.tensor([[0, 1, 3], [3, 3, 3]]))
    assert torch.equal(pooled[0], torch.maximum(feats[0], feats[1]))
    assert torch.equal(pooled[1], torch.zeros(2))
    up = nearest_upsample(feats, torch.tensor([[2], [0], [3]]))
    assert torch.equal(up, torch.stack([feats[2], feats[0], torch.zeros(2)]))


def test_neighbour_structure_is_rotation_invariant_and_outputs_finite(cloud, pyr):
    xyz, sp = cloud
    R = Rotation.from_euler("zyx", [40, -25, 70], degrees=True).as_matrix()
    rotated = build_pyramid(xyz @ R.T, sp @ R.T, voxel=VOXEL)
    # level 0 and the superpoint level are the given points, rotated; the grid levels in between are
    # not rotation invariant (a voxel grid has axes), so only these two are compared
    for level in (0, -1):
        assert row_sets(rotated.neighbors[level]) == row_sets(pyr.neighbors[level])
    torch.manual_seed(0)
    net = KPConvFPN(voxel=VOXEL).eval()
    for p in (pyr, rotated):
        with torch.no_grad():
            points, superpoints = net(p, torch.ones(len(p.points[0]), 1))
        assert points.shape == (len(p.points[1]), 64) and superpoints.shape == (len(sp), 128)
        assert torch.isfinite(points).all() and torch.isfinite(superpoints).all()


def test_outputs_are_translation_invariant():
    """KPConv sees only relative positions: a shift by whole coarse cells (dyadic, so exact in float32)
    gives the same grid levels and the same features."""
    voxel = 1 / 16
    xyz = grid_subsample(room_corner(20000, 1.0, seed=1), None, voxel)[0]
    xyz = np.round(xyz * 4096) / 4096
    sp = grid_subsample(xyz, None, 0.375)[0]
    shift = np.array([1.0, -2.0, 0.5])  # multiples of the level-2 cell, voxel * 4 = 0.25
    torch.manual_seed(0)
    net = KPConvFPN(voxel=voxel).eval()
    with torch.no_grad():
        a = net(build_pyramid(xyz, sp, voxel), torch.ones(len(xyz), 1))
        b = net(build_pyramid(xyz + shift, sp + shift, voxel), torch.ones(len(xyz), 1))
    for x, y in zip(a, b):
        assert torch.allclose(x, y, atol=1e-4)


def test_forward_shapes_and_gradient_reaches_every_parameter(pyr):
    torch.manual_seed(0)
    net = KPConvFPN(voxel=VOXEL)
    points, superpoints = net(pyr, torch.ones(len(pyr.points[0]), 1))
    assert points.shape == (len(pyr.points[1]), 64)
    assert superpoints.shape == (len(pyr.points[-1]), 128)
    (points.square().mean() + superpoints.square().mean()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("num_stages", [2, 3, 5])
def test_other_depths(cloud, num_stages):
    xyz, sp = cloud
    p = build_pyramid(xyz, sp, VOXEL, num_stages=num_stages)
    assert p.num_levels == num_stages and len(p.points[-1]) == len(sp)
    net = KPConvFPN(in_dim=3, point_dim=16, superpoint_dim=8, num_stages=num_stages, voxel=VOXEL)
    with torch.no_grad():
        points, superpoints = net(p, torch.rand(len(xyz), 3))
    assert points.shape == (len(p.points[1]), 16) and superpoints.shape == (len(sp), 8)


def test_bad_inputs_are_refused(pyr):
    net = KPConvFPN(voxel=VOXEL)
    with pytest.raises(ValueError, match="feats"):
        net(pyr, torch.ones(len(pyr.points[0]), 3))
    with pytest.raises(ValueError, match="levels"):
        KPConvFPN(num_stages=3)(pyr, torch.ones(len(pyr.points[0]), 1))
    with pytest.raises(ValueError):
        build_pyramid(np.zeros((0, 3)), np.zeros((1, 3)), VOXEL)


def test_devices(pyr):
    source = inspect.getsource(kpconv)
    assert ".cuda(" not in source and '"cuda"' not in source and "'cuda'" not in source
    moved = pyr.to(torch.device("cpu"))
    assert all(t.device.type == "cpu" for f in (moved.points, moved.neighbors, moved.upsampling) for t in f)
    net = KPConvFPN(voxel=VOXEL).to(torch.device("cpu"))
    out = net(moved, torch.ones(len(pyr.points[0]), 1))
    assert all(t.device.type == "cpu" for t in out)
    # the meta device runs shapes only; any tensor made on the default device inside would clash
    meta = KPConvFPN(voxel=VOXEL).to("meta")
    points, superpoints = meta(pyr.to("meta"), torch.ones(len(pyr.points[0]), 1, device="meta"))
    assert points.device.type == "meta" and points.shape == out[0].shape
    if torch.cuda.is_available():
        gpu = net.to("cuda")
        assert gpu(pyr.to("cuda"), torch.ones(len(pyr.points[0]), 1, device="cuda"))[0].is_cuda


def test_timing_15k_points():
    """Not an assertion: forward and forward+backward on a ~15k-point scan at 2.5 cm, 15 cm superpoints."""
    xyz = grid_subsample(room_corner(200000, 1.8), None, 0.025)[0]
    sp = grid_subsample(xyz, None, 0.15)[0]
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        t0 = time.perf_counter()
        p = build_pyramid(xyz, sp, voxel=0.025)
        t_pyr = time.perf_counter() - t0
        torch.manual_seed(0)
        net = KPConvFPN(voxel=0.025)
        feats = torch.ones(len(xyz), 1)
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        points, superpoints = net(p, feats)
        t_fwd = time.perf_counter() - t0
        (points.square().mean() + superpoints.square().mean()).backward()
        t_all = time.perf_counter() - t0
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    finally:
        torch.set_num_threads(threads)
    params = sum(q.numel() for q in net.parameters())
    print(
        f"\nKPConvFPN levels {[len(q) for q in p.points]}, H {[n.shape[1] for n in p.neighbors]}, "
        f"{params} parameters: pyramid {t_pyr:.2f} s, forward {t_fwd:.2f} s, forward+backward "
        f"{t_all:.2f} s (2 threads), peak RSS {rss1 / 1024:.0f} MiB (+{(rss1 - rss0) / 1024:.0f} MiB)"
    )
    assert points.shape == (len(p.points[1]), 64)


def test_isolated_superpoint_keeps_its_nearest_point(cloud):
    """A superpoint with no finer point within the radius (one in a gap between surfaces) still pools
    from its nearest point instead of an all-padding row."""
    xyz, sp = cloud
    far = np.concatenate([sp, [[5.0, 5.0, 5.0]]])
    p = build_pyramid(xyz, far, VOXEL)
    row = p.subsampling[-1][-1]
    assert int(row[0]) < len(p.points[-2]) and (row[1:] == len(p.points[-2])).all()
    assert int(p.neighbors[-1][-1][0]) == len(far) - 1 and (p.neighbors[-1][-1][1:] == len(far)).all()
    with torch.no_grad():
        points, superpoints = KPConvFPN(voxel=VOXEL)(p, torch.ones(len(xyz), 1))
    assert superpoints.shape == (len(far), 128) and torch.isfinite(superpoints).all()
