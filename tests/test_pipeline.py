"""The coarse pipeline end to end on the shared real pairs, its events, and its failure modes."""

import json

import numpy as np
import pytest

from gegs import events as E
from gegs import metrics
from gegs.config import RegistrationConfig
from gegs.data.pairs import load_pair
from gegs.errors import ConfigError
from gegs.pipeline import Pipeline, register
from gegs.types import Pair

COLORED = [
    "7scenes_redkitchen_f0008_f0018", "7scenes_redkitchen_f0008_f0057", "7scenes_redkitchen_f0150_f0199",
    "icl_lr1_f0000_f0004_clean", "icl_lr1_f0000_f0004_noisy", "icl_lr1_f0000_f0030_clean_pseudogt",
    "icl_lr1_f0000_f0060_clean_pseudogt", "icl_lr1_f0150_f0210_clean_pseudogt", "open3d_feature_cloud_bin_0_to_1",
]


@pytest.fixture(scope="module")
def pairs_dir(shared_data):
    return shared_data / "pairs"


@pytest.mark.parametrize("name", COLORED)
def test_every_colored_shared_pair_registers_with_the_coarse_stage(pairs_dir, name):
    pair = load_pair(pairs_dir / f"{name}.npz")
    cfg = RegistrationConfig()
    cfg.fine.enabled = False  # the coarse stage alone
    res = register(pair, cfg)
    assert res.iterations == [] and np.allclose(res.transform, res.coarse_transform)
    m = res.metrics
    assert m["rre_deg"] < 15 and m["rte_m"] < 0.3, (name, m)
    assert res.success, res.reason


def test_events_follow_fig2_and_carry_what_viewers_need(pairs_dir):
    pair = load_pair(pairs_dir / "icl_lr1_f0000_f0004_clean.npz")
    seen: list[E.Event] = []
    res = Pipeline(observers=[seen.append]).run(pair, run_id="r1")
    types = [e.type for e in seen]
    assert types[0] == "PairLoaded" and types[-1] == "Finished"
    assert types.index("SuperpointGaussians") < types.index("Correspondences") < types.index("CoarsePose")
    assert all(e.run_id == "r1" for e in seen)
    sg = [e for e in seen if isinstance(e, E.SuperpointGaussians)]
    assert {e.side for e in sg} == {"src", "tgt"}
    for e in sg:
        assert e.covariances.shape == (len(e.means), 3, 3)
        assert np.all(np.linalg.eigvalsh(e.covariances.astype(np.float64)) > 0)  # positive definite
    corr = {e.kind: e for e in seen if isinstance(e, E.Correspondences)}
    assert corr["point"].inlier_mask is not None and corr["point"].inlier_mask.mean() > 0.3
    assert len(corr["superpoint"].src_idx) > 0
    assert [e.method for e in seen if isinstance(e, E.CoarsePose)] == ["lgr", "gaussian"]
    assert seen[-1].result is res
    json.dumps(seen[2].to_json())  # events serialize for the SSE stream


def test_inference_never_reads_ground_truth(pairs_dir):
    pair = load_pair(pairs_dir / "7scenes_redkitchen_f0008_f0057.npz")
    blind = Pair(pair.src, pair.tgt, None, {}, "blind")
    a, b = register(pair), register(blind)
    np.testing.assert_array_equal(a.transform, b.transform)
    assert b.metrics == {} and a.metrics["success"]


def test_a_failing_observer_does_not_fail_the_run(pairs_dir):
    pair = load_pair(pairs_dir / "open3d_feature_cloud_bin_0_to_1.npz")
    seen = []

    def broken(ev):
        raise RuntimeError("viewer crashed")

    res = Pipeline(observers=[broken, seen.append]).run(pair)
    assert res.success and seen[-1].type == "Finished"


def test_no_overlap_ends_unsuccessful_with_a_reason(pairs_dir):
    a = load_pair(pairs_dir / "7scenes_redkitchen_f0008_f0018.npz")
    b = load_pair(pairs_dir / "icl_lr1_f0000_f0004_clean.npz")
    seen = []
    res = Pipeline(observers=[seen.append]).run(Pair(a.src, b.tgt, None, {}, "unrelated"))
    assert not res.success
    assert "may not overlap" in res.reason
    assert seen[-1].type == "Finished"  # a result, not a crash


