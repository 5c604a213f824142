"""The coarse pipeline end to end on the shared real pairs, its events, and its failure modes."""

import json

import numpy as np
import pytest

from gegs import events as E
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


def test_each_part_of_the_success_gate_can_refuse_a_pose(pairs_dir):
    pair = load_pair(pairs_dir / "icl_lr1_f0000_f0004_clean.npz")
    base = {"fine": {"enabled": False}}
    res = Pipeline(RegistrationConfig.from_dict(base)).run(pair)
    assert res.success and res.details["inlier_patches"] >= 28 and res.details["overlap_score"] >= 0.3
    patches = res.details["inlier_patches"]
    strict = Pipeline(RegistrationConfig.from_dict({**base, "estimator": {"min_inlier_patches": patches + 1}})).run(pair)
    assert not strict.success and f"lie in {patches} superpoint patch pairs (need {patches + 1})" in strict.reason
    np.testing.assert_allclose(strict.transform, res.transform)  # the pose is still reported
    strict = Pipeline(RegistrationConfig.from_dict({**base, "estimator": {"min_overlap": 1.0}})).run(pair)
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
