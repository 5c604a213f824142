"""The fine stage (eq. 10-17): SE(3) helpers, virtual cameras, the geometric + photometric terms,
LM refinement from perturbed starts, and its place in the pipeline."""

import numpy as np
import pytest

from gegs.config import RegistrationConfig
from gegs.data.pairs import load_pair
from gegs.geometry.se3 import hat, perturb, se3_exp, so3_exp
from gegs.metrics import rre, rte
from gegs.pipeline import Pipeline
from gegs.registration import fine as F
from gegs.render.cameras import look_at_world_to_cam, overlap_points, overlap_views


def test_se3_exp_matches_matrix_exponential():
    from scipy.linalg import expm

    rng = np.random.default_rng(0)
    for _ in range(5):
        xi = rng.normal(size=6) * 0.7
        X = np.zeros((4, 4))
        X[:3, :3], X[:3, 3] = hat(xi[:3]), xi[3:]
        np.testing.assert_allclose(se3_exp(xi), expm(X), atol=1e-10)
    np.testing.assert_allclose(se3_exp(np.r_[0, 0, 0, 1, 2, 3])[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(se3_exp(np.r_[0.3, 0, 0, 0, 0, 0])[:3, :3], so3_exp([0.3, 0, 0]))


def test_look_at_puts_the_target_on_the_optical_axis():
    eye, target = np.array([1.0, 2.0, -3.0]), np.array([0.2, 0.1, 0.5])
    V = look_at_world_to_cam(eye, target)
    assert np.linalg.det(V[:3, :3]) == pytest.approx(1.0)
    p = V[:3, :3] @ target + V[:3, 3]
    assert p[2] > 0 and abs(p[0]) < 1e-9 and abs(p[1]) < 1e-9
    np.testing.assert_allclose(V[:3, :3] @ eye + V[:3, 3], 0, atol=1e-12)


@pytest.fixture(scope="module")
def icl(shared_data):
    return load_pair(shared_data / "pairs/icl_lr1_f0000_f0004_clean.npz")


def test_views_see_the_overlap(icl):
    x = icl.src.xyz.astype(float) @ icl.T_gt[:3, :3].T + icl.T_gt[:3, 3]
    ov = overlap_points(x, icl.tgt.xyz.astype(float), 0.03)
    v = overlap_views(ov, None, n_views=4, sigma=0.012, max_size=64)
    assert v.viewmats.shape == (4, 4, 4) and v.width == v.height <= 64
    for V, K in zip(v.viewmats, v.Ks):
        cam = ov @ V[:3, :3].T + V[:3, 3]
        assert np.mean(cam[:, 2] > 0) > 0.99
        u = cam[:, :2] / cam[:, 2:] * K[0, 0] + K[0, 2]
        inside = np.all((u >= 0) & (u < v.width), axis=1)
        assert inside.mean() > 0.7  # most of the overlap is in the picture


def test_direct_photometric_gradient_agrees_with_the_rasterizer_backward(icl):
    s = RegistrationConfig().fine
    s = type(s)(**{**s.__dict__, "levels": (0.02,), "iterations": (1,), "color_correction": "none",
                   "photometric": "on", "photo_levels": "all"})
    lv = F.build_levels(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, s)[0]
    T = perturb(icl.T_gt, np.random.default_rng(0), 1.0, 0.02)
    x = lv.src_xyz @ T[:3, :3].T + T[:3, 3]
    ov = overlap_points(x, lv.tgt_xyz, 0.06, lv.tgt_tree)
    views = overlap_views(ov, None, n_views=2, sigma=lv.render_sigma, max_size=64)
    tr = F.target_render(lv, views, s)
    _, _, g, npix = F.photometric_terms(lv, T, views, tr, s)
    ga = F.photometric_gradient_autograd(lv, T, views, tr, s)
    assert npix > 500
    cos = g @ ga / (np.linalg.norm(g) * np.linalg.norm(ga))
    assert cos > 0.9, (g, ga)


@pytest.mark.parametrize("angle,trans", [(2, 0.03), (5, 0.08), (10, 0.15)])
def test_geometric_refinement_converges_on_icl_clean(icl, angle, trans):
    T0 = perturb(icl.T_gt, np.random.default_rng(angle), angle, trans)
    cfg = RegistrationConfig().fine
    res = F.refine(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, T0, cfg)
    assert rre(res.T, icl.T_gt) < 0.05 and rte(res.T, icl.T_gt) < 0.002, (rre(res.T, icl.T_gt), rte(res.T, icl.T_gt))
    assert res.iterations and res.loss_final < res.loss_start


def test_refinement_never_returns_a_worse_start(icl):
    # start at the truth: whatever the steps do, the result is no worse by the loss, and stays close
    res = F.refine(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, icl.T_gt, RegistrationConfig().fine)
    assert rre(res.T, icl.T_gt) < 0.05 and rte(res.T, icl.T_gt) < 0.002


def test_pipeline_runs_the_fine_stage_and_emits_refine_steps(icl):
    seen = []
    res = Pipeline(observers=[seen.append]).run(icl)
    steps = [e for e in seen if e.type == "RefineStep"]
    assert steps and [e.iteration for e in steps] == list(range(1, len(steps) + 1))
    assert len(res.iterations) == len(steps)
    assert res.metrics["rre_deg"] <= res.metrics["coarse"]["rre_deg"]
    assert res.metrics["rre_deg"] < 0.1 and res.metrics["rte_m"] < 0.005
    assert "fine" in res.timings
    # --coarse none: the fine stage alone from a given start
    cfg = RegistrationConfig(coarse="none")
    T0 = perturb(icl.T_gt, np.random.default_rng(3), 4.0, 0.05)
    r2 = Pipeline(cfg).run(icl, init=T0)
    assert rre(r2.transform, icl.T_gt) < 0.05 and np.allclose(r2.coarse_transform, T0)


def test_refine_steps_carry_renders_on_request(icl):
    cfg = RegistrationConfig(coarse="none")
    cfg.fine.photometric = "on"
    cfg.fine.levels, cfg.fine.iterations = (0.04, 0.02), (3, 2)
    cfg.fine.record_renders, cfg.fine.record_size = True, 48
    seen = []
    T0 = perturb(icl.T_gt, np.random.default_rng(11), 3.0, 0.04)
    Pipeline(cfg, observers=[seen.append]).run(icl, init=T0)
    steps = [e for e in seen if e.type == "RefineStep"]
    assert steps and all(e.renders for e in steps)  # every iteration, fixed views
    first, last = steps[0].renders, steps[-1].renders
    assert first.keys() == last.keys()
    src0, tgt0 = next(iter(first.values()))
    src1, tgt1 = next(iter(last.values()))
    assert src0.shape == tgt0.shape == (48, 48, 3)
    assert tgt0.std() > 0.02  # a real picture, not a blank
    np.testing.assert_array_equal(tgt0, tgt1)  # the target does not move
    assert np.abs(src0 - src1).mean() > 1e-4  # the source does
    assert any(e.loss_photo > 0 for e in steps)
    # without the request, no renders travel with the events
    cfg.fine.record_renders = False
    seen.clear()
    Pipeline(cfg, observers=[seen.append]).run(icl, init=T0)
    assert all(e.renders is None for e in seen if e.type == "RefineStep")


def test_adam_solver_also_converges_but_takes_more_steps(icl):
    T0 = perturb(icl.T_gt, np.random.default_rng(7), 3.0, 0.04)
    runs = {}
    for solver in ("lm", "adam"):
        cfg = RegistrationConfig.from_dict({"coarse": "none", "fine": {"solver": solver, "levels": [0.04, 0.02],
                                                                       "iterations": [8, 6]}})
        r = Pipeline(cfg).run(icl, init=T0)
        runs[solver] = r
        assert rre(r.transform, icl.T_gt) < 0.1 and rte(r.transform, icl.T_gt) < 0.003, solver
    assert len(runs["adam"].iterations) > len(runs["lm"].iterations)


def test_flat_wall_needs_color_and_auto_turns_it_on():
    from gegs.data.synthetic import flat_wall_pair

    pair, T0 = flat_wall_pair(1, n_points=20_000)
    errs = {}
    for mode in ("off", "auto"):
        # the rendering term alone (the colored-ICP polish also sees color, and would blur the point)
        cfg = RegistrationConfig.from_dict({"coarse": "none", "fine": {"photometric": mode, "polish": "none"}})
        r = Pipeline(cfg).run(pair, init=T0)
        errs[mode] = (rre(r.transform, pair.T_gt), rte(r.transform, pair.T_gt))
        assert r.details["fine"]["photometric"] == (mode == "auto")
    assert errs["off"][1] > 0.05  # geometry alone cannot see the slide along the wall
    assert errs["auto"][0] < 0.3 and errs["auto"][1] < 0.005, errs  # color does


def test_colored_icp_polish_is_kept_where_it_tightens_and_refused_where_it_pulls_away(shared_data):
    """7-Scenes 8->18: point-to-plane alone ends ~0.1 deg / 0.4-0.6 cm off (at 1 cm it follows the depth
    noise); the colored-ICP polish reaches < 0.05 deg / 0.35 cm and the judge keeps it. 150->199 (36-47% overlap):
    from the fine stage's pose colored ICP pulls the rotation away (1.7 -> 3.1 deg measured); the
    judge sees its point-to-plane fit loosen and keeps the start."""
    from gegs.registration.polish import colored_icp_polish

    cfg = RegistrationConfig.from_dict({"fine": {"polish": "none"}})
    for name, should_keep in (("7scenes_redkitchen_f0008_f0018", True), ("7scenes_redkitchen_f0150_f0199", False)):
        pair = load_pair(shared_data / f"pairs/{name}.npz")
        T = Pipeline(cfg).run(pair).transform
        po = colored_icp_polish(pair.src.xyz, pair.src.rgb, pair.tgt.xyz, pair.tgt.rgb, T)
        better = rte(po.T_candidate, pair.T_gt) < rte(T, pair.T_gt)
        assert better == should_keep and po.kept == should_keep, (name, po)
        np.testing.assert_allclose(po.T, po.T_candidate if should_keep else T)
        if should_keep:
            assert rre(po.T, pair.T_gt) < 0.05 and rte(po.T, pair.T_gt) < 0.0035
        else:
            assert "not kept" in po.reason and po.residual > po.residual_start


def test_pipeline_reports_the_polish_and_skips_it_without_color(icl):
    res = Pipeline(RegistrationConfig()).run(icl)
    po = res.details["fine"]["polish"]
    assert set(po) >= {"kept", "residual", "color_residual", "seconds"}
    grey = type(icl)(type(icl.src)(icl.src.xyz, None, "s"), type(icl.tgt)(icl.tgt.xyz, None, "t"), icl.T_gt, {}, "grey")
    res = Pipeline(RegistrationConfig()).run(grey)
    assert res.success and "polish" not in res.details["fine"]


def test_photometric_gradient_magnitudes_against_finite_differences(icl):
    """d L_photo / d xi at three poses, masks and weights held fixed: the rasterizer's backward against
    central differences of the same loss (direction and size), and the direct-alignment Jacobian's
    direction. Measured at these 64 px views: backward / FD size 0.87-0.95, direct / FD 0.62-0.91; at
    256 px 0.97-0.99 and 0.86-0.88: pixel size explains the backward's gap, not the direct Jacobian's
    ~13% shortfall (a Gauss-Newton step 1.15x too long, up to 1.6x at coarse views: issue #10's lead)."""
    import torch

    s = RegistrationConfig().fine
    s = type(s)(**{**s.__dict__, "levels": (0.02,), "iterations": (1,), "color_correction": "none",
                   "photometric": "on", "photo_levels": "all"})
    lv = F.build_levels(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, s)[0]
    for seed in range(3):
        T = perturb(icl.T_gt, np.random.default_rng(seed), 1.0, 0.02)
        ov = overlap_points(lv.src_xyz @ T[:3, :3].T + T[:3, 3], lv.tgt_xyz, 0.06, lv.tgt_tree)
        views = overlap_views(ov, None, n_views=2, sigma=lv.render_sigma, max_size=64)
        tr = F.target_render(lv, views, s)
        omega = F._photo_weights(lv, T, views, tr, s)

        def loss(xi, T=T, views=views, tr=tr, omega=omega):
            twist = F._twist_matrix(torch.tensor(xi, dtype=torch.float64))
            with torch.no_grad():
                Tt = torch.linalg.matrix_exp(twist) @ torch.from_numpy(T)
                return float(F._photo_loss_torch(lv, Tt, views, tr[0], omega, s))

        fd = np.array([(loss(3e-4 * e) - loss(-3e-4 * e)) / 6e-4 for e in np.eye(6)])
        ga = F.photometric_gradient_autograd(lv, T, views, tr, s)
        g = F.photometric_terms(lv, T, views, tr, s)[2]
        cos = lambda a, b: float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))  # noqa: E731
        assert cos(ga, fd) > 0.99 and 0.8 < np.linalg.norm(ga) / np.linalg.norm(fd) < 1.1, (seed, ga, fd)
        assert cos(g, fd) > 0.9 and 0.5 < np.linalg.norm(g) / np.linalg.norm(fd) < 1.1, (seed, g, fd)


