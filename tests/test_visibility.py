"""The free-space evidence (issue #21): a pose that puts one scan where the other camera saw empty space is
wrong. The check itself, the scan viewpoints it needs (``PointCloud.sensor``: carried by RGB-D and
synthetic scans and by pair files, unknown for plain clouds), and how the confidence reads it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gegs.config import RegistrationConfig
from gegs.data.pairs import load_pair, save_pair
from gegs.errors import ConfigError, InputError
from gegs.geometry.se3 import apply, make_T
from gegs.pipeline import Pipeline
from gegs.registration.confidence import MODEL_FILE, ConfidenceModel, Evidence
from gegs.registration.visibility import FreeSpace, free_space_violation
from gegs.types import CAMERA_FRAME, Pair, PointCloud


def _wall(seed: int, z: float = 2.0, n: int = 20000) -> np.ndarray:
    """A camera's view of a wall ``z`` m ahead and a floor below it (camera frame: y down, z forward)."""
    rng = np.random.default_rng(seed)
    k = rng.random(n) < 0.6
    xyz = np.empty((n, 3))
    xyz[k] = np.c_[rng.uniform(-1.2, 1.2, k.sum()), rng.uniform(-0.9, 0.6, k.sum()), np.full(k.sum(), z)]
    m = ~k
    xyz[m] = np.c_[rng.uniform(-1.2, 1.2, m.sum()), np.full(m.sum(), 0.6), rng.uniform(0.8, z, m.sum())]
    return xyz


def test_the_true_pose_leaves_the_seen_space_empty_and_a_pose_into_it_does_not():
    src, tgt = _wall(0), _wall(1)  # two samplings of one view: the identity is the truth
    assert free_space_violation(src, tgt, np.eye(4)) < 0.01
    # 0.5 m toward the camera: the source floats in front of the wall the target camera saw
    assert free_space_violation(src, tgt, make_T(t=[0, 0, -0.5])) > 0.5
    # 0.5 m behind the wall: hidden from the target camera, but then the target sits in the source's free space
    assert free_space_violation(src, tgt, make_T(t=[0, 0, 0.5])) > 0.5
    # a small error inside the depth-noise margin is not a violation
    assert free_space_violation(src, tgt, make_T(t=[0.01, 0, 0.02])) < 0.02
    # nothing of either cloud on a ray the other saw: nothing to say
    assert np.isnan(free_space_violation(src, tgt, make_T(t=[30.0, 0, 0])))
    # far behind: the target sees no source point, the source camera sees the target hidden behind its wall
    assert free_space_violation(src, tgt, make_T(t=[0, 0, -10.0])) == 0.0


def test_a_near_miss_at_a_silhouette_edge_is_not_free_space():
    """A box 1 m in front of a wall: shifted 1.2 cm sideways (a correct pose, by any bench's criterion), the
    box's edge points land on rays where the other camera saw the wall behind it. Read ray by ray that is
    free space; within ``reach`` cells of the box's own rays it is not."""
    def view(seed):
        r = np.random.default_rng(seed)
        wall = np.c_[r.uniform(-1, 1, 15000), r.uniform(-1, 1, 15000), np.full(15000, 2.0)]
        box = np.c_[r.uniform(-0.3, 0.3, 8000), r.uniform(-0.3, 0.3, 8000), np.full(8000, 1.0)]
        return np.vstack([wall[(np.abs(wall[:, 0]) > 0.6) | (np.abs(wall[:, 1]) > 0.6)], box])  # its shadow cut

    src, tgt = view(1), view(2)
    T = make_T(t=[0.012, 0, 0])
    ray_by_ray = free_space_violation(src, tgt, T, reach=0)
    assert ray_by_ray > 0.005 and free_space_violation(src, tgt, T) < 0.2 * ray_by_ray
    assert free_space_violation(src, tgt, make_T(t=[0, 0, -0.5])) > 0.5  # a real violation still reads as one


def test_a_sensor_pose_moves_the_camera_with_its_cloud():
    """A cloud given in another frame with its camera pose in that frame reads exactly as in the camera's."""
    src, tgt = _wall(0), _wall(1)
    G = make_T(R=np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0] * [1, 1, 1], t=[3.0, -1.0, 0.5])
    if np.linalg.det(G[:3, :3]) < 0:
        G[:3, 2] *= -1
    T = make_T(t=[0.1, 0.0, -0.4])
    moved = FreeSpace(apply(G, src), tgt, src_sensor=G)  # source given in frame G, its camera at G
    assert moved(T @ np.linalg.inv(G)) == pytest.approx(free_space_violation(src, tgt, T))
    pc = PointCloud(src, sensor=np.eye(4)).transformed(G)
    np.testing.assert_allclose(pc.sensor, G)


