"""A last, fine-scale colored-ICP step after the fine stage, kept only when it tightens the fit.

Why (measured, issue #10, ``benchmarks/fine_vs_colored_icp.py``): started from the ground truth, the fine
stage's 1 cm point-to-plane level drifts on real Kinect pairs (7-Scenes 8->18: to 0.09 deg / 0.56 cm;
ICL-NUIM noisy: 0.07 deg / 0.24 cm) while its 2 cm level alone stays there (0.000 deg / 0.09 cm and
0.000 / 0.000): at 1 cm the geometric optimum follows the depth noise. Color breaks the tie. The
rendering term (eq. 10) was measured not to (it is off on those pairs; forced on, it moves 8->18 by
0.003 deg). Open3D's colored ICP (Park et al., ICCV 2017), a joint color + point-to-plane objective,
does at one scale and a tight correspondence radius; from a wrong basin it can also pull a good pose
away (7-Scenes 150->199: 1.7 -> 3.1 deg), so its result is judged against the pose it started from by
the same GT-free judge that keeps eq. 6-9 (:class:`gegs.registration.verify.SurfaceResidual` on the
``voxel`` grid): kept when its colors agree no worse and its point-to-plane fit is at most
``geo_tolerance`` looser (color is what it adds; geometry at 1 cm is what is noisy).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from gegs.config import FineConfig
from gegs.geometry.neighbors import estimate_normals, voxel_downsample
from gegs.geometry.se3 import apply
from gegs.registration.verify import SurfaceResidual


@dataclass
class PolishResult:
    T: np.ndarray  # the kept pose (the start when not kept)
    kept: bool
    T_candidate: np.ndarray  # what colored ICP returned
    residual_start: float
    residual: float
    color_residual_start: float
    color_residual: float
    seconds: float
    reason: str = ""


def colored_icp_polish(src_xyz: np.ndarray, src_rgb: np.ndarray, tgt_xyz: np.ndarray, tgt_rgb: np.ndarray,
                       T0: np.ndarray, voxel: float = FineConfig.polish_voxel,
                       iterations: int = FineConfig.polish_iterations,
                       geo_tolerance: float = FineConfig.polish_geo_tolerance,
                       color_tolerance: float = FineConfig.polish_color_tolerance, n_samples: int = 20_000,
                       margin_voxels: float = 4.0) -> PolishResult:
    """One scale of Open3D colored ICP from ``T0`` (correspondences within ``voxel``), then the judge.

    Both clouds are first cropped to their overlap at ``T0`` (points within ``margin_voxels * voxel`` of
    the other cloud): a point farther than that has no correspondence within ``voxel`` for any pose the
    polish reaches, and colored ICP's set-up (the target's normals and color gradients, a neighbour
    search over every target point) costs as much as 30 of its iterations (measured on the 15 pairs of
    ``benchmarks/fine_vs_colored_icp.py``: ~0.36 s of set-up against ~0.02 s an iteration at 60k points).
    With 4 voxels the polish's result and verdict are those of the uncropped clouds on all 15 pairs and its
    median time 0.83 -> 0.46 s; 3 voxels changed one pair's result (Open3D's color gradients near the cut)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    T0 = np.asarray(T0, dtype=np.float64)
    sx, sc = voxel_downsample(src_xyz, src_rgb, voxel)
    tx, tc = voxel_downsample(tgt_xyz, tgt_rgb, voxel)
    icp_sx, icp_sc = sx, sc
    if margin_voxels > 0:
        margin, moved = margin_voxels * voxel, apply(T0, sx)
        near_t = np.isfinite(cKDTree(moved).query(tx, k=1, distance_upper_bound=margin, workers=-1)[0])
        near_s = np.isfinite(cKDTree(tx).query(moved, k=1, distance_upper_bound=margin, workers=-1)[0])
        if near_s.sum() >= 100 and near_t.sum() >= 100:
            # the judge keeps every source point: outside the overlap each costs its constant, and the
            # tolerances below are fractions of that whole mean (the cropped target changes nothing for
            # it: no source point reaches a dropped one within tau)
            icp_sx, icp_sc, tx, tc = sx[near_s], sc[near_s], tx[near_t], tc[near_t]
    clouds = []
    for x, c in ((icp_sx, icp_sc), (tx, tc)):
        p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(x, np.float64)))
        p.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(c, np.float64), 0, 1))
        clouds.append(p)
    # colored ICP's residuals (point-to-plane and the color gradient on the tangent plane) use the
    # target's normals only; the source's would cost as much again for nothing. 2 voxels: Open3D's
    # colored-ICP recipe (its tutorial, and gegs.baselines), deliberately not the fine levels' 2.5
    # (gegs.registration.fine.levels.NORMAL_RADIUS)
    tgt_normals = estimate_normals(tx, 2 * voxel)
    clouds[1].normals = o3d.utility.Vector3dVector(tgt_normals)
    try:
        out = reg.registration_colored_icp(
            clouds[0], clouds[1], voxel, T0, reg.TransformationEstimationForColoredICP(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations))
        T1 = np.asarray(out.transformation, dtype=np.float64).copy()
    except RuntimeError as e:  # Open3D raises when no correspondence is within the radius
        return PolishResult(T0, False, T0, np.nan, np.nan, np.nan, np.nan, time.perf_counter() - t0, f"colored ICP: {e}")
    judge = SurfaceResidual(sx, sc, tx, tc, tau=2 * voxel, n_samples=n_samples, tgt_normals=tgt_normals)
    (g0, g1), (c0, c1) = judge(np.stack([T0, T1]))
    kept = bool(np.all(np.isfinite(T1)) and c1 <= c0 * (1 + color_tolerance) and g1 <= g0 * (1 + geo_tolerance))
    why = "" if kept else (f"not kept: color residual {c1 / c0 - 1:+.2%}, point-to-plane {g1 / g0 - 1:+.2%} "
                           "against its start")
    return PolishResult(T1 if kept else T0, kept, T1, float(g0), float(g1), float(c0), float(c1),
                        time.perf_counter() - t0, why)


class Polish:
    """The fine stage's last step (``fine.polish``), built once from the ``fine`` block: ``stage(pair,
    T)`` -> :class:`PolishResult`, or None when it does not apply (polish off, or a cloud without
    color: colored ICP needs both)."""

    def __init__(self, cfg: FineConfig) -> None:
        self.cfg = cfg

    def __call__(self, pair, T: np.ndarray) -> PolishResult | None:
        c = self.cfg
        if c.polish != "colored_icp" or pair.src.rgb is None or pair.tgt.rgb is None:
            return None
        return colored_icp_polish(pair.src.xyz, pair.src.rgb, pair.tgt.xyz, pair.tgt.rgb, T, voxel=c.polish_voxel,
                                  iterations=c.polish_iterations, geo_tolerance=c.polish_geo_tolerance,
                                  color_tolerance=c.polish_color_tolerance)