def test_each_part_of_the_threshold_gate_can_refuse_a_pose(pairs_dir):
    """The earlier rule, kept behind ``estimator.gate = 'thresholds'``."""
    pair = load_pair(pairs_dir / "icl_lr1_f0000_f0004_clean.npz")
    base = {"fine": {"enabled": False}, "matcher_fallback": False}  # one matcher's evidence, judged
    old = {"gate": "thresholds"}
    res = Pipeline(RegistrationConfig.from_dict({**base, "estimator": old})).run(pair)
    assert res.success and res.details["inlier_patches"] >= 28 and res.details["overlap_score"] >= 0.3
    assert res.confidence is None and res.outcome == "registered"
    patches = res.details["inlier_patches"]
    strict = Pipeline(RegistrationConfig.from_dict({**base, "estimator": {**old, "min_inlier_patches": patches + 1}})
                      ).run(pair)
    assert not strict.success and f"lie in {patches} superpoint patch pairs (need {patches + 1})" in strict.reason
    assert strict.outcome == "not registered"
    np.testing.assert_allclose(strict.transform, res.transform)  # the pose is still reported
    strict = Pipeline(RegistrationConfig.from_dict({**base, "estimator": {**old, "min_overlap": 1.0}})).run(pair)
    assert not strict.success and "too little overlap" in strict.reason


def test_coarse_none_uses_the_start_pose_and_bad_matchers_are_refused(pairs_dir, tmp_path):
    pair = load_pair(pairs_dir / "icl_lr1_f0000_f0004_clean.npz")
    cfg = RegistrationConfig(coarse="none")
    res = Pipeline(cfg).run(pair, init=pair.T_gt)  # the fine stage alone, from the given start
    np.testing.assert_allclose(res.coarse_transform, pair.T_gt)
    assert res.metrics["rre_deg"] < 0.05 and res.metrics["rte_m"] < 0.002
    with pytest.raises(ConfigError, match="not one of"):
        Pipeline(RegistrationConfig(matcher="nope"))
    with pytest.raises(ConfigError, match="model.weights.*no such checkpoint"):
        Pipeline(RegistrationConfig.from_dict({"matcher": "learned", "model": {"weights": str(tmp_path / "x.pt")}}))
    with pytest.raises(ConfigError, match="start pose"):
        Pipeline(cfg).run(pair)


def test_event_json_is_strict_json():
    ev = E.CoarsePose(T=np.array([[np.nan, 1.0], [np.inf, 2.0]]), method="lgr", n_inliers=3, inlier_ratio=float("nan"))
    d = json.loads(json.dumps(ev.to_json(), allow_nan=False))  # browsers reject NaN in JSON
    assert d["T"] == [[None, 1.0], [None, 2.0]] and d["inlier_ratio"] is None and d["type"] == "CoarsePose"


def test_gaussian_registration_is_kept_where_it_tightens_the_pose(pairs_dir):
    """Eq. 6-9 refines the estimator's pose on ICL 0->4 (1.1 deg / 3.9 cm -> < 0.2 deg / < 1 cm here);
    the judge keeps it, and the event says so. (The hypothesis ranking's overlap score, the judge before
    issue #10, saturates near 1 and threw this refinement away.)"""
    pair = load_pair(pairs_dir / "icl_lr1_f0000_f0004_clean.npz")
    seen = []
    res = Pipeline(RegistrationConfig.from_dict({"fine": {"enabled": False}}), observers=[seen.append]).run(pair)
    poses = [e for e in seen if e.type == "CoarsePose"]
    assert [p.method for p in poses] == ["lgr", "gaussian"] and poses[0].kept is None and poses[1].kept is True
    gr = res.details["gaussian_registration"]
    assert gr["kept"] and gr["residual"] < gr["residual_seed"]
    seed_err = metrics.rte(poses[0].T, pair.T_gt)
    assert metrics.rte(res.coarse_transform, pair.T_gt) < 0.5 * seed_err
    assert metrics.rre(res.coarse_transform, pair.T_gt) < metrics.rre(poses[0].T, pair.T_gt)