@pytest.mark.parametrize("jacobian", ["flow", "render"])
def test_photometric_refinement_converges_with_either_jacobian(icl, jacobian):
    import dataclasses

    T0 = perturb(icl.T_gt, np.random.default_rng(4), 4, 0.08)
    cfg = dataclasses.replace(RegistrationConfig().fine, photometric="on", polish="none", photo_jacobian=jacobian)
    res = F.refine(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, T0, cfg)
    assert rre(res.T, icl.T_gt) < 0.05 and rte(res.T, icl.T_gt) < 0.002, (rre(res.T, icl.T_gt), rte(res.T, icl.T_gt))
    assert any(it.loss_photo > 0 for it in res.iterations)


def test_render_jacobian_steps_point_where_finite_difference_gauss_newton_points(icl):
    """Photometric-only Gauss-Newton steps at the default view sizes (4 views, up to 96 px; the 2 cm level)
    against the step from a central-difference Jacobian of the same residuals (weights, mask and exposure
    fit held fixed; h = 1e-3): the exact render Jacobian (``photo_jacobian='render'``) points within a few
    degrees of it and is closer in length than the direct-alignment flow model. Measured (issue #23): render
    cos 0.986-0.999, length 1.07-1.17 x; flow cos 0.36-0.80, length 1.27-1.75 x. The render Jacobian's
    remaining excess length is the hard 3-sigma / 1/255 cut-offs: finite differences see Gaussians crossing
    them (a jump each), an analytic derivative of a fixed set of contributors cannot."""
    import dataclasses

    from gegs.registration.fine.color_correction import exposure
    from gegs.registration.fine.render import _render

    base = RegistrationConfig().fine
    s = dataclasses.replace(base, levels=(0.02,), iterations=(1,), photometric="on", photo_levels="all")
    lv = F.build_levels(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, s)[0]
    for seed in range(3):
        T = perturb(icl.T_gt, np.random.default_rng(seed), 1.0, 0.02)
        ov = overlap_points(lv.src_xyz @ T[:3, :3].T + T[:3, 3], lv.tgt_xyz, 0.06, lv.tgt_tree)
        views = overlap_views(ov, None, n_views=base.n_views, sigma=lv.render_sigma, max_size=base.max_image)
        tr = F.target_render(lv, views, s)
        I_s, A_s, D_s = _render(lv.gs_src, T, views, s.device, True)
        omega = np.exp(-s.gamma_d * np.abs(D_s - tr[2]) / lv.voxel) * ((A_s > 0.5) & (tr[1] > 0.5) & (D_s > 0) & (tr[2] > 0))
        a, b = exposure(I_s, tr[0], omega, s.color_correction)
        keep = omega > 1e-3

        def res(xi, T=T, views=views, tr=tr, a=a, b=b, keep=keep):
            img = _render(lv.gs_src, se3_exp(xi) @ T, views, s.device, True)[0]
            return ((img * a[:, None, None, :] + b[:, None, None, :] - tr[0]) / s.sigma_photo)[keep].reshape(-1)

        w = np.repeat(omega[keep], 3)
        J = np.stack([(res(1e-3 * e) - res(-1e-3 * e)) / 2e-3 for e in np.eye(6)], 1)
        ref = -np.linalg.solve((J * w[:, None]).T @ J, J.T @ (w * res(np.zeros(6))))
        got = {}
        for jac in ("render", "flow"):
            _, H, g, _ = F.photometric_terms(lv, T, views, tr, dataclasses.replace(s, photo_jacobian=jac))
            st = -np.linalg.solve(H, g)
            got[jac] = (st @ ref / np.linalg.norm(st) / np.linalg.norm(ref), np.linalg.norm(st) / np.linalg.norm(ref))
        assert got["render"][0] > 0.98 and 0.9 < got["render"][1] < 1.3, (seed, got)
        assert got["render"][0] > got["flow"][0] and abs(got["render"][1] - 1) < abs(got["flow"][1] - 1), (seed, got)


