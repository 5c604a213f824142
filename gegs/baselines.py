"""Open3D baselines that GeGS is measured against, with the Open3D tutorials' settings.

- :func:`fpfh_ransac`: global registration (FPFH + RANSAC), the "Global registration" tutorial:
  voxel 5 cm, normals at 2 voxels (30 nn), FPFH at 5 voxels (100 nn), mutual filter, distance 1.5 voxel,
  edge-length 0.9 and distance checkers, 100k iterations at confidence 0.999.
- :func:`colored_icp`: multi-scale colored ICP, the "Colored point cloud registration" tutorial:
  radii 4/2/1 cm with 50/30/14 iterations.
- :func:`generalized_icp`: GICP at the same scales, small_gicp when installed (``gegs[bench]``), else Open3D.

They are baselines only: GeGS's own stages never call them (the fine stage must beat colored ICP
with its own code). They are here so that a benchmark runs both on the same pairs in one run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from gegs.types import PointCloud


@dataclass
class BaselineResult:
    T: np.ndarray  # (4, 4) src -> tgt
    seconds: float
    fitness: float
    inlier_rmse: float
    method: str
    seconds_features: float = 0.0  # fpfh_ransac: of ``seconds``, the voxelization, normals and FPFH
    correspondences: tuple[np.ndarray, np.ndarray] | None = None  # fpfh_ransac on request: mutual FPFH matches


class _Stopwatch:
    """The wall time of a ``with`` block (``time.perf_counter``): ``seconds`` is the time since the block
    began, read inside it, and the block's whole time after it."""

    def __enter__(self) -> _Stopwatch:
        self._start, self._end = time.perf_counter(), None
        return self

    def __exit__(self, *exc) -> None:
        self._end = time.perf_counter()

    @property
    def seconds(self) -> float:
        return (time.perf_counter() if self._end is None else self._end) - self._start


def _o3d_cloud(cloud: PointCloud):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz.astype(np.float64)))
    pcd.colors = o3d.utility.Vector3dVector(cloud.colors_or_grey().astype(np.float64))
    return pcd


def _preprocess(pcd, voxel: float):
    import open3d as o3d

    down = pcd.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 2, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 5, max_nn=100)
    )
    return down, fpfh


def fpfh_ransac(
    src: PointCloud, tgt: PointCloud, voxel: float = 0.05, max_iterations: int = 100_000,
    confidence: float = 0.999, seed: int = 0, with_correspondences: bool = False,
) -> BaselineResult:
    """Open3D FPFH + RANSAC with the tutorial's settings (see module docstring); with
    ``with_correspondences``, also the mutual FPFH matches (``correspondences``, not timed)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    with _Stopwatch() as clock:
        s_down, s_f = _preprocess(_o3d_cloud(src), voxel)
        t_down, t_f = _preprocess(_o3d_cloud(tgt), voxel)
        t_feat = clock.seconds
        dist = voxel * 1.5
        res = reg.registration_ransac_based_on_feature_matching(
            s_down, t_down, s_f, t_f, True, dist,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(max_iterations, confidence),
        )
    corr = None
    if with_correspondences:  # not timed: only the benchmark's inlier ratio reads them
        corr = _mutual_feature_matches(np.asarray(s_down.points), np.asarray(t_down.points),
                                       np.asarray(s_f.data).T, np.asarray(t_f.data).T)
    return BaselineResult(np.asarray(res.transformation).copy(), clock.seconds, float(res.fitness),
                          float(res.inlier_rmse), "open3d_fpfh_ransac", t_feat, corr)


def _mutual_feature_matches(sx: np.ndarray, tx: np.ndarray, sf: np.ndarray, tf: np.ndarray):
    """Mutual nearest neighbours in FPFH space, best (smallest feature distance) first: the putative
    correspondences Open3D's mutual filter keeps, as (src (K, 3), tgt (K, 3))."""
    from scipy.spatial import cKDTree

    from gegs.geometry.neighbors import mutual_pairs

    d, j = cKDTree(tf).query(sf, k=1, workers=-1)
    _, back = cKDTree(sf).query(tf, k=1, workers=-1)
    i, j = mutual_pairs(np.arange(len(sf)), j, back.__getitem__)
    order = np.argsort(d[i], kind="stable")
    return sx[i[order]].astype(np.float64), tx[j[order]].astype(np.float64)


