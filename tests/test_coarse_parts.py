"""Unit tests of the coarse stage's parts on hand-made data: subsampling, partition, Gaussians (eq. 4),
robust estimators, Gaussian superpoint registration (eq. 6-9), config validation."""

import numpy as np
import pytest

from gegs.config import RegistrationConfig
from gegs.errors import ConfigError
from gegs.geometry.gaussians import covariance_eq4, fit_gaussians
from gegs.geometry.se3 import make_T, perturb, random_rotation
from gegs.geometry.se3 import quat_from_R as rotmat_to_quat
from gegs.geometry.se3 import quat_to_R as quat_to_rotmat
from gegs.geometry.subsample import grid_subsample, partition
from gegs.metrics import rre, rte
from gegs.registration.estimators import kabsch, lgr, ransac
from gegs.registration.gaussian_reg import gaussian_registration


def test_grid_subsample_means_per_cell():
    xyz = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.15, 0.0, 0.0]])
    rgb = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]], dtype=np.float32)
    p, c, inv = grid_subsample(xyz, rgb, 0.1)
    assert len(p) == 2
    assert inv[0] == inv[1] != inv[2]
    np.testing.assert_allclose(p[inv[0]], [0.02, 0.02, 0.02], atol=1e-7)
    np.testing.assert_allclose(c[inv[0]], [0.5, 0, 0.5], atol=1e-7)
    np.testing.assert_allclose(c[inv[2]], [0, 1, 0])


def test_partition_caps_patches_and_keeps_nearest():
    rng = np.random.default_rng(0)
    pts = rng.random((2000, 3))
    sp, _, _ = grid_subsample(pts, None, 0.5)
    part = partition(pts, sp, 16)
    assert part.patches.shape == (len(sp), 16)
    assert part.counts.max() <= 16
    for k in range(len(sp)):
        members = np.nonzero(part.assign == k)[0]
        kept = part.patch(k)
        assert set(kept) <= set(members)
        if len(members) > 16:  # the kept ones are the nearest of the assigned
            d_all = np.sort(np.linalg.norm(pts[members] - sp[k], axis=1))
            d_kept = np.linalg.norm(pts[kept] - sp[k], axis=1)
            assert d_kept.max() <= d_all[15] + 1e-12


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    R = np.stack([random_rotation(rng, a) for a in np.linspace(0.1, 3.1, 20)])
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-9)


def test_fit_gaussians_eq4_on_a_plane():
    rng = np.random.default_rng(2)
    xy = rng.random((4000, 2))
    pts = np.c_[xy, 0.001 * rng.standard_normal(4000)]
    R = random_rotation(rng, 0.7)
    pts = pts @ R.T
    sp, _, _ = grid_subsample(pts, None, 0.25)
    part = partition(pts, sp, 64)
    g = fit_gaussians(pts, np.full_like(pts, 0.5), part, normal_lambda=0.05)
    n_true = R[:, 2]
    full = g.counts >= 32
    assert np.all(np.abs(g.normals[full] @ n_true) > 0.99)  # the normal is the plane's
    lam = 0.05 * np.exp(g.log_scales).mean(1)
    np.testing.assert_allclose(covariance_eq4(g.quats, g.log_scales, g.normals, lam), g.covariances, atol=1e-6)
    # absolute reading adds exactly lambda along the normal
    ga = fit_gaussians(pts, np.full_like(pts, 0.5), part, normal_lambda=0.05, lambda_mode="absolute")
    var_n = np.einsum("ki,kij,kj->k", ga.normals, ga.covariances, ga.normals)
    assert np.all(var_n[full] > 0.05)
    assert np.all((g.opacity > 0) & (g.opacity <= 1))


def _corr_problem(seed=3, n_in=150, n_out=350):
    rng = np.random.default_rng(seed)
    T = make_T(random_rotation(rng, 0.8), rng.normal(size=3))
    P = rng.random((n_in + n_out, 3)) * 3
    Q = P @ T[:3, :3].T + T[:3, 3] + 0.005 * rng.standard_normal(P.shape)
    Q[n_in:] = rng.random((n_out, 3)) * 3  # 70% outliers
    return P, Q, T