def test_exposure_correction_beats_the_literal_loss_under_a_gain_and_offset():
    """The flat wall (only color constrains the slide) with the source's exposure changed per channel
    (gain 1.3 / 0.8 / 1.1, offset +0.05 / -0.03 / 0): the affine correction of eq. 10 ends closer than the
    literal loss (measured 0.03 deg / 0.11 cm vs 0.13 deg / 0.17 cm)."""
    from gegs.data.synthetic import flat_wall_pair
    from gegs.types import Pair, PointCloud

    pair, T0 = flat_wall_pair(1, n_points=20_000)
    rgb = np.clip(pair.src.rgb * np.array([1.3, 0.8, 1.1]) + np.array([0.05, -0.03, 0.0]), 0, 1).astype(np.float32)
    exposed = Pair(PointCloud(pair.src.xyz, rgb, "src"), pair.tgt, pair.T_gt, {}, "exposed")
    err = {}
    for cc in ("affine", "none"):
        cfg = RegistrationConfig.from_dict({"coarse": "none",
                                            "fine": {"photometric": "on", "polish": "none", "color_correction": cc}})
        r = Pipeline(cfg).run(exposed, init=T0)
        err[cc] = (rre(r.transform, pair.T_gt), rte(r.transform, pair.T_gt))
    assert err["affine"][0] < 0.5 * err["none"][0] and err["affine"][1] < err["none"][1], err
    assert err["affine"][1] < 0.003, err


