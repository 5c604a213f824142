"""The calibrated confidence (issue #21): its evidence, its model, the shipped calibration and how the
pipeline uses it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from gegs.config import RegistrationConfig
from gegs.errors import ConfigError
from gegs.geometry.se3 import make_T
from gegs.pipeline import Pipeline
from gegs.registration.confidence import (
    MODEL_FILE,
    ConfidenceModel,
    Evidence,
    fit_logistic,
    gather,
)
from gegs.registration.estimators import Estimate, runner_up

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def test_logistic_fit_separates_and_is_calibrated_on_data_drawn_from_a_logistic_model():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 3))
    p_true = 1 / (1 + np.exp(-(0.5 + 2.0 * X[:, 0] - 1.0 * X[:, 1])))
    y = (rng.random(4000) < p_true).astype(float)
    m = fit_logistic(X, y, ["a", "b", "c"], l2=1e-3)
    p = np.array([m({"a": x[0], "b": x[1], "c": x[2]}) for x in X])
    from success_gate import ece

    assert ece(p, y) < 0.03
    assert m.coef[0] > 1.5 * abs(m.coef[2]) and m.coef[1] < 0  # the irrelevant feature gets ~0
    assert np.corrcoef(p, p_true)[0, 1] > 0.98


def test_runner_up_is_near_one_for_two_equally_good_poses_and_zero_for_one():
    P = np.random.default_rng(1).uniform(-1, 1, (200, 3))
    best = np.eye(4)
    near = make_T(t=[0.01, 0, 0])  # the same pose, 1 cm away: not a different one
    slid = make_T(t=[1.0, 0, 0])  # a slide by a cabinet width: a different pose
    Ts = np.stack([best, near, slid])
    assert runner_up(Ts, np.array([1.0, 0.99, 0.98]), best, 1.0, P) == pytest.approx(0.98)
    assert runner_up(Ts[:2], np.array([1.0, 0.99]), best, 1.0, P) == 0.0
    assert runner_up(Ts, np.array([1.0, 0.99, 0.1]), best, 1.0, P) == pytest.approx(0.1)


def _cloud(seed=0, n=24000):
    """A box corner (floor and two walls), 2.5 cm apart, in metres."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 2, (n, 2))
    k = rng.integers(0, 3, n)
    xyz = np.zeros((n, 3))
    xyz[k == 0] = np.c_[u[k == 0], np.zeros((k == 0).sum())]
    xyz[k == 1] = np.c_[u[k == 1, 0], np.zeros((k == 1).sum()), u[k == 1, 1]]
    xyz[k == 2] = np.c_[np.zeros((k == 2).sum()), u[k == 2]]
    return xyz


class _M:  # the fields of Matches that gather reads
    def __init__(self, src_xyz, scores, group):
        self.src_xyz, self.scores, self.group = src_xyz, scores, group


def test_evidence_reads_a_tight_surface_at_the_right_pose_and_a_loose_one_off_it():
    tgt = _cloud(0)
    src = _cloud(1)  # another sampling of the same surfaces: identity is the true pose
    m = _M(src[:300], np.full(300, 0.5), np.arange(300) // 10)

    def ev(T):
        est = Estimate(T, np.ones(300, bool), 300, 1.0, "lgr", 1, overlap=0.9, runner_up=0.2)
        return gather(est, m, 30, src, tgt, 0.025)

    right, off = ev(np.eye(4)), ev(make_T(t=[0.05, 0.05, 0.05]))
    assert right.near1 > 0.8 and right.near3 > 0.95 and right.spacing >= 0.025
    assert off.near1 < 0.5 * right.near1  # 5 cm off: the surface no longer sits within one spacing
    f = right.features()
    assert set(f) >= {"log_inliers", "inlier_ratio", "log_patches", "tight", "runner_up", "near1", "near3"}
    assert f["tight"] == pytest.approx(right.near1 / right.near3)
    assert 0.3 < right.spread < 1.0  # the inliers span the corner (second axis), in metres


def test_a_model_file_that_is_wrong_says_what_is_wrong(tmp_path):
    good = json.loads(MODEL_FILE.read_text())
    bad = json.loads(json.dumps(good))
    m = next(iter(bad["models"].values()))
    m["features"][0] = "shoe_size"
    (tmp_path / "a.json").write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match="unknown feature 'shoe_size'"):
        ConfidenceModel.load(tmp_path / "a.json")
    (tmp_path / "b.json").write_text("{not json")
    with pytest.raises(ConfigError, match="estimator.confidence_model.*not a readable JSON"):
        ConfidenceModel.load(tmp_path / "b.json")
    with pytest.raises(ConfigError, match="no such calibration file"):
        Pipeline(RegistrationConfig.from_dict({"estimator": {"confidence_model": str(tmp_path / "none.json")}}))


