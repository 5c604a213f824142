"""Renders of the fine stage's iterations for the viewers (``record_renders``; not part of the fit)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from gegs.config import FineConfig
from gegs.geometry.neighbors import estimate_normals
from gegs.geometry.subsample import grid_subsample
from gegs.registration.fine.levels import NORMAL_RADIUS, point_gaussians
from gegs.registration.fine.render import _render
from gegs.render.cameras import overlap_points, overlap_views


class ViewRenderer:
    """Renders of every iteration for the viewers (it records nothing: ``refine`` hands what it renders
    to ``on_step``): the source (moved by the iteration's pose, colors
    as rendered) and the target, from fixed views chosen once at the start pose, so a viewer can step
    through iterations with the cameras held still. Built only when renders are requested."""

    def __init__(self, src_xyz, src_rgb, tgt_xyz, tgt_rgb, T0: np.ndarray, s: FineConfig) -> None:
        v = max(s.render_voxel_min, s.levels[-1])
        sx, sc, _ = grid_subsample(src_xyz, src_rgb, v)
        tx, tc, _ = grid_subsample(tgt_xyz, tgt_rgb, v)
        tn = estimate_normals(tx, NORMAL_RADIUS * v)
        self.gs_src = point_gaussians(sx, sc, estimate_normals(sx, NORMAL_RADIUS * v), v)
        self.gs_tgt = point_gaussians(tx, tc, tn, v)
        x = sx.astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]
        tree = cKDTree(tx)
        ov = overlap_points(x, tx.astype(np.float64), 3 * v, tree)
        if len(ov) < 50:
            ov = tx.astype(np.float64)
        self.views = overlap_views(ov, tn[tree.query(ov, k=1, workers=-1)[1]], n_views=min(s.n_views, 4),
                                   sigma=0.6 * v, max_size=s.record_size, min_size=s.record_size)
        self.device = s.device
        self.tgt = _render(self.gs_tgt, np.eye(4), self.views, s.device)[0]

    def __call__(self, T: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        I_s = _render(self.gs_src, T, self.views, self.device)[0]
        return {f"view{k}": (np.clip(I_s[k], 0, 1).astype(np.float32), np.clip(self.tgt[k], 0, 1).astype(np.float32))
                for k in range(len(I_s))}