@pytest.mark.slow  # > 30 s: make test-slow (CI runs it)
def test_adam_through_the_rasterizer_moves_the_flat_wall_by_color():
    """The paper's solver (A.1): Adam on the twist through the rasterizer's backward, photometric term on.
    On the flat wall (geometry leaves the slide free) it must move the pose by color, and the last,
    geometry-only level must not walk it off again along the slide (Adam's steps are confined to the
    directions a level constrains: solvers.constrained_directions). Measured 2.0 deg / 7.2 cm -> 0.011
    deg / 0.13 mm in 208 steps (9 s; without the confinement 0.88 deg / 1.0 cm; LM: 0.04 deg / 0.10 cm in
    23 iterations, 1.6 s)."""
    from gegs.data.synthetic import flat_wall_pair

    pair, T0 = flat_wall_pair(1, n_points=20_000)
    cfg = RegistrationConfig.from_dict({"coarse": "none", "fine": {"photometric": "on", "polish": "none",
                                                                   "solver": "adam"}})
    r = Pipeline(cfg).run(pair, init=T0)
    assert r.details["fine"]["photometric"]
    assert rte(r.transform, pair.T_gt) < rte(T0, pair.T_gt) / 3
    assert rre(r.transform, pair.T_gt) < rre(T0, pair.T_gt) / 3
    assert rre(r.transform, pair.T_gt) < 0.1 and rte(r.transform, pair.T_gt) < 0.002