def test_kabsch_exact():
    P, Q, T = _corr_problem(n_out=0)
    np.testing.assert_allclose(kabsch(P, P @ T[:3, :3].T + T[:3, 3]), T, atol=1e-9)


@pytest.mark.parametrize("method", ["lgr", "ransac"])
def test_estimators_reject_outliers(method):
    P, Q, T = _corr_problem()
    w = np.ones(len(P))
    if method == "lgr":
        group = np.arange(len(P)) % 40  # local sets mix inliers and outliers
        est = lgr(P, Q, w, group, tau=0.05)
    else:
        est = ransac(P, Q, w, tau=0.05, iterations=5000)
    assert rre(est.T, T) < 1.0 and rte(est.T, T) < 0.02
    assert 140 <= est.n_inliers <= 160
    assert est.inliers[:150].mean() > 0.9 and est.inliers[150:].mean() < 0.05


def _gaussians_of(pts, voxel=0.15):
    sp, _, _ = grid_subsample(pts, None, voxel)
    return fit_gaussians(pts, np.full_like(pts, 0.5), partition(pts, sp, 64))


@pytest.mark.parametrize("weighting", ["gicp", "isotropic", "literal"])
def test_gaussian_registration_improves_a_perturbed_pose(weighting):
    rng = np.random.default_rng(4)
    # a box corner: three planes, so every direction is constrained
    u = rng.random((6000, 2)) * 1.5
    pts = np.concatenate([np.c_[u[:2000], np.zeros(2000)], np.c_[u[2000:4000, 0], np.zeros(2000), u[2000:4000, 1]],
                          np.c_[np.zeros(2000), u[4000:]]])
    T_gt = make_T(random_rotation(rng, 0.3), [0.2, -0.1, 0.3])
    src = pts + 0.002 * rng.standard_normal(pts.shape)
    tgt = pts[rng.permutation(len(pts))[:5000]] @ T_gt[:3, :3].T + T_gt[:3, 3]
    g_s, g_t = _gaussians_of(src), _gaussians_of(tgt)
    T0 = perturb(T_gt, rng, 3.0, 0.05)
    res = gaussian_registration(g_s, g_t, T0, voxel=0.15, weighting=weighting, max_iterations=30)
    if weighting == "gicp":  # the default reading: converges close to the truth
        assert res.rejected is None
        assert rre(res.T, T_gt) < 1.0 and rte(res.T, T_gt) < 0.02
    else:
        # point-to-point readings on superpoint means are biased by the two clouds' different sampling;
        # they may improve the rotation, or drift and be rejected -- but never return a far-off pose
        if res.rejected is None:
            assert rre(res.T, T_gt) < rre(T0, T_gt)
        else:
            np.testing.assert_array_equal(res.T, T0)


def test_config_ranges_and_round_trip():
    cfg = RegistrationConfig.from_dict({"gaussian_registration": {"gamma": 1.5}, "coarse": "ransac"})
    assert cfg.gaussian_registration.gamma == 1.5
    assert RegistrationConfig.from_dict(cfg.to_dict()) == cfg
    for bad in ({"gaussian_registration": {"gamma": 9}}, {"superpoints": {"normal_lambda": 0.5}},
                {"coarse": "icp"}, {"nope": 1}, {"estimator": {"min_inliers": "many"}}):
        with pytest.raises(ConfigError):
            RegistrationConfig.from_dict(bad)


def test_overlap_verifier_prefers_the_true_pose():
    from gegs.registration.verify import OverlapVerifier

    rng = np.random.default_rng(5)
    u = rng.random((8000, 2)) * 2
    pts = np.c_[u, 0.3 * np.sin(3 * u[:, 0]) * np.cos(2 * u[:, 1])]  # a wavy surface
    T_gt = make_T(random_rotation(rng, 0.5), [0.3, 0.1, -0.2])
    tgt = pts @ T_gt[:3, :3].T + T_gt[:3, 3]
    v = OverlapVerifier(pts, tgt, cell=0.03)
    wrong = [perturb(T_gt, rng, a, a / 50) for a in (2.0, 5.0, 20.0)]
    scores = v(np.stack([T_gt, *wrong]))
    assert scores[0] > 0.95
    assert np.all(np.diff(scores) < 0)  # further off, less overlap
    assert v(make_T(t=[100, 0, 0])) == 0.0  # far outside the target's box: no hit, no error
    # the hash fallback (huge boxes) agrees with the dense grid
    import gegs.registration.verify as V

    old, V._MAX_DENSE_CELLS = V._MAX_DENSE_CELLS, 0
    try:
        np.testing.assert_allclose(OverlapVerifier(pts, tgt, cell=0.03)(np.stack([T_gt, *wrong])), scores)
    finally:
        V._MAX_DENSE_CELLS = old


