"""One-time set-up a registration needs, done before any stage is timed (issue #14).

A first registration in a process used to pay for imports inside its stage timings: Open3D inside
"matching" (features), the Numba rasterizer (load of its on-disk compiled kernels) inside "fine".
:func:`warm_up` does both up front, so a result's stage timings measure the algorithm and the one-time
cost is reported apart as ``timings["startup"]`` (on a pipeline's first run).
"""

from __future__ import annotations

import time


def warm_up(fine: bool, device: str = "cpu", render: bool = True) -> float:
    """Import Open3D's geometry/registration modules and, when the fine stage runs, torch and the fine
    stage; with ``render``, also run the renderer once on a tiny scene so Numba loads (or compiles,
    first time ever) its kernels. Seconds.

    ``render=False`` is for a process that registers once (``gegs register PAIR``): most fine stages
    never render (``photometric='auto'`` renders on degenerate geometry only), and Numba's import plus
    the cached kernels' load is ~0.6 s of its start-up (issue #22, ``benchmarks/startup.py``); a run
    that does render then loads them on its first render."""
    t0 = time.perf_counter()
    import open3d as o3d  # noqa: F401  (gegs/_open3d.py keeps its plotly stack out)
    import open3d.pipelines.registration  # noqa: F401

    if fine:
        import torch

        import gegs.registration.fine  # noqa: F401

        if not render:
            return time.perf_counter() - t0
        from gegs.render.rasterize import rasterize

        dev = torch.device(device)
        means = torch.tensor([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0]], device=dev)
        cov = torch.eye(3, device=dev).expand(2, 3, 3) * 1e-3
        cols = torch.full((2, 3), 0.5, device=dev)
        K = torch.tensor([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]], device=dev)
        viewmat = torch.eye(4, device=dev)
        means.requires_grad_(True)
        out = rasterize(means, cov, cols, torch.ones(2, device=dev), viewmat, K, 16, 16)
        (out.rgb.sum() + out.depth.sum()).backward()
    return time.perf_counter() - t0

