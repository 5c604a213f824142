"""Metrics against hand-computed cases (paper eq. 25-32 and the 3DMatch protocol)."""

import math

import numpy as np
import pytest

from gegs import metrics as M
from gegs.geometry.se3 import make_T, so3_exp


def rot(axis, deg):
    a = np.asarray(axis, dtype=float)
    return so3_exp(a / np.linalg.norm(a) * math.radians(deg))


def test_rre_degrees_and_radians():
    assert M.rre(make_T(rot([0, 0, 1], 10)), np.eye(4)) == pytest.approx(10.0, abs=1e-9)
    assert M.rre(make_T(rot([1, 0, 0], 90)), np.eye(4), degrees=False) == pytest.approx(math.pi / 2)
    assert M.rre(make_T(rot([0, 1, 0], 180)), np.eye(4)) == pytest.approx(180.0, abs=1e-6)
    # relative: both rotated the same way -> no error
    R = rot([1, 2, 3], 37)
    assert M.rre(make_T(R), make_T(R)) == pytest.approx(0.0, abs=1e-6)


def test_rte():
    assert M.rte(make_T(t=[3, 4, 0]), np.eye(4)) == pytest.approx(5.0)
    assert M.rte(make_T(t=[1, 1, 1]), make_T(t=[1, 1, 1])) == 0.0


def _grid(n=10, step=0.02):
    g = np.stack(np.meshgrid(*[np.arange(n) * step] * 3, indexing="ij"), -1).reshape(-1, 3)
    return g


def test_rmse_over_gt_correspondences():
    src = _grid()
    T_gt = make_T(rot([0, 0, 1], 20), [0.5, -0.2, 0.1])
    tgt = src @ T_gt[:3, :3].T + T_gt[:3, 3]
    T_est = make_T(t=[0.1, 0, 0]) @ T_gt  # every point off by exactly 0.1 m
    assert M.rmse_gt_corr(src, tgt, T_est, T_gt) == pytest.approx(0.1)
    assert M.rmse_gt_corr(src, tgt, T_gt, T_gt, literal=True) == pytest.approx(0.0, abs=1e-9)
    # half of the target missing: C* shrinks, the RMSE of a pure translation does not change
    assert M.rmse_gt_corr(src, tgt[: len(tgt) // 2], T_est, T_gt) == pytest.approx(0.1)
    # no overlap at all -> inf, never a fake small number
    assert M.rmse_gt_corr(src, tgt + 100.0, T_est, T_gt) == math.inf


def test_rmse_info_3dmatch_protocol():
    info = np.eye(6)
    # pure translation of 0.1 m: p = 0.01 / 1
    assert M.rmse_info(make_T(t=[0.1, 0, 0]), np.eye(4), info) == pytest.approx(0.1)
    # 60 deg about z: q = (cos30, 0, 0, sin30) -> q.z = 0.5; info rotation block 4 -> p = 4 * 0.25
    info2 = np.diag([1, 1, 1, 4, 4, 4]).astype(float)
    assert M.rmse_info(make_T(rot([0, 0, 1], 60)), np.eye(4), info2) == pytest.approx(1.0)
    # info[0,0] normalizes
    assert M.rmse_info(make_T(t=[0.1, 0, 0]), np.eye(4), 2 * np.eye(6)) == pytest.approx(0.1)
    # the error is taken relative to T_gt
    T_gt = make_T(rot([1, 0, 0], 30), [1, 2, 3])
    assert M.rmse_info(T_gt, T_gt, info) == pytest.approx(0.0, abs=1e-9)


def test_success_tests():
    assert M.rre_rte_success(make_T(rot([0, 0, 1], 14.9), [0.29, 0, 0]), np.eye(4))
    assert not M.rre_rte_success(make_T(rot([0, 0, 1], 15.1)), np.eye(4))
    assert not M.rre_rte_success(make_T(t=[0, 0.31, 0]), np.eye(4))
    assert M.rr_indoor([0.1, 0.19, 0.25]) == pytest.approx(2 / 3)
    assert M.rr_outdoor([2.0, 4.0, 1.0], [1.0, 1.0, 1.6]) == pytest.approx(1 / 3)


def test_inlier_ratio_and_fmr():
    p = np.zeros((4, 3))
    q = np.array([[0.05, 0, 0], [0, 0.09, 0], [0, 0, 0], [0.2, 0, 0]])
    assert M.inlier_ratio(p, q, np.eye(4)) == pytest.approx(0.75)
    assert M.inlier_ratio(p, q, make_T(t=[0.2, 0, 0])) == pytest.approx(0.25)  # only the last one
    assert M.inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4)) == 0.0
    assert M.feature_matching_recall([0.01, 0.05, 0.2]) == pytest.approx(2 / 3)


def test_patch_inlier_ratio():
    src = np.array([[0, 0, 0], [0.01, 0, 0], [5, 5, 5]], dtype=float)
    tgt = np.array([[0.03, 0, 0], [9, 9, 9]], dtype=float)
    src_patches = [np.array([0, 1]), np.array([2])]
    tgt_patches = [np.array([0]), np.array([1])]
    # match 0->0 overlaps (0.02 m apart), match 1->1 does not
    assert M.patch_inlier_ratio(src, tgt, src_patches, tgt_patches, [[0, 0], [1, 1]], np.eye(4)) == 0.5
    # under a pose that moves src by +4 m in every axis, patch 1 (5,5,5)->(9,9,9) overlaps instead
    assert M.patch_inlier_ratio(src, tgt, src_patches, tgt_patches, [[1, 1]], make_T(t=[4, 4, 4])) == 1.0


def test_evaluate_and_summarize():
    src = _grid(6)
    T_gt = make_T(rot([0, 1, 0], 5), [0.1, 0, 0])
    tgt = src @ T_gt[:3, :3].T + T_gt[:3, 3]
    good = M.evaluate_pose(T_gt, T_gt, src, tgt)
    bad = M.evaluate_pose(make_T(rot([0, 1, 0], 40)) @ T_gt, T_gt, src, tgt)
    assert good.success and good.success_rmse and good.rmse_m == pytest.approx(0, abs=1e-9)
    assert not bad.success and bad.rre_deg == pytest.approx(40, abs=1e-6)
    s = M.summarize([good, bad, good])
    assert s["rr"] == pytest.approx(2 / 3)
    assert s["median_rre_deg_all"] == pytest.approx(0, abs=1e-6)
    assert s["mean_rre_deg_successful"] == pytest.approx(0, abs=1e-6)
    assert M.evaluate_pose(T_gt, T_gt).rmse_m is None
