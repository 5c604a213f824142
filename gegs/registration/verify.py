"""Hypothesis verification by geometric overlap.

At low overlap most putative correspondences are wrong, so "how many correspondences agree" picks
the wrong hypothesis often (measured on the 7-Scenes 3DLoMatch pairs: the correct hypothesis was
among the candidates for 80% of pairs but chosen by correspondence count for only 38%). How much of
the source lands on the target's surface is a far better judge (68%).

The check must be cheap enough for hundreds of hypotheses, so it is an occupancy lookup, not a
KD-tree query: the target's occupied cells, dilated by one cell (so the tolerance is ~1-2 cells), in
a dense boolean grid over the target's bounding box (a sorted-key hash when the box is too large);
a sample of source points is moved by every hypothesis at once and looked up.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from gegs.geometry.neighbors import estimate_normals
from gegs.geometry.se3 import apply

_MAX_DENSE_CELLS = 30_000_000


class OverlapVerifier:
    """``verifier(Ts)``: fraction of (sampled) source points that land in occupied target cells.

    Args:
        src_xyz (N, 3), tgt_xyz (M, 3): clouds in their own frames.
        cell: cell size (m); points within ~cell of the target surface count.
        n_samples: source points sampled (deterministically) for the test.
    """

    def __init__(self, src_xyz: np.ndarray, tgt_xyz: np.ndarray, cell: float = 0.05, n_samples: int = 1000,
                 seed: int = 0) -> None:
        self.cell = float(cell)
        src = np.asarray(src_xyz, dtype=np.float64)
        if len(src) > n_samples:
            src = src[np.random.default_rng(seed).choice(len(src), n_samples, replace=False)]
        self.sample = src
        c = np.floor(np.asarray(tgt_xyz, dtype=np.float64) / self.cell).astype(np.int64)
        self.lo = c.min(0) - 1
        c = c - self.lo
        self.dims = c.max(0) + 2
        flat = np.unique((c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2])
        offs = np.array([(dx * self.dims[1] + dy) * self.dims[2] + dz
                         for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)])
        keys = np.unique((flat[:, None] + offs[None]).ravel())
        n_cells = int(np.prod(self.dims))
        if n_cells <= _MAX_DENSE_CELLS:
            self.grid = np.zeros(n_cells, dtype=bool)
            self.grid[keys] = True
            self.keys = None
        else:
            self.grid = None
            self.keys = keys

    def __call__(self, Ts: np.ndarray) -> np.ndarray:
        Ts = np.asarray(Ts, dtype=np.float64)
        single = Ts.ndim == 2
        Ts = Ts[None] if single else Ts
        X = self.sample @ Ts[:, :3, :3].transpose(0, 2, 1) + Ts[:, None, :3, 3]
        c = np.floor(X / self.cell).astype(np.int64) - self.lo
        inside = np.all((c >= 0) & (c < self.dims), axis=2)
        k = np.where(inside, (c[..., 0] * self.dims[1] + c[..., 1]) * self.dims[2] + c[..., 2], 0)
        if self.grid is not None:
            hit = self.grid[k]
        else:
            pos = np.clip(np.searchsorted(self.keys, k), 0, len(self.keys) - 1)
            hit = self.keys[pos] == k
        fit = (hit & inside).mean(1)
        return fit[0] if single else fit


class SurfaceResidual:
    """``judge(Ts) -> (geometric (B,), color (B,))``: how tightly poses lay the source on the target's
    surface, lower is better in both.

    The overlap score above saturates near 1 for any good pose, so it cannot tell a good pose from a
    better one (issue #10: it rejected eq. 6-9 refinements such as 0.81 deg / 4.6 cm -> 0.07 deg / 0.3 cm).

    - geometric: a truncated point-to-plane cost. For sampled source points moved by T, the distance
      along the target normal to the nearest target point within ``tau``, capped at ``tau`` (tau where
      there is none), squared and averaged, in units of tau^2. Points outside the overlap cost a constant,
      so it does not reward sliding into or out of it; inside, it falls with every millimetre of alignment.
    - color: the mean absolute color difference to that nearest target point (capped at ``color_cap``;
      the cap where there is none). Point-to-plane is blind to a slide along a plane; color is not
      (measured on synthetic seed 9009: a 2.9 cm -> 25 cm slide lowered the geometric cost 5% and raised
      this one 18%).

    Args:
        src_xyz (N, 3), src_rgb (N, 3), tgt_xyz (M, 3), tgt_rgb (M, 3): clouds in their own frames.
        tau: truncation (m); ~1.5-2 x the point spacing.
        n_samples: source points sampled (deterministically).
        tgt_normals (M, 3): the target's normals when the caller has them (else estimated at 2 tau).
    """

    def __init__(self, src_xyz: np.ndarray, src_rgb: np.ndarray, tgt_xyz: np.ndarray, tgt_rgb: np.ndarray,
                 tau: float, n_samples: int = 3000, color_cap: float = 0.3, seed: int = 0,
                 tgt_normals: np.ndarray | None = None) -> None:
        self.tau, self.color_cap = float(tau), float(color_cap)
        src, rgb = np.asarray(src_xyz, dtype=np.float64), np.asarray(src_rgb, dtype=np.float64)
        if len(src) > n_samples:
            keep = np.random.default_rng(seed).choice(len(src), n_samples, replace=False)
            src, rgb = src[keep], rgb[keep]
        self.sample, self.sample_rgb = src, rgb
        self.tgt, self.tgt_rgb = np.asarray(tgt_xyz, dtype=np.float64), np.asarray(tgt_rgb, dtype=np.float64)
        self.tree = cKDTree(self.tgt)
        self.normals = estimate_normals(self.tgt, 2.0 * self.tau) if tgt_normals is None else np.asarray(tgt_normals)

    def __call__(self, Ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Ts = np.asarray(Ts, dtype=np.float64)
        Ts = Ts[None] if Ts.ndim == 2 else Ts
        geo, col = np.empty(len(Ts)), np.empty(len(Ts))
        for k, T in enumerate(Ts):
            x = apply(T, self.sample)
            d, j = self.tree.query(x, k=1, distance_upper_bound=self.tau, workers=-1)
            ok = np.isfinite(d)
            r = np.full(len(x), self.tau)
            r[ok] = np.minimum(np.abs(np.einsum("ki,ki->k", x[ok] - self.tgt[j[ok]], self.normals[j[ok]])), self.tau)
            c = np.full(len(x), self.color_cap)
            c[ok] = np.minimum(np.abs(self.sample_rgb[ok] - self.tgt_rgb[j[ok]]).mean(1), self.color_cap)
            geo[k], col[k] = float(np.mean(r * r)) / self.tau**2, float(np.mean(c))
        return geo, col