def test_compatibility_hypotheses_find_a_small_consistent_set():
    from gegs.registration.estimators import compatibility_hypotheses

    P, Q, T = _corr_problem(n_in=30, n_out=470)  # 6% inliers
    Hs = compatibility_hypotheses(P, Q, np.ones(len(P)), tau=0.05, seeds=50)
    errs = [rre(H, T) + 100 * rte(H, T) for H in Hs]
    assert min(errs) < 2.0


def test_eq6_and_eq8_on_a_hand_computed_three_gaussian_case():
    """One source Gaussian with two target candidates (eq. 6), three correspondences (eq. 8), by hand."""
    from gegs.registration.gaussian_reg import literal_cross_covariance, soft_assignment

    # eq. 6: d = |dmu|^2 / v^2 + lambda_d ||dSigma||_F / v^2 with v = 0.5, lambda_d = 0.1, gamma = 2
    d_pos = np.array([[0.25, 0.5]])  # m
    fro = np.array([[0.0, 0.05]])
    d1 = 0.25**2 / 0.25  # 0.25
    d2 = 0.5**2 / 0.25 + 0.1 * 0.05 / 0.25  # 1.02
    A = soft_assignment(d_pos, fro, np.array([[True, True]]), gamma=2.0, lambda_d=0.1, scale=0.5)
    e1, e2 = np.exp(-2 * d1), np.exp(-2 * d2)
    np.testing.assert_allclose(A, [[e1 / (e1 + e2), e2 / (e1 + e2)]], rtol=1e-12)
    A = soft_assignment(d_pos, fro, np.array([[False, True]]), gamma=2.0, lambda_d=0.1, scale=0.5)
    np.testing.assert_allclose(A, [[0.0, 1.0]])
    assert soft_assignment(d_pos, fro, np.array([[False, False]]), gamma=2.0, lambda_d=0.1, scale=0.5).sum() == 0

    # eq. 8 as printed, three correspondences with diagonal target covariances
    P = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    Q = np.array([[1.0, 1, 0], [1, 2, 0], [-1, 1, 0]])
    w = np.array([1.0, 2.0, 1.0])
    St = np.stack([np.diag([1.0, 1, 1]), np.diag([2.0, 1, 1]), np.diag([1.0, 4, 1])])
    cp = np.array([2.0, 2.0, 0]) / 4  # (1*0 + 2*1 + 1*0, 1*0 + 2*0 + 1*2) / 4
    cq = np.array([1 + 2 - 1, 1 + 4 + 1, 0.0]) / 4
    H = sum(w[n] * np.diag(1 / np.diag(St[n])) @ np.outer(P[n] - cp, Q[n] - cq) for n in range(3))
    H_got, cp_got, cq_got = literal_cross_covariance(P, Q, w, St)
    np.testing.assert_allclose(cp_got, cp)
    np.testing.assert_allclose(cq_got, cq)
    np.testing.assert_allclose(H_got, H, atol=1e-8)
    # with isotropic unit covariances eq. 8-9 recover a known rotation exactly
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    P3 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 1]])
    H3, a, b = literal_cross_covariance(P3, P3 @ Rz.T + [1, 2, 3], np.ones(4), np.stack([np.eye(3)] * 4))
    from gegs.geometry.rigid import rigid_from_cross_covariance as _svd_solve

    T = _svd_solve(H3, a, b)
    np.testing.assert_allclose(T[:3, :3], Rz, atol=1e-8)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3], atol=1e-8)