def test_the_shipped_calibration_and_the_config_defaults_agree():
    """The config's thresholds are the ones the calibration chose (written twice, so they are checked)."""
    model = ConfidenceModel.load()
    e = RegistrationConfig().estimator
    assert e.gate == "confidence"
    assert e.min_confidence == pytest.approx(model.threshold)
    assert e.fine_min_confidence == pytest.approx(model.rule_out)
    assert {"fpfh", "learned"} <= set(model.models)
    prov = model.provenance
    assert prov["by"].startswith("benchmarks/success_gate.py") and prov["counts"]["learned"]["no_overlap"] > 0


def _demo():
    from gegs.data.demo import demo_pair

    return demo_pair()


def test_the_pipeline_s_confidence_is_the_model_on_its_evidence_and_decides_success_and_the_fine_stage():
    pair = _demo()
    cfg = RegistrationConfig.from_dict({"fine": {"enabled": False}, "matcher": "fpfh"})
    res = Pipeline(cfg).run(pair)  # fine stage off: the coarse pose's confidence
    model = ConfidenceModel.load()
    p, _, _ = model(Evidence.from_json(res.details["evidence"]), "fpfh")
    assert res.confidence == pytest.approx(p)
    assert res.success == (p >= cfg.estimator.min_confidence) and res.outcome == "registered" and p > 0.9
    # nothing trusted, nothing ruled out: "uncertain", and the fine stage still refines the pose
    unsure = Pipeline(RegistrationConfig.from_dict({"matcher": "fpfh", "fine": {"iterations": [2, 2, 2]},
                                                    "estimator": {"min_confidence": 1.0,
                                                                  "fine_min_confidence": 0.0}})).run(pair)
    assert not unsure.success and unsure.outcome == "uncertain" and unsure.iterations
    assert "registered from confidence 1.00" in unsure.reason
    ruled_out = Pipeline(RegistrationConfig.from_dict({"matcher": "fpfh", "fine": {"iterations": [2, 2, 2]},
                                                       "estimator": {"min_confidence": 1.0,
                                                                     "fine_min_confidence": 1.0}})).run(pair)
    assert ruled_out.outcome == "not registered" and not ruled_out.iterations
    old = Pipeline(RegistrationConfig.from_dict({"fine": {"enabled": False}, "matcher": "fpfh",
                                                 "estimator": {"gate": "thresholds"}})).run(pair)
    assert old.confidence is None and old.success and "evidence" in old.details


def test_a_job_s_outcome_carries_the_label_and_the_confidence_and_reads_older_job_files():
    from app.jobs.record import Job

    def job(result, config=None):
        return Job("j", "p", config or {}, status="done", result=result).outcome()

    assert job({"success": True, "outcome": "registered", "confidence": 0.97, "reason": "r"}) == {
        "label": "registered", "reason": "r", "confidence": 0.97}
    unsure = job({"success": False, "outcome": "uncertain", "confidence": 0.4, "reason": "few inliers"})
    assert unsure["label"] == "uncertain" and "fine stage skipped" not in unsure["reason"]
    refused = job({"success": False, "outcome": "not registered", "confidence": 0.01, "reason": "x"})
    assert refused["label"] == "not registered" and "fine stage skipped" in refused["reason"]
    old = job({"success": False, "reason": "too few inliers"})  # a job file from before the confidence
    assert old == {"label": "not registered", "confidence": None,
                   "reason": "too few inliers; fine stage skipped: the coarse stage found no trustworthy pose"}
    assert job({"success": True, "outcome": "<script>", "confidence": "high"})["label"] == "registered"


def test_a_refinement_that_slides_the_coarse_inliers_away_is_not_kept():
    """The fine stage may not leave the pose the matches support (7-Scenes 300 -> 400: a 5 cm coarse pose
    slid to 49 cm with a lower fine-stage loss); a refinement of a few centimetres is kept."""
    from types import SimpleNamespace

    from gegs.pipeline import RegistrationResult

    pipe = Pipeline(RegistrationConfig.from_dict({"matcher": "fpfh", "fine": {"enabled": False}}))
    P = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    c = SimpleNamespace(estimate=Estimate(np.eye(4), np.ones(50, bool), 50, 1.0, "lgr", 1),
                        matches=SimpleNamespace(src_xyz=P))
    for t, kept in ((0.03, True), (0.4, False)):
        res = RegistrationResult(make_T(t=[t, 0, 0]), np.eye(4), True, "", 50, 1.0, "lgr")
        pipe._keep_the_matches(res, c)
        assert res.details["fine"]["inliers_moved_m"] == pytest.approx(t)
        np.testing.assert_allclose(res.transform, make_T(t=[t, 0, 0]) if kept else np.eye(4))
        assert ("kept_coarse" in res.details["fine"]) is not kept