def test_rgbd_and_synthetic_scans_carry_their_camera_and_pair_files_keep_it(tmp_path):
    from gegs.data.synthetic import make_pair

    p = make_pair(overlap=0.4, seed=3)
    assert p.meta["frame"] == CAMERA_FRAME
    np.testing.assert_allclose(p.src.sensor, np.eye(4))
    back = load_pair(save_pair(tmp_path / "a.npz", p))
    np.testing.assert_allclose(back.src.sensor, np.eye(4))
    np.testing.assert_allclose(back.tgt.sensor, np.eye(4))
    G = make_T(t=[1.0, 2.0, 3.0])
    other = Pair(PointCloud(p.src.xyz, p.src.rgb, sensor=G), PointCloud(p.tgt.xyz, p.tgt.rgb), p.T_gt, {}, "o")
    back = load_pair(save_pair(tmp_path / "b.npz", other))
    np.testing.assert_allclose(back.src.sensor, G)
    assert back.tgt.sensor is None  # a plain cloud: not known, not made up
    bad = Pair(PointCloud(p.src.xyz), PointCloud(p.tgt.xyz), None, {"sensors": {"src": [[1, 2], [3, 4]]}}, "c")
    with pytest.raises(InputError, match="meta.sensors.src"):
        load_pair(save_pair(tmp_path / "c.npz", bad))


def test_the_pipeline_reads_the_free_space_where_the_clouds_carry_their_viewpoint():
    from gegs.data.demo import demo_pair

    pair = demo_pair()  # two ICL-NUIM frames in their camera frames
    assert pair.src.sensor is not None
    cfg = {"matcher": "fpfh", "fine": {"enabled": False}}
    res = Pipeline(RegistrationConfig.from_dict(cfg)).run(pair)
    ev = Evidence.from_json(res.details["evidence"])
    assert 0.0 <= ev.free_space < 0.05  # the pose is right: little of either scan in the other's free space
    model = ConfidenceModel.load()
    assert res.confidence == pytest.approx(model(ev, "fpfh")[0])
    assert model.family(ev) is model.free_space_models
    plain = Pair(PointCloud(pair.src.xyz, pair.src.rgb), PointCloud(pair.tgt.xyz, pair.tgt.rgb), pair.T_gt, {}, "p")
    r2 = Pipeline(RegistrationConfig.from_dict(cfg)).run(plain)  # clouds from plain files: not known
    assert r2.details["evidence"]["free_space"] is None
    e2 = Evidence.from_json(r2.details["evidence"])
    assert model.family(e2) is model.models and r2.confidence == pytest.approx(model(e2, "fpfh")[0])
    told = Pipeline(RegistrationConfig.from_dict({**cfg, "estimator": {"free_space": "camera"}})).run(plain)
    assert told.details["evidence"]["free_space"] == pytest.approx(ev.free_space)  # the user says: camera frames
    off = Pipeline(RegistrationConfig.from_dict({**cfg, "estimator": {"free_space": "off"}})).run(pair)
    assert off.details["evidence"]["free_space"] is None


def test_the_reason_names_the_free_space_when_it_is_the_strongest_evidence():
    data = json.loads(MODEL_FILE.read_text())
    m = ConfidenceModel(data)
    e = Evidence(200, 0.3, 40, 0.8, 0.6, 0.7, 0.9, 0.0, 0.5, 0.05, 0.01, free_space=0.4)
    p, pro, con = m(e, "learned")
    assert con == "40% of one scan lies in space the other camera saw through"
    q, _, _ = m(Evidence(**{**e.__dict__, "free_space": 0.02}), "learned")
    logit = lambda v: np.log(v / (1 - v))  # noqa: E731
    assert logit(p) < logit(q) - 2  # 40% of a scan in seen-through space costs the pose > 2 nats of log-odds
    # only the free_space_* families may read it; a plain model that does is refused with the reason
    bad = json.loads(json.dumps(data))
    bad["models"] = bad["free_space_models"]
    with pytest.raises(ConfigError, match="models: reads free_space"):
        ConfidenceModel(bad, "x.json")


def test_the_refined_pose_is_judged_with_the_free_space_and_without_a_viewpoint_the_coarse_verdict_stands():
    """The shipped calibration reads the refined pose only where the free space is known
    (``free_space_final_models``: chosen on the select split); clouds without a viewpoint keep the coarse
    pose's verdict, read by the model without the free space."""
    from gegs.data.demo import demo_pair

    model = ConfidenceModel.load()
    assert model.free_space_final_models and not model.final_models
    pair = demo_pair()
    cfg = RegistrationConfig.from_dict({"matcher": "fpfh", "fine": {"iterations": [2, 2, 2]}})
    pipe = Pipeline(cfg)
    seen = pipe.run(pair)
    ev1 = Evidence.from_json(seen.details["evidence_final"])
    assert "coarse_confidence" in seen.details and seen.confidence == pytest.approx(model(ev1, "fpfh", final=True)[0])
    plain = Pair(PointCloud(pair.src.xyz, pair.src.rgb), PointCloud(pair.tgt.xyz, pair.tgt.rgb), None, {}, "p")
    blind = pipe.run(plain)
    ev0 = Evidence.from_json(blind.details["evidence"])
    assert "coarse_confidence" not in blind.details and model.family(ev0) is model.models
    assert blind.confidence == pytest.approx(model(ev0, "fpfh")[0])


def test_a_very_large_scan_is_read_on_a_stride():
    """Bounded work whatever the input: above MAX_POINTS a cloud is read on an even stride (same answer here)."""
    from gegs.registration import visibility

    src, tgt = _wall(0, n=20000), _wall(1, n=20000)
    big = np.repeat(tgt, 40, axis=0)  # 800k points, the same surfaces
    fs = FreeSpace(src, big)
    assert len(fs.tgt) <= visibility.MAX_POINTS
    assert fs(make_T(t=[0, 0, -0.5])) == pytest.approx(free_space_violation(src, tgt, make_T(t=[0, 0, -0.5])), abs=0.02)