def generalized_icp(src: PointCloud, tgt: PointCloud, init: np.ndarray, voxels: tuple[float, ...] = (0.04, 0.02, 0.01),
                    iterations: tuple[int, ...] = (50, 30, 14), backend: str = "auto") -> BaselineResult:
    """GICP (Segal et al. 2009) from ``init``, coarse to fine, correspondences within 2 voxels.

    ``backend`` 'auto': small_gicp (Koide 2024; ``pip install 'gegs[bench]'``) when it imports, else Open3D's
    ``registration_generalized_icp``; 'small_gicp' / 'open3d' force one. ``method`` says which ran. small_gicp
    does its own voxel downsampling, covariances (10 neighbours, its default) and KD-tree per level, on
    every core (as Open3D's ICP does)."""
    if backend not in ("auto", "small_gicp", "open3d"):
        raise ValueError(f"backend must be auto, small_gicp or open3d, got {backend!r}")
    small_gicp = None
    if backend != "open3d":
        try:
            import small_gicp
        except ImportError:
            if backend == "small_gicp":
                raise
    with _Stopwatch() as clock:
        T = np.asarray(init, dtype=np.float64).copy()
        if small_gicp is not None:
            import os

            threads = max(1, os.cpu_count() or 1)
            s64, t64 = src.xyz.astype(np.float64), tgt.xyz.astype(np.float64)
            r = sd = None
            for v, it in zip(voxels, iterations):
                td, tree = small_gicp.preprocess_points(t64, downsampling_resolution=v, num_threads=threads)
                sd, _ = small_gicp.preprocess_points(s64, downsampling_resolution=v, num_threads=threads)
                r = small_gicp.align(td, sd, tree, T, registration_type="GICP", max_correspondence_distance=2 * v,
                                     num_threads=threads, max_iterations=it)
                T = np.asarray(r.T_target_source, dtype=np.float64).copy()
            fitness = float(r.num_inliers) / max(1, sd.size())  # the finest level's, as Open3D's
            return BaselineResult(T, clock.seconds, fitness, float("nan"), "small_gicp")
        import open3d as o3d

        reg = o3d.pipelines.registration
        s, t = _o3d_cloud(src), _o3d_cloud(tgt)
        res = None
        for v, it in zip(voxels, iterations):
            sd, td = s.voxel_down_sample(v), t.voxel_down_sample(v)
            res = reg.registration_generalized_icp(sd, td, 2 * v, T, reg.TransformationEstimationForGeneralizedICP(),
                                                   reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                                                              max_iteration=it))
            T = np.asarray(res.transformation).copy()
    return BaselineResult(T, clock.seconds, float(res.fitness), float(res.inlier_rmse), "open3d_generalized_icp")


def colored_icp(
    src: PointCloud, tgt: PointCloud, init: np.ndarray,
    radii: tuple[float, ...] = (0.04, 0.02, 0.01), iterations: tuple[int, ...] = (50, 30, 14),
) -> BaselineResult:
    """Open3D multi-scale colored ICP from ``init`` with the tutorial's settings."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    with _Stopwatch() as clock:
        s, t = _o3d_cloud(src), _o3d_cloud(tgt)
        T = np.asarray(init, dtype=np.float64).copy()
        res = None
        for radius, iters in zip(radii, iterations):
            sd, td = s.voxel_down_sample(radius), t.voxel_down_sample(radius)
            for p in (sd, td):  # normals at 2 voxels: the tutorial's (the polish's too; not the fine stage's 2.5)
                p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius * 2, max_nn=30))
            try:
                res = reg.registration_colored_icp(
                    sd, td, radius, T, reg.TransformationEstimationForColoredICP(),
                    reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iters),
                )
            except RuntimeError:  # Open3D raises when no correspondence is within the radius: it failed
                return BaselineResult(T, clock.seconds, 0.0, float("inf"), "open3d_colored_icp")
            T = np.asarray(res.transformation).copy()
    return BaselineResult(T, clock.seconds, float(res.fitness), float(res.inlier_rmse), "open3d_colored_icp")