def test_a_job_read_back_from_disk_is_listed_with_its_verdict(tmp_path):
    """After a restart the job list has no results in memory (they are read lazily): its badges must still
    say what each job ended as, also for job files written before the summary was kept."""
    import shutil

    from app.jobs.record import Job
    from app.jobs.store import JobStore

    store = JobStore(tmp_path)
    job = store.create("p", {})
    job.status, job.result = "done", {"success": True, "outcome": "registered", "confidence": 0.93, "reason": "r",
                                      "transform": np.eye(4).tolist()}
    store.save(job)
    old = store.create("p", {})
    old.status, old.result = "done", {"success": True, "reason": "old"}
    store.save(old)
    meta = json.loads((store.dir(old.id) / "job.json").read_text())
    meta.pop("summary")  # a job file from before the summary
    (store.dir(old.id) / "job.json").write_text(json.dumps(meta))
    again = JobStore(tmp_path)
    listed = {j.id: j.outcome() for j in again.list()}
    assert listed[job.id] == {"label": "registered", "reason": "r", "confidence": 0.93}
    assert listed[old.id]["label"] == "registered"
    assert Job.from_json({**meta, "summary": None}).outcome()["label"] == "not registered"  # no verdict known
    shutil.rmtree(tmp_path)


def test_the_refined_pose_is_judged_by_its_own_model_when_the_calibration_has_one(tmp_path):
    """The fine stage's pose is read again (``details.evidence_final``: its inliers, surface and colors);
    a calibration with ``final_models`` makes that the result's confidence, and one whose final model
    refuses everything turns a registered coarse pose into a refused one (the coarse confidence kept in
    the details). The fit on rows collected with the fine stage writes such a model."""
    import success_gate as sg

    pair = _demo()
    res = Pipeline(RegistrationConfig.from_dict({"matcher": "fpfh", "fine": {"iterations": [2, 2, 2]}})).run(pair)
    ev0, ev1 = Evidence.from_json(res.details["evidence"]), Evidence.from_json(res.details["evidence_final"])
    assert ev1.near1 >= ev0.near1 and ev1.n_inliers > 50  # refined, the source sits at least as tightly
    shipped = ConfidenceModel.load()
    if shipped.family(ev1, final=True) is not None:  # it reads the refined pose: the confidence is that model's
        assert res.confidence == pytest.approx(shipped(ev1, "fpfh", final=True)[0]) and "coarse_confidence" in res.details
    else:  # the coarse pose's confidence stands
        assert res.confidence == pytest.approx(shipped(ev0, "fpfh")[0]) and "coarse_confidence" not in res.details
    data = shipped.to_json()
    def refusing(family):
        return {m: {**v, "coef": [0.0] * len(v["coef"]), "intercept": -20.0} for m, v in data[family].items()}

    path = tmp_path / "final.json"  # both refined-pose families refuse (the demo's clouds carry their viewpoint)
    path.write_text(json.dumps({**data, "final_models": refusing("models"),
                                "free_space_final_models": refusing(next(f for f in ("free_space_models", "models")
                                                                         if f in data))}))
    r2 = Pipeline(RegistrationConfig.from_dict({"matcher": "fpfh", "fine": {"iterations": [2, 2, 2]},
                                                "estimator": {"confidence_model": str(path)}})).run(pair)
    assert r2.details["coarse_confidence"] > 0.9 and r2.confidence < 1e-6
    assert not r2.success and r2.outcome == "not registered" and "after refinement" in r2.reason
    # a fit on rows with the refined pose's evidence: the final model, its threshold on the final confidence
    rng = np.random.default_rng(0)
    rows = []
    for k in range(80):
        good = k % 2 == 0
        e = {**res.details["evidence"], "near1": float(rng.uniform(0.3, 0.6))}
        f = {**res.details["evidence_final"], "near1": float(rng.uniform(0.7, 0.95) if good else rng.uniform(0.1, 0.4))}
        rows.append({"matcher": "fpfh", "bin": ">=30%", "group": "t", "evidence": e, "evidence_final": f,
                     "correct": good, "correct_final": good, "correct_rmse": good, "correct_rmse_final": good})
    model = sg.fit(rows, "test")
    assert "fpfh" in model.final_models and "refined" in sg.report(rows, model)
    p = sg.predict(model, rows, final=True)
    good = np.array([r["correct_final"] for r in rows])
    assert p[good].min() > p[~good].max()  # the final evidence separates them; the coarse one here cannot