def test_surface_residual_prefers_the_truth_and_sees_a_slide_along_a_plane():
    from gegs.data.synthetic import flat_wall_pair
    from gegs.geometry.se3 import make_T
    from gegs.registration.verify import SurfaceResidual

    pair, _ = flat_wall_pair()
    judge = SurfaceResidual(pair.src.xyz, pair.src.rgb, pair.tgt.xyz, pair.tgt.rgb, tau=0.05)
    n = np.linalg.svd(pair.tgt.xyz - pair.tgt.xyz.mean(0), full_matrices=False)[2][2]  # the wall's normal
    slide = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    slide = 0.03 * slide / np.linalg.norm(slide)
    off = make_T(t=0.01 * n)
    Ts = np.stack([pair.T_gt, off @ pair.T_gt, make_T(t=slide) @ pair.T_gt])
    geo, col = judge(Ts)
    assert geo[0] < geo[1]  # 1 cm off the plane costs geometry
    assert abs(geo[2] - geo[0]) < 0.2 * (geo[1] - geo[0])  # a slide along it hardly does ...
    assert col[2] > 1.2 * col[0]  # ... but its colors no longer agree


def test_thin_learned_evidence_falls_back_to_the_training_free_matcher():
    """Synthetic seed 9000 at 30% overlap: the shipped network's inliers span 14 patch pairs (the gate
    needs 28), FPFH's 33. (Tied to the shipped weights and the network's own Sinkhorn point matching, pinned
    here: with the default descriptor point matching this pair passes the gate. Retraining may move it; then
    pick another from benchmarks/fine_vs_colored_icp.py's set where details.matcher is 'fpfh'.)"""
    from gegs.data.synthetic import make_pair

    pair = make_pair(overlap=0.3, seed=9000)
    sink = {"point_matching": "sinkhorn"}
    old = {"gate": "thresholds"}  # the fallback mechanism, under the rule whose refusal this pair is known for
    res = Pipeline(RegistrationConfig.from_dict({"fine": {"enabled": False}, "model": sink, "estimator": old})
                   ).run(pair)
    assert res.success and res.details["matcher"] == "fpfh"
    # why the learned pose was refused (from too few places, or too few inliers: seen on a 2-core AMD EPYC
    # without AVX-512, at the same commit) depends on float details that differ between machines; that it
    # was refused, and said so, does not
    assert "the learned one: " in res.reason and "the clouds may not overlap" in res.reason
    assert metrics.rre(res.transform, pair.T_gt) < 5 and metrics.rte(res.transform, pair.T_gt) < 0.1
    alone = Pipeline(RegistrationConfig.from_dict({"fine": {"enabled": False}, "matcher_fallback": False,
                                                   "model": sink, "estimator": old})).run(pair)
    assert not alone.success and alone.details["matcher"] == "learned"


def test_stages_are_objects_built_once_and_a_matcher_is_any_object_that_returns_matches(pairs_dir):
    """Issue #24: Pipeline.__init__ builds each stage from its config block; run calls them in Fig. 2's
    order. A user's own matcher (the Matcher contract: ``m(src, tgt) -> Matches``) drops in."""
    from gegs.registration.estimators import Estimator
    from gegs.registration.gate import SuccessGate
    from gegs.registration.gaussian_reg import GaussianRefiner
    from gegs.registration.matching import FPFHMatcher, Matches
    from gegs.registration.superpoints import Superpoints

    cfg = RegistrationConfig.from_dict({"matcher": "fpfh", "fine": {"enabled": False}})
    pipe = Pipeline(cfg)
    assert isinstance(pipe.superpoints, Superpoints) and isinstance(pipe.matcher, FPFHMatcher)
    assert isinstance(pipe.estimator, Estimator) and isinstance(pipe.gate, SuccessGate)
    assert isinstance(pipe.gaussian, GaussianRefiner) and pipe.fine is None

    seen = []

    class Recording:
        name = "recording"

        def __init__(self, inner):
            self.inner = inner

        def __call__(self, src, tgt) -> Matches:
            m = self.inner(src, tgt)
            seen.append(len(m))
            return m

    pipe.matcher = Recording(pipe.matcher)
    pair = load_pair(pairs_dir / "icl_lr1_f0000_f0004_clean.npz")
    res = pipe.run(pair)
    assert len(seen) == 1 and res.details["n_point_matches"] == seen[0] > 0
    assert res.success and res.metrics["rre_deg"] < 15, res.reason
    # Open3D's fields are on the one result type
    assert res.transformation is res.transform and 0 < res.fitness <= 1 and res.inlier_rmse > 0