def test_adam_steps_only_along_the_directions_a_level_constrains():
    """A plane's point-to-plane Hessian constrains 3 of 6 directions (the normal's translation, the two
    tilts): the projector keeps exactly those, and is None for a full-rank Hessian."""
    from gegs.registration.fine.solvers import constrained_directions

    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(-1, 1, (500, 2)), np.full(500, 2.0)]  # the plane z = 2
    n = np.array([0.0, 0.0, 1.0])
    J = np.c_[np.cross(xyz, n), np.tile(n, (500, 1))]  # d n.(exp(xi) p) / d(omega, v) = (p x n, n)
    P = constrained_directions(J.T @ J, xyz, np.eye(4), 1e-4)
    assert P is not None and np.isclose(np.trace(P), 3.0)
    slide = np.array([0, 0, 0, 1.0, 0, 0])  # translation along the plane: free
    push = np.array([0, 0, 0, 0, 0, 1.0])  # along the normal: constrained
    assert np.allclose(P @ slide, 0, atol=1e-9) and np.allclose(P @ push, push, atol=1e-9)
    full = np.diag([1.0, 2, 3, 4, 5, 6])
    assert constrained_directions(full, xyz, np.eye(4), 1e-4) is None


def test_opacity_normalized_color_removes_most_of_the_photometric_bias_at_the_exact_pose(icl):
    """At the exact ground truth the photo-only Gauss-Newton step should be ~0. With the render's
    premultiplied color the source's coverage edge (dark where the source cloud ends, not where the
    target's does) pulls it 0.61 cm on ICL-NUIM 0->4 (96 px); divided by opacity 0.25 cm
    (``benchmarks/photo_bias.py``). Fails if ``photo_color`` stops reaching the renders."""
    import dataclasses

    base = dataclasses.replace(RegistrationConfig().fine, levels=(0.02,), iterations=(1,), photometric="on",
                               photo_levels="all", superpoints_first=False)
    lv = F.build_levels(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, base)[0]
    T = icl.T_gt
    ov = overlap_points(lv.src_xyz @ T[:3, :3].T + T[:3, 3], lv.tgt_xyz, 3 * lv.voxel, lv.tgt_tree)
    views = overlap_views(ov, lv.tgt_normals[lv.tgt_tree.query(ov, k=1)[1]], n_views=4, sigma=lv.render_sigma,
                          max_size=96)
    steps = {}
    for color in ("premultiplied", "normalized"):
        s = dataclasses.replace(base, photo_color=color)
        _, H, g, n = F.photometric_terms(lv, T, views, F.target_render(lv, views, s), s)
        assert n > 1000
        steps[color] = float(np.linalg.norm(np.linalg.solve(H, g)[3:]))
    assert steps["normalized"] < 0.6 * steps["premultiplied"], steps
    assert steps["normalized"] < 0.004, steps


