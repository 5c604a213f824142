"""Manual alignment and run comparison over real HTTP (issue #25): a job with a start pose (``init``,
``parent``), the rigid fit of picked pairs (``POST /api/pairs/{id}/fit``), the scene's manual pose
(``/api/jobs/{id}/scene/manual``), and two runs of one pair side by side (``/api/jobs/{id}/compare``,
``POST .../scene/compare``); and every route's answer to bad input: a 4xx JSON error naming the field."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from conftest import wait_done

from app.jobs import Job
from app.scene.manual import fit_pairs
from gegs.data.pairs import save_pair
from gegs.data.synthetic import make_pair
from gegs.errors import InputError
from gegs.geometry.se3 import apply, make_T, so3_exp

FAST = {"fine": {"enabled": False}}


def rough(T_gt: np.ndarray, deg: float = 8.0, cm: float = 15.0) -> np.ndarray:
    """``T_gt`` moved by a known rotation (about a fixed oblique axis) and translation."""
    axis = np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)
    t = np.array([2.0, -1.0, 2.0]) / 3.0 * cm / 100
    return make_T(so3_exp(axis * np.deg2rad(deg)), t) @ T_gt


@pytest.fixture(scope="module")
def pair(quiet_app, tmp_path_factory):
    """A small synthetic pair with ground truth, uploaded; and a second one (another pair)."""
    base, _ = quiet_app
    out = {}
    for name, seed in (("p", 9000), ("q", 9001)):
        p = make_pair(overlap=0.2, seed=seed, width=80, height=60)
        path = tmp_path_factory.mktemp(name) / f"{name}.npz"
        save_pair(path, p)
        r = httpx.post(base + "/api/pairs", files={"pair": (f"{name}.npz", path.read_bytes())}, timeout=120)
        assert r.status_code in (200, 201), r.text
        out[name] = (r.json()["id"], p)
    return out


@pytest.fixture(scope="module")
def two_runs(quiet_app, pair):
    """Two done runs of pair p: the default matcher and the training-free one (fine stage off)."""
    base, _ = quiet_app
    pid, _ = pair["p"]
    ids = []
    for cfg in (FAST, {**FAST, "matcher": "fpfh"}):
        r = httpx.post(base + "/api/jobs", json={"pair_id": pid, "config": cfg}, timeout=60)
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    jobs = [wait_done(base, i, timeout=300) for i in ids]
    assert all(j["status"] == "done" for j in jobs), jobs
    return jobs


def _error(r: httpx.Response, status: int, *words: str) -> str:
    assert r.status_code == status, (r.status_code, r.text[:400])
    assert r.headers["content-type"].startswith("application/json")
    msg = r.json()["error"]
    assert isinstance(msg, str) and "\n" not in msg and "Traceback" not in r.text, msg
    for w in words:
        assert w in msg, (w, msg)
    return msg


def test_fit_pairs_recovers_a_known_pose_and_refuses_degenerate_picks():
    rng = np.random.default_rng(0)
    T = rough(np.eye(4), 30.0, 50.0)
    P = rng.uniform(-1, 1, (5, 3))
    fit = fit_pairs(P.tolist(), apply(T, P).tolist())
    assert np.allclose(fit["T"], T, atol=1e-9) and fit["rmse"] < 1e-9 and fit["n"] == 5
    line = np.outer(np.arange(4.0), [1.0, 2.0, 0.5])
    for src, tgt, field, words in (
            (P[:2].tolist(), P[:2].tolist(), "src", "3 to 100 points"),
            (line.tolist(), line.tolist(), "src", "one line"),
            ([[0.1, 0.2, 0.3]] * 3, [[0.1, 0.2, 0.3]] * 3, "src", "one place"),
            (P.tolist(), apply(T, P)[:4].tolist(), "tgt", "5 points (as src)")):
        with pytest.raises(InputError) as e:
            fit_pairs(src, tgt)
        assert str(e.value).startswith(f"{field}: ") and words in str(e.value), str(e.value)


def test_an_older_job_file_without_init_or_parent_still_loads():
    d = {"id": "abc", "pair_id": "demo", "config": {}, "status": "done", "created": 1.0, "progress": 3}
    job = Job.from_json(d)
    assert job.init is None and job.parent is None
    assert Job.from_json(json.loads(json.dumps(job.to_json()))).init is None


def test_fit_route(quiet_app, pair):
    base, _ = quiet_app
    pid, p = pair["p"]
    P = p.src.xyz[[0, 300, 900, 1500, 2500]].astype(float)
    r = httpx.post(f"{base}/api/pairs/{pid}/fit", json={"src": P.tolist(), "tgt": apply(p.T_gt, P).tolist()})
    assert r.status_code == 200, r.text
    assert np.allclose(r.json()["T"], p.T_gt, atol=1e-4) and r.json()["rmse"] < 1e-4
    url = f"{base}/api/pairs/{pid}/fit"
    ok3 = P[:3].tolist()
    for body, field, words in (
            ({"src": ok3[:2], "tgt": ok3[:2]}, "src", ("3 to 100",)),
            ({"src": [[0, 0, 0]] * 101, "tgt": [[0, 0, 0]] * 101}, "src", ("101 points",)),
            ({"src": ok3, "tgt": ok3[:2]}, "tgt", ("3 to 100",)),
            ({"src": ok3, "tgt": [[0, 0, 0], [1, 1, 1], [2, 2, 2]]}, "tgt", ("one line",)),
            ({"src": [[0, 0, "a"]] + ok3[1:], "tgt": ok3}, "src", ("not a number",)),
            ({"src": [[0, 0]] + ok3[1:], "tgt": ok3}, "src", ("[x, y, z]",)),
            ({"src": [[1e9, 0, 0]] + ok3[1:], "tgt": ok3}, "src", ("out of range",)),
            ({"src": "points", "tgt": ok3}, "src", ("expected",)),
            ({"tgt": ok3}, "src", ("expected",))):
        _error(httpx.post(url, json=body), 422, f"{field}: ", *words)
    r = httpx.post(url, content=b'{"src": [[NaN, 0, 0], [1, 0, 0], [0, 1, 0]], "tgt": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]}',
                   headers={"content-type": "application/json"})
    _error(r, 422, "src: ", "finite")
    _error(httpx.post(f"{base}/api/pairs/nope/fit", json={"src": ok3, "tgt": ok3}), 404, "nope")
    _error(httpx.post(url, content=b"{not json", headers={"content-type": "application/json"}), 422)


def test_a_job_with_a_start_pose_refines_from_it_and_links_its_parent(quiet_app, pair, two_runs):
    base, home = quiet_app
    pid, p = pair["p"]
    parent = two_runs[0]
    start = rough(p.T_gt)
    r = httpx.post(base + "/api/jobs", json={"pair_id": pid, "init": start.tolist(), "parent": parent["id"]}, timeout=60)
    assert r.status_code == 201, r.text
    job = wait_done(base, r.json()["id"], timeout=300)
    assert job["status"] == "done", job
    assert job["parent"] == parent["id"] and np.allclose(job["init"], start)
    assert job["config"]["coarse"] == "none" and job["result"]["method"] == "init"
    m = job["result"]["metrics"]
    assert m["rre_deg"] < 2.0 and m["rte_m"] < 0.05, m  # from 8 deg / 15 cm off to the ground truth
    # the record on disk carries both (a restart reads them back); the listing too
    stored = json.loads((home / "jobs" / job["id"] / "job.json").read_text())
    assert stored["parent"] == parent["id"] and np.allclose(stored["init"], start)
    listed = next(j for j in httpx.get(base + "/api/jobs").json() if j["id"] == job["id"])
    assert listed["parent"] == parent["id"]
    # run again keeps the start pose and the link
    again = httpx.post(f"{base}/api/jobs/{job['id']}/rerun", timeout=60).json()
    j2 = httpx.get(f"{base}/api/jobs/{again['id']}").json()
    assert np.allclose(j2["init"], start) and j2["parent"] == parent["id"] and j2["config"]["coarse"] == "none"
    httpx.delete(f"{base}/api/jobs/{again['id']}")


def test_bad_start_poses_and_parents_are_422_naming_the_field(quiet_app, pair, two_runs):
    base, _ = quiet_app
    pid, p = pair["p"]
    qid, _ = pair["q"]
    T = p.T_gt.tolist()
    before = {j["id"] for j in httpx.get(base + "/api/jobs").json()}
    scaled = (2 * np.asarray(p.T_gt)).tolist()
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    for body, words in (
            ({"init": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, ("init: ", "4x4")),
            ({"init": [1, 0, 0, 0]}, ("init: ", "4x4")),
            ({"init": "identity"}, ("init: ", "4x4")),
            ({"init": scaled}, ("init: ", "not a rigid transform", "det")),
            ({"init": sheared.tolist()}, ("init: ", "not a rigid transform")),
            ({"init": [[1e9, 0, 0, 0]] + T[1:]}, ("init: ", "out of range")),
            ({"init": [[True, 0, 0, 0]] + T[1:]}, ("init: ", "not a number")),
            ({"init": T, "config": {"coarse": "ransac"}}, ("init: ", "coarse 'none' or unset", "'ransac'")),
            ({"config": {"coarse": "none"}}, ("init: ", "needs a start pose")),
            ({"init": T, "parent": "nope"}, ("parent: ", "unknown job", "'nope'")),
            ({"init": T, "parent": 7}, ("parent: ", "not a job id")),
            ({"init": T, "parent": "x" * 65}, ("parent: ", "not a job id")),
            ({"parent": two_runs[0]["id"], "pair_id": qid}, ("parent: ", "another pair"))):
        _error(httpx.post(base + "/api/jobs", json={"pair_id": pid, **body}, timeout=60), 422, *words)
    nan = json.dumps({"pair_id": pid, "init": [[float("nan")] * 4] * 4})
    _error(httpx.post(base + "/api/jobs", content=nan.encode(), headers={"content-type": "application/json"}),
           422, "init: ", "finite")
    assert before == {j["id"] for j in httpx.get(base + "/api/jobs").json()}  # nothing was queued by those


def test_the_scene_manual_pose_and_its_bad_input(quiet_app, pair, two_runs):
    base, _ = quiet_app
    pid, p = pair["p"]
    jid = two_runs[0]["id"]
    url = f"{base}/api/jobs/{jid}/scene/manual"
    st = httpx.get(url, timeout=60).json()
    assert st["active"] is False and st["T"] is None and st["pinned"] is None
    shown = httpx.get(f"{base}/api/jobs/{jid}/scene", timeout=60).json()["src_pose"]
    st = httpx.post(url, json={}, timeout=60).json()  # start from the pose shown
    assert st["active"] and st["via"] == "api" and np.allclose(st["T"], shown)
    start = rough(p.T_gt)
    st = httpx.post(url, json={"T": start.tolist()}, timeout=60).json()
    assert np.allclose(st["T"], start) and st["error"]["rre_deg"] == pytest.approx(8.0, abs=1e-6)
    sc = httpx.get(f"{base}/api/jobs/{jid}/scene", timeout=60).json()
    assert sc["pinned"] == "manual" and np.allclose(sc["pinned_pose"], start) and sc["manual"]["active"]
    # picked pairs: their rigid fit becomes the pose
    P = p.src.xyz[[10, 400, 1200, 2000]].astype(float)
    st = httpx.post(url, json={"pairs": {"src": P.tolist(), "tgt": apply(p.T_gt, P).tolist()}}, timeout=60).json()
    assert st["via"] == "pairs" and st["error"]["rre_deg"] < 1e-3 and len(st["picks"]["tgt"]) == 4
    assert st["pair_fit"]["n"] == 4
    st = httpx.post(url, json={"picking": True}, timeout=60).json()
    assert st["picking"] and st["next_pick"] == "src" and st["active"]
    st = httpx.post(url, json={"picking": False, "clear_picks": True}, timeout=60).json()
    assert not st["picking"] and st["picks"] == {"src": [], "tgt": []} and st["active"]
    for body, words in (({"T": (2 * np.eye(4)).tolist()}, ("T: ", "not a rigid transform")),
                        ({"T": [[1, 2], [3, 4]]}, ("T: ", "4x4")),
                        ({"T": start.tolist(), "pairs": {"src": [], "tgt": []}}, ("T: ", "not both")),
                        ({"pairs": {"src": P.tolist()}}, ("pairs: ",)),
                        ({"pairs": [1, 2]}, ("pairs: ",)),
                        ({"pairs": {"src": P[:2].tolist(), "tgt": P[:2].tolist()}}, ("src: ", "3 to 100")),
                        ({"picking": "yes"}, ("picking: ", "true or false")),
                        ({"clear_picks": 1}, ("clear_picks: ",))):
        _error(httpx.post(url, json=body, timeout=60), 422, *words)
    assert np.allclose(httpx.get(url, timeout=60).json()["T"], st["T"])  # bad input changed nothing
    st = httpx.delete(url, timeout=60).json()
    assert st["active"] is False and st["pinned"] is None
    sc = httpx.get(f"{base}/api/jobs/{jid}/scene", timeout=60).json()
    assert sc["pinned"] is None and np.allclose(sc["src_pose"], shown)
    for method in ("GET", "POST", "DELETE"):
        _error(httpx.request(method, f"{base}/api/jobs/nope/scene/manual", json={}), 404, "nope")


def test_compare_two_runs_of_one_pair_and_its_bad_input(quiet_app, pair, two_runs):
    base, _ = quiet_app
    a, b = two_runs
    d = httpx.get(f"{base}/api/jobs/{a['id']}/compare", params={"other": b["id"]}, timeout=60).json()
    assert d["a"]["id"] == a["id"] and d["b"]["id"] == b["id"]
    for side, job in (("a", a), ("b", b)):
        c = d[side]
        assert c["outcome"]["label"] == job["outcome"]["label"] and c["rre_deg"] == job["result"]["metrics"]["rre_deg"]
        assert c["timings"]["total"] > 0 and c["n_inliers"] == job["result"]["n_inliers"]
    diff = {r["key"]: r for r in d["config_diff"]}
    assert diff["matcher"]["a"] == "learned" and diff["matcher"]["b"] == "fpfh", d["config_diff"]
    assert "fine.enabled" not in diff  # the same in both
    # the scene of a: b's final pose pinned, then a's own again; the camera is the scene's, untouched
    url = f"{base}/api/jobs/{a['id']}/scene/compare"
    sc = httpx.post(url, json={"other": b["id"], "show": "other"}, timeout=60).json()
    assert sc["pinned"] == f"job {b['id']}: final pose" and np.allclose(sc["pinned_pose"], b["result"]["transform"])
    sc = httpx.post(url, json={"other": b["id"], "show": "this"}, timeout=60).json()
    assert sc["pinned"] is None and sc["shown"] == sc["n_steps"] - 1
    assert np.allclose(sc["src_pose"], a["result"]["transform"])
    # bad input
    qid, _ = pair["q"]
    other_pair = httpx.post(base + "/api/jobs", json={"pair_id": qid, "config": FAST}, timeout=60).json()["id"]
    cmp = f"{base}/api/jobs/{a['id']}/compare"
    _error(httpx.get(cmp), 422, "other")
    _error(httpx.get(cmp, params={"other": "nope"}), 404, "other: ", "nope")
    _error(httpx.get(cmp, params={"other": a["id"]}), 422, "other: ", "the job itself")
    _error(httpx.get(cmp, params={"other": other_pair}), 422, "other: ", "of pair")
    _error(httpx.get(cmp, params={"other": "x" * 65}), 422, "other")
    _error(httpx.get(f"{base}/api/jobs/nope/compare", params={"other": a["id"]}), 404, "nope")
    for body, status, words in (({"other": b["id"], "show": "both"}, 422, ("show: ",)),
                                ({"show": "other"}, 422, ("other: ",)),
                                ({"other": 5, "show": "other"}, 422, ("other: ",)),
                                ({"other": other_pair, "show": "other"}, 422, ("other: ", "of pair"))):
        _error(httpx.post(url, json=body, timeout=60), status, *words)
    httpx.delete(f"{base}/api/jobs/{other_pair}")
