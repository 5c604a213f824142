"""gegs.render: the numba and torch rasterizers against the dense oracle (forward and gradients),
finite differences, a pose gradient through matrix_exp, edge cases and the tile-based memory bound."""

from __future__ import annotations

import resource

import pytest
import torch

from gegs.render import RenderOutput, rasterize

F64 = torch.float64
F32 = torch.float32


def _rot(axis, angle, dtype=F64):
    w = torch.tensor(axis, dtype=dtype)
    w = w / w.norm() * angle
    K = torch.zeros(3, 3, dtype=dtype)
    K[0, 1], K[0, 2], K[1, 2] = -w[2], w[1], -w[0]
    K = K - K.T
    return torch.linalg.matrix_exp(K)


def scene(n=300, views=2, width=64, height=48, dtype=F64, seed=0):
    """Random Gaussians in front of two cameras (identity and a rotated, shifted one)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=F64) * torch.tensor([0.7, 0.5, 0.4], dtype=F64)
    means[:, 2] += 3.0
    A = torch.randn(n, 3, 3, generator=g, dtype=F64) * 0.05
    covs = A @ A.transpose(1, 2) + 1e-4 * torch.eye(3, dtype=F64)
    colors = torch.rand(n, 3, generator=g, dtype=F64)
    opac = 0.15 + 0.75 * torch.rand(n, generator=g, dtype=F64)
    vm = torch.eye(4, dtype=F64).repeat(views, 1, 1)
    if views > 1:
        vm[1, :3, :3] = _rot([0.2, 1.0, 0.1], 0.15)
        vm[1, :3, 3] = torch.tensor([0.3, -0.1, 0.2], dtype=F64)
    f = 0.9 * width
    K = torch.tensor([[f, 0, width / 2 - 0.3], [0, f, height / 2 + 0.2], [0, 0, 1]], dtype=F64)
    Ks = K.repeat(views, 1, 1)
    return [t.to(dtype) for t in (means, covs, colors, opac, vm, Ks)] + [width, height]


def _close(a, b, tol):
    err = (a - b).abs().max().item() if a.numel() else 0.0
    assert err <= tol, f"max abs error {err:.3g} > {tol:.3g}"


def _grads(backend, args, dtype=F64, tile=8, with_bg=True):
    means, covs, colors, opac, vm, Ks, W, H = args
    leaves = [t.detach().to(dtype).clone().requires_grad_(True) for t in (means, covs, colors, opac, vm)]
    bg = torch.tensor([0.2, 0.1, 0.3], dtype=dtype, requires_grad=True) if with_bg else None
    out = rasterize(*leaves, Ks.to(dtype), W, H, backend=backend, tile=tile, bg=bg)
    g = torch.Generator().manual_seed(7)
    w_rgb = torch.rand(out.rgb.shape, generator=g, dtype=F64).to(dtype)
    w_a = torch.rand(out.alpha.shape, generator=g, dtype=F64).to(dtype)
    mask = (out.alpha > 0.2).detach()
    loss = (w_rgb * out.rgb).sum() + (w_a * out.alpha).sum() + 0.1 * (out.depth * mask).sum()
    loss.backward()
    grads = [t.grad for t in leaves] + ([bg.grad] if with_bg else [])
    return out, grads


# ----------------------------------------------------------------------------------------------------
# forward


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("size", [(32, 24), (64, 48)])
def test_forward_matches_dense_float64(backend, size):
    args = scene(width=size[0], height=size[1])
    bg = torch.tensor([0.1, 0.5, 0.2], dtype=F64)
    ref = rasterize(*args, backend="dense", bg=bg)
    out = rasterize(*args, backend=backend, bg=bg)
    assert out.rgb.shape == (2, size[1], size[0], 3)
    assert out.alpha.shape == out.depth.shape == (2, size[1], size[0])
    assert out.rgb.dtype == F64
    assert ref.alpha.max() > 0.9 and (ref.alpha > 0.01).float().mean() > 0.3  # the scene covers the views
    for k in ("rgb", "alpha", "depth"):
        _close(getattr(out, k), getattr(ref, k), 1e-9)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_forward_matches_dense_float32(backend):
    args = scene()
    ref = rasterize(*args, backend="dense")
    out = rasterize(*[a.to(F32) if isinstance(a, torch.Tensor) else a for a in args], backend=backend)
    assert out.rgb.dtype == F32
    _close(out.rgb.double(), ref.rgb, 1e-5)
    _close(out.alpha.double(), ref.alpha, 1e-5)
    # expected depth is ill-conditioned where alpha ~ 0: compare sum_i w_i z_i
    _close((out.depth * out.alpha).double(), ref.depth * ref.alpha, 3e-5)


def test_numba_tile_size_does_not_change_the_image():
    args = scene(seed=3)
    a = rasterize(*args, backend="numba", tile=8)
    b = rasterize(*args, backend="numba", tile=16)
    c = rasterize(*args, backend="torch", tile=16)
    for k in ("rgb", "alpha", "depth"):
        _close(getattr(a, k), getattr(b, k), 1e-12)
        _close(getattr(a, k), getattr(c, k), 1e-9)
    assert b.stats["n_tile_pairs"] < a.stats["n_tile_pairs"]


def test_single_gaussian_depth_and_alpha():
    means = torch.tensor([[0.0, 0.0, 2.0]], dtype=F64)
    covs = (0.02**2 * torch.eye(3, dtype=F64))[None]
    color = torch.tensor([[1.0, 0.5, 0.25]], dtype=F64)
    K = torch.tensor([[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]], dtype=F64)
    out = rasterize(means, covs, color, torch.tensor([0.8], dtype=F64), torch.eye(4, dtype=F64), K, 32, 32)
    assert isinstance(out, RenderOutput) and out.stats["backend"] == "numba"
    # mean at (16, 16): the four central pixel centers are 0.5 px away on both axes; cov2d = 0.5^2 + eps2d
    expected = 0.8 * torch.exp(torch.tensor(-0.5 * (0.25 + 0.25) / (0.25 + 0.3), dtype=F64))
    assert out.alpha.max().item() == pytest.approx(expected.item(), rel=1e-9)
    drawn = out.alpha > 0
    assert torch.allclose(out.depth[drawn], torch.full_like(out.depth[drawn], 2.0))
    assert torch.allclose(out.rgb[drawn] / out.alpha[drawn][:, None], color)
    assert (out.depth[~drawn] == 0).all()


# ----------------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_gradients_match_dense(backend):
    args = scene(seed=1)
    ref_out, ref = _grads("dense", args)
    out, got = _grads(backend, args)
    _close(out.rgb, ref_out.rgb, 1e-9)
    for name, g, r in zip(["means", "covs", "colors", "opacities", "viewmats", "bg"], got, ref):
        assert torch.isfinite(g).all(), name
        scale = r.abs().max().item()
        assert scale > 0, name
        _close(g / scale, r / scale, 1e-8)


def test_masked_loss_gradients_match_dense():
    """The numba backward skips pixels without incoming gradient: a loss on part of the image."""
    means, covs, colors, opac, vm, Ks, W, H = scene(seed=9)
    grads = {}
    for backend in ("dense", "numba"):
        leaves = [t.clone().requires_grad_(True) for t in (means, covs, colors, opac)]
        out = rasterize(*leaves, vm, Ks, W, H, backend=backend)
        mask = torch.zeros(out.alpha.shape, dtype=F64)
        mask[0, 10:30, 5:40] = 1.0
        mask[1, :, 50:] = 1.0
        ((out.rgb.sum(-1) + out.alpha) * mask).sum().backward()
        grads[backend] = [t.grad for t in leaves]
    for g, r in zip(grads["numba"], grads["dense"]):
        _close(g / r.abs().max(), r / r.abs().max(), 1e-8)


def test_numba_float32_gradients_close_to_dense():
    args = scene(seed=2)
    _, ref = _grads("dense", args)
    _, got = _grads("numba", args, dtype=F32)
    for name, g, r in zip(["means", "covs", "colors", "opacities", "viewmats", "bg"], got, ref):
        scale = r.abs().max().item()
        err = ((g.double() - r).abs().max() / scale).item()
        assert err < 2e-4, (name, err)


def _tiny_scene():
    """Six Gaussians, well inside a 14 x 12 view, opacities away from the 0.99 clamp."""
    means = torch.tensor(
        [[0.0, 0.0, 2.0], [0.15, 0.05, 2.2], [-0.12, 0.1, 1.9], [0.05, -0.12, 2.4], [-0.1, -0.05, 2.1],
         [0.2, -0.1, 2.6]],
        dtype=F64,
    )
    A = torch.tensor([[0.05, 0.01, 0.0], [0.0, 0.04, 0.01], [0.01, 0.0, 0.03]], dtype=F64)
    covs = torch.stack([A @ A.T * s for s in (1.0, 0.7, 1.3, 0.9, 1.1, 1.6)])
    colors = torch.rand(6, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    opac = torch.tensor([0.7, 0.5, 0.8, 0.6, 0.4, 0.75], dtype=F64)
    vm = torch.eye(4, dtype=F64)[None]
    Ks = torch.tensor([[[30.0, 0, 7.1], [0, 30.0, 5.9], [0, 0, 1]]], dtype=F64)
    return means, covs, colors, opac, vm, Ks


@pytest.mark.parametrize("backend", ["dense", "numba"])
def test_gradcheck_finite_differences(backend):
    """Central differences on a tiny float64 scene (the 1/255 and 3-sigma cutoffs are discontinuities:
    the scene keeps every pixel away from them for these step sizes, opacities are away from 0.99)."""
    means, covs, colors, opac, vm, Ks = _tiny_scene()

    def f(m, c, col, o, v):
        out = rasterize(m, c, col, o, v, Ks, 14, 12, backend=backend)
        return out.rgb, out.alpha, out.depth * out.alpha

    inputs = [t.clone().requires_grad_(True) for t in (means, covs, colors, opac, vm)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def _hat(xi):
    z = torch.zeros((), dtype=xi.dtype)
    w, v = xi[:3], xi[3:]
    return torch.stack(
        [
            torch.stack([z, -w[2], w[1], v[0]]),
            torch.stack([w[2], z, -w[0], v[1]]),
            torch.stack([-w[1], w[0], z, v[2]]),
            torch.stack([z, z, z, z]),
        ]
    )


@pytest.mark.parametrize("dtype", [F64, F32])
def test_pose_gradient_numba_matches_dense(dtype):
    """d loss / d twist for a photometric L2 loss of T(xi) * Gaussians against a fixed target."""
    means, covs, colors, opac, vm, Ks, W, H = scene(n=250, views=1, seed=5)
    with torch.no_grad():
        target = rasterize(means, covs, colors, opac, vm, Ks, W, H, backend="dense").rgb

    def grad(backend, dt):
        xi = torch.tensor([0.02, -0.03, 0.01, 0.02, -0.01, 0.03], dtype=dt, requires_grad=True)
        T = torch.linalg.matrix_exp(_hat(xi))
        R, t = T[:3, :3], T[:3, 3]
        m, c = means.to(dt) @ R.T + t, R @ covs.to(dt) @ R.T
        out = rasterize(m, c, colors.to(dt), opac.to(dt), vm.to(dt), Ks.to(dt), W, H, backend=backend)
        loss = ((out.rgb - target.to(dt)) ** 2).sum()
        loss.backward()
        return xi.grad.double()

    ref = grad("dense", F64)
    got = grad("numba", dtype)
    assert ref.abs().max() > 1e-3
    tol = 1e-8 if dtype == F64 else 2e-4
    assert ((got - ref).abs().max() / ref.abs().max()).item() < tol, (got, ref)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_forward_mode_render_equals_the_image_and_the_backward_pass(dtype):
    """``rasterize_jvp`` (the fine stage's exact photometric Jacobian): the same image as the numba
    render, and its six twist tangents contracted with random weights equal the gradient the rasterizer's
    backward gives for that linear functional of rgb, alpha and depth (two views, one off-axis)."""
    import numpy as np

    from gegs.render.jvp import rasterize_jvp, twist_tangents

    means, covs, colors, opac, vm, Ks, W, H = scene(n=300, views=2, seed=3)
    npy = lambda t: t.numpy().astype(np.float64 if dtype == F64 else np.float32)  # noqa: E731
    m, c = npy(means), npy(covs)
    dm, dS = twist_tangents(m, c)
    j = rasterize_jvp(m, c, npy(colors), npy(opac), npy(vm), npy(Ks), W, H, dm, dS)
    ref = rasterize(*(t.to(dtype) for t in (means, covs, colors, opac, vm, Ks)), W, H, backend="numba")
    assert np.abs(j.rgb - ref.rgb.numpy()).max() < 1e-6 and np.abs(j.alpha - ref.alpha.numpy()).max() < 1e-6
    g = np.random.default_rng(1)
    wr, wa, wd = g.normal(size=j.rgb.shape), g.normal(size=j.alpha.shape), g.normal(size=j.depth.shape)
    xi = torch.zeros(6, dtype=F64, requires_grad=True)
    T = torch.linalg.matrix_exp(_hat(xi))
    out = rasterize(means @ T[:3, :3].T + T[:3, 3], T[:3, :3] @ covs @ T[:3, :3].T, colors, opac, vm, Ks, W, H,
                    backend="numba")
    ((out.rgb * torch.from_numpy(wr)).sum() + (out.alpha * torch.from_numpy(wa)).sum()
     + (out.depth * torch.from_numpy(wd)).sum()).backward()
    got = (np.einsum("vhwc,vhwcd->d", wr, j.d_rgb) + np.einsum("vhw,vhwd->d", wa, j.d_alpha)
           + np.einsum("vhw,vhwd->d", wd, j.d_depth))
    want = xi.grad.numpy()
    assert np.abs(want).max() > 1.0
    assert np.abs(got - want).max() / np.abs(want).max() < (1e-7 if dtype == F64 else 1e-3), (got, want)


# ----------------------------------------------------------------------------------------------------
# edge cases


@pytest.mark.parametrize("backend", ["numba", "torch", "dense"])
@pytest.mark.parametrize("case", ["behind", "outside", "empty", "degenerate"])
def test_culled_scenes_are_zero_and_finite(backend, case):
    means, covs, colors, opac, vm, Ks, W, H = scene(n=50, width=32, height=24)
    if case == "behind":
        means = means * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    elif case == "outside":
        means = means + torch.tensor([50.0, 0.0, 0.0], dtype=F64)
    elif case == "empty":
        means, covs, colors, opac = means[:0], covs[:0], colors[:0], opac[:0]
    else:  # negative-definite covariances (beyond eps2d) and NaN means: all culled
        covs = -covs - torch.eye(3, dtype=F64)
        means = means.clone()
        means[:5] = float("nan")
    leaves = [t.clone().requires_grad_(True) for t in (means, covs, colors, opac)]
    bg = torch.tensor([0.25, 0.5, 0.75], dtype=F64)
    out = rasterize(*leaves, vm, Ks, W, H, backend=backend, bg=bg)
    assert out.rgb.shape == (2, H, W, 3)
    assert (out.alpha == 0).all() and (out.depth == 0).all()
    assert torch.allclose(out.rgb, bg.expand_as(out.rgb))
    (out.rgb.sum() + out.alpha.sum() + out.depth.sum()).backward()
    for t in leaves:
        assert t.grad is not None and t.grad.shape == t.shape
        assert torch.isfinite(t.grad).all() and (t.grad == 0).all()


@pytest.mark.parametrize("backend", ["numba", "torch", "dense"])
def test_partly_culled_scene_has_finite_gradients(backend):
    """Gaussians straddling the near plane, far off-axis (x/z clamp), behind the camera, tiny and
    flat, mixed with ordinary ones."""
    means, covs, colors, opac, vm, Ks, W, H = scene(n=60, views=1, width=32, height=24, seed=6)
    means = means.clone()
    means[0] = torch.tensor([0.0, 0.0, 0.04], dtype=F64)  # just behind near=0.05
    means[1] = torch.tensor([0.0, 0.0, 0.06], dtype=F64)  # just in front: a huge footprint
    means[2] = torch.tensor([4.0, 0.0, 1.0], dtype=F64)  # far outside the field of view
    means[3] = torch.tensor([0.0, 0.1, -2.0], dtype=F64)
    covs = covs.clone()
    covs[4] = torch.diag(torch.tensor([1e-4, 1e-4, 0.0], dtype=F64))  # flat surfel
    covs[5] = 0.0  # a point: eps2d keeps it renderable
    leaves = [t.clone().requires_grad_(True) for t in (means, covs, colors, opac)]
    out = rasterize(*leaves, vm, Ks, W, H, backend=backend)
    assert torch.isfinite(out.rgb).all() and torch.isfinite(out.depth).all()
    (out.rgb.sum() + out.depth.sum()).backward()
    for t in leaves:
        assert torch.isfinite(t.grad).all()
    assert (leaves[0].grad[0] == 0).all() and (leaves[0].grad[3] == 0).all()


def test_numba_is_tile_based_and_bounded_in_memory():
    """20k Gaussians at 128 x 128: the dense formulation would need 20k x 16k pairs (2.6 GB in
    float64); the tile lists hold a few pairs per Gaussian and the peak memory stays small."""
    n, size = 20000, 128
    g = torch.Generator().manual_seed(8)
    means = torch.rand(n, 3, generator=g) * torch.tensor([2.0, 2.0, 1.0]) - torch.tensor([1.0, 1.0, -2.0])
    covs = (0.01**2 * torch.eye(3)).expand(n, 3, 3).contiguous()
    colors = torch.rand(n, 3, generator=g)
    opac = torch.full((n,), 0.8)
    Ks = torch.tensor([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])
    leaves = [t.clone().requires_grad_(True) for t in (means, covs, colors, opac)]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = rasterize(*leaves, torch.eye(4), Ks, size, size)
    out.rgb.sum().backward()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    stats = out.stats
    assert stats["n_visible"] > 0.9 * n
    assert stats["n_tile_pairs"] < 10 * n  # vs N x (H W / 64) = 5.1M tile-Gaussian pairs for all-pairs
    assert (rss1 - rss0) * 1024 < 400e6  # ru_maxrss is in KiB on Linux
    assert out.alpha.mean() > 0.5 and torch.isfinite(leaves[0].grad).all()


# ----------------------------------------------------------------------------------------------------
# API


def test_api_shapes_single_camera_and_errors():
    means, covs, colors, opac, vm, Ks, W, H = scene(n=40, views=1, width=20, height=16)
    out = rasterize(means, covs, colors[:, :2], opac, vm[0], Ks[0], W, H, backend="auto")
    assert out.rgb.shape == (1, 16, 20, 2) and out.stats["backend"] == "numba"
    with pytest.raises(ValueError, match="backend"):
        rasterize(means, covs, colors, opac, vm, Ks, W, H, backend="opengl")
    with pytest.raises(ValueError):
        rasterize(means, covs, colors, opac, vm.repeat(2, 1, 1), Ks.repeat(3, 1, 1), W, H)


def test_gsplat_backend_needs_gsplat_or_cuda():
    means, covs, colors, opac, vm, Ks, W, H = scene(n=10, views=1, width=16, height=16)
    try:
        import gsplat  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match=r"gegs\[cuda\]"):
            rasterize(means, covs, colors, opac, vm, Ks, W, H, backend="gsplat")
    else:  # pragma: no cover - gsplat installed
        with pytest.raises(ValueError, match="CUDA"):
            rasterize(means, covs, colors, opac, vm, Ks, W, H, backend="gsplat")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat renders on CUDA only")
def test_gsplat_backend_close_to_numba():  # pragma: no cover - needs a GPU
    pytest.importorskip("gsplat")
    args = scene(dtype=F32)
    ref = rasterize(*args, backend="numba", tile=16)
    cuda = [a.cuda() if isinstance(a, torch.Tensor) else a for a in args]
    leaves = [t.clone().requires_grad_(True) for t in cuda[:4]]
    out = rasterize(*leaves, *cuda[4:], tile=16)  # auto -> gsplat on CUDA
    assert out.stats["backend"] == "gsplat" and out.rgb.device.type == "cuda"
    # gsplat clamps alpha at 0.999 and cuts footprints at tile borders rather than at 3 sigma
    assert (out.rgb.cpu() - ref.rgb).abs().mean() < 5e-3
    assert (out.alpha.cpu() - ref.alpha).abs().mean() < 5e-3
    drawn = ref.alpha > 0.5
    assert (out.depth.cpu()[drawn] - ref.depth[drawn]).abs().mean() < 1e-2
    out.rgb.sum().backward()
    assert all(torch.isfinite(t.grad).all() for t in leaves)