def test_photometric_normal_equations_kernel_matches_the_numpy_form(icl):
    """The numba pass over the pixels (H and g of eq. 10's Jacobian) equals the whole-array numpy form,
    borders (one-sided gradients), several views and per-view exposure gains included."""
    from gegs.registration.fine._photo_kernel import (
        photometric_normal_equations,
        photometric_normal_equations_numpy,
    )

    s = RegistrationConfig().fine
    s = type(s)(**{**s.__dict__, "levels": (0.02,), "iterations": (1,), "photometric": "on", "photo_levels": "all"})
    lv = F.build_levels(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, s)[0]
    T = perturb(icl.T_gt, np.random.default_rng(1), 1.0, 0.02)
    ov = overlap_points(lv.src_xyz @ T[:3, :3].T + T[:3, 3], lv.tgt_xyz, 0.06, lv.tgt_tree)
    views = overlap_views(ov, None, n_views=3, sigma=lv.render_sigma, max_size=48)
    I_s, A_s, D_s = F._render(lv.gs_src, T, views, "cpu", True)
    I_t, A_t, D_t = F.target_render(lv, views, s)
    omega = np.exp(-np.abs(D_s - D_t) / 0.02) * (A_s > 0.5) * (A_t > 0.5) * (D_s > 0) * (D_t > 0)
    omega[:, 0, :] = omega[:, -1, :] = 1.0  # border rows and columns count (their gradient is one-sided)
    omega[:, :, 0] = omega[:, :, -1] = 1.0
    D_s = np.where(D_s > 0, D_s, 1.0)
    a = 1.0 + 0.1 * np.arange(9, dtype=float).reshape(3, 3)
    r = (I_s * a[:, None, None] - I_t) / 0.05
    Hk, gk = photometric_normal_equations(I_s, D_s, omega, r, views.Ks, views.viewmats, a, 0.05)
    Hn, gn = photometric_normal_equations_numpy(I_s.astype(float), D_s.astype(float), omega, r, views.Ks,
                                                views.viewmats, a, 0.05)
    assert np.abs(gn).max() > 0 and np.allclose(Hk, Hk.T)
    np.testing.assert_allclose(Hk, Hn, rtol=1e-6, atol=1e-9 * np.abs(Hn).max())
    np.testing.assert_allclose(gk, gn, rtol=1e-6, atol=1e-9 * np.abs(gn).max())


