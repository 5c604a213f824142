"""Speed of ``gegs.render.rasterize``: forward + backward to a 6-dof pose, ms per view.

The scene is shaped like a real scan seen by the fine stage's virtual camera: a few planar patches
(1.5-3.5 m away, tilted up to ~50 degrees) densely covered by flat surfels whose tangential sigma
projects to 1-2 px at the benchmarked resolution, opacities 0.6-0.95, smooth colors. The pose is a
twist ``xi`` through ``torch.linalg.matrix_exp``; the loss is an L2 photometric loss (plus depth)
against a fixed target image, so the timing covers what one optimizer step of the fine stage renders.

Usage: ``python benchmarks/render_speed.py [--backends numba torch] [--sizes 64 128]
[--counts 2000 8000 20000] [--views 1] [--repeats 7] [--tile 8] [--threads N]``. Prints a table; min of the repeats
after one warm-up call (Numba's compile, cached on disk after the first run, is excluded).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from gegs.render import rasterize


def scan_scene(n: int, size: int, seed: int = 0, dtype=torch.float32):
    """n surfels on 4 planar patches in front of a camera with focal 0.9 * size."""
    rng = np.random.default_rng(seed)
    f = 0.9 * size
    centers = np.array([[-0.5, -0.4, 2.0], [0.6, -0.3, 2.6], [-0.3, 0.5, 3.2], [0.5, 0.5, 1.8]])
    halves = np.array([0.9, 1.0, 1.4, 0.6])
    which = rng.integers(0, 4, size=n)
    normals = np.zeros((4, 3))
    tangents = np.zeros((4, 2, 3))
    for k in range(4):
        nrm = np.array([0.0, 0.0, -1.0]) + rng.normal(scale=0.6, size=3) * [1, 1, 0]
        nrm /= np.linalg.norm(nrm)
        t1 = np.cross(nrm, [0.0, 1.0, 0.0])
        t1 /= np.linalg.norm(t1)
        normals[k], tangents[k] = nrm, (t1, np.cross(nrm, t1))
    uv = rng.uniform(-1, 1, size=(n, 2)) * halves[which, None]
    means = centers[which] + uv[:, :1] * tangents[which, 0] + uv[:, 1:] * tangents[which, 1]
    sigma_px = rng.uniform(1.0, 2.0, size=n)
    sig_t = sigma_px * means[:, 2] / f
    sig_n = 0.1 * sig_t
    t1, t2, nn = tangents[which, 0], tangents[which, 1], normals[which]
    covs = (
        sig_t[:, None, None] ** 2 * (t1[:, :, None] * t1[:, None, :] + t2[:, :, None] * t2[:, None, :])
        + sig_n[:, None, None] ** 2 * nn[:, :, None] * nn[:, None, :]
    )
    colors = 0.5 + 0.4 * np.sin(3.0 * means[:, [0, 1, 2]] + np.array([0.0, 1.0, 2.0]) + which[:, None])
    colors = np.clip(colors + rng.normal(scale=0.03, size=(n, 3)), 0, 1)
    opac = rng.uniform(0.6, 0.95, size=n)
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])

    def T(x):
        return torch.as_tensor(np.asarray(x), dtype=dtype)

    return T(means), T(covs), T(colors), T(opac), T(K)


def hat(xi: torch.Tensor) -> torch.Tensor:
    w, v = xi[:3], xi[3:]
    z = torch.zeros((), dtype=xi.dtype)
    m = torch.stack(
        [
            torch.stack([z, -w[2], w[1], v[0]]),
            torch.stack([w[2], z, -w[0], v[1]]),
            torch.stack([-w[1], w[0], z, v[2]]),
            torch.stack([z, z, z, z]),
        ]
    )
    return m


def bench(backend: str, n: int, size: int, views: int, repeats: int, tile: int) -> float:
    means, covs, colors, opac, K = scan_scene(n, size)
    viewmats = torch.eye(4).repeat(views, 1, 1)
    for v in range(views):
        viewmats[v, 0, 3] = 0.05 * v
    Ks = K[None].expand(views, 3, 3)
    with torch.no_grad():
        target = rasterize(means, covs, colors, opac, viewmats, Ks, size, size, backend=backend, tile=tile)
    xi = torch.tensor([0.01, -0.02, 0.005, 0.01, 0.0, -0.02], requires_grad=True)

    def step():
        T = torch.linalg.matrix_exp(hat(xi))
        R, t = T[:3, :3], T[:3, 3]
        out = rasterize(means @ R.T + t, R @ covs @ R.T, colors, opac, viewmats, Ks, size, size,
                        backend=backend, tile=tile)
        loss = ((out.rgb - target.rgb) ** 2).sum()
        loss = loss + 0.1 * ((out.depth - target.depth) * out.alpha).pow(2).sum()
        xi.grad = None
        loss.backward()
        return out

    out = step()  # warm-up (and compile)
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    stats = out.stats
    print(
        f"{backend:>6} {n:>6} {size:>4}x{size:<4} {1e3 * best / views:8.2f} ms/view  "
        f"(cpu {1e3 * best_cpu / views:7.2f})   visible {stats['n_visible']:>6}  "
        f"tile pairs {stats.get('n_tile_pairs', 0):>7}",
        flush=True,
    )
    return best / views


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backends", nargs="+", default=["numba", "torch"])
    ap.add_argument("--sizes", nargs="+", type=int, default=[64, 128])
    ap.add_argument("--counts", nargs="+", type=int, default=[2000, 8000, 20000])
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--tile", type=int, default=8)
    ap.add_argument("--threads", type=int, default=0, help="torch and numba threads (default: as is)")
    args = ap.parse_args()
    if args.threads > 0:
        import numba

        torch.set_num_threads(args.threads)
        numba.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; forward+backward to a 6-dof pose; "
        "wall ms per view (min of the repeats) and the process CPU time"
    )
    print(f"{'backend':>6} {'N':>6} {'image':>9} {'time':>11}")
    for backend in args.backends:
        for n in args.counts:
            for size in args.sizes:
                bench(backend, n, size, args.views, args.repeats, args.tile)


if __name__ == "__main__":
    main()