def test_source_gaussians_without_a_target_counterpart_are_not_rendered(icl):
    """``_near_target`` drops exactly the source Gaussians farther than the margin from every target
    point at the level's pose (a planted far cluster), keeps every one near it, and falls back to the
    whole set when too few would remain."""
    s = RegistrationConfig().fine
    s = type(s)(**{**s.__dict__, "levels": (0.04,), "iterations": (1,), "photometric": "on", "photo_levels": "all",
                   "superpoints_first": False})
    lv = F.build_levels(icl.src.xyz, icl.src.rgb, icl.tgt.xyz, icl.tgt.rgb, s)[0]
    means, covs, cols, ops = lv.gs_src
    far = means[:40] + np.float32([0.0, 0.0, 5.0])  # 5 m behind the camera's scene: no target near
    lv = F.Level(**{**lv.__dict__, "gs_src": (np.concatenate([means, far]), np.concatenate([covs, covs[:40]]),
                                              np.concatenate([cols, cols[:40]]), np.concatenate([ops, ops[:40]]))})
    kept = F._near_target(lv, icl.T_gt, 6 * lv.voxel)
    d = lv.tgt_tree.query(np.asarray(kept[0], float) @ icl.T_gt[:3, :3].T + icl.T_gt[:3, 3])[0]
    assert len(kept[0]) <= len(means) and d.max() <= 6 * lv.voxel + 1e-6
    assert not np.isin(far[:, 2], kept[0][:, 2]).all()  # the planted cluster is gone
    near = lv.tgt_tree.query(means.astype(float) @ icl.T_gt[:3, :3].T + icl.T_gt[:3, 3])[0] <= 6 * lv.voxel
    assert len(kept[0]) == int(near.sum())
    assert all(len(a) == len(kept[0]) for a in kept)
    assert F._near_target(lv, icl.T_gt, 1e-9)[0].shape == lv.gs_src[0].shape  # fewer than 50 left: all kept
