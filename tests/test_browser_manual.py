"""Issue #25 in a real browser (Debian's Chromium, headless, through Playwright; fixtures and helpers
from ``test_browser``): on a pair whose coarse stage fails, a rough start pose set by hand, "refine from
here", and the new job ends registered at the ground truth; then two runs of one pair compared side by
side, with the scene switched between their final poses under the same camera.

The rough pose goes through the routes the scene's own controls use (``POST .../scene/manual`` with
picked pairs: a three.js gizmo is not dragged reliably in headless Chromium); real clicks in the scene
pick a source point and a target point, and every button pressed is the page's."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
import test_browser
from conftest import running_app, wait_done
from test_browser import SCREENSHOTS, _label, _pixels, _scene, _wait
from test_manual import rough

from gegs.data.pairs import save_pair
from gegs.data.synthetic import make_pair
from gegs.geometry.se3 import apply

pytestmark = [pytest.mark.browser, pytest.mark.slow]
browser = test_browser.browser  # the fixture (headless Chromium, skipped with a reason where there is none)
_made: dict[str, str] = {}  # the refined job the first test made (the second compares with it)


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    """A synthetic room pair at 15% overlap whose coarse stage fails at the defaults (the learned matcher
    finds too few agreeing matches; its pose is ~90 deg off), and that failed job. (Real pairs this far
    apart, 7-Scenes at 10-12% overlap, also defeat the fine stage from 10 deg / 20 cm.)"""
    home = tmp_path_factory.mktemp("home")
    with running_app(home, env={"GEGS_RERUN_VIEWER": "0"}) as base:
        p = make_pair(overlap=0.15, seed=9008, width=160, height=120)
        path = tmp_path_factory.mktemp("pair") / "room.npz"
        save_pair(path, p)
        r = httpx.post(base + "/api/pairs", files={"pair": ("room.npz", path.read_bytes())}, timeout=120)
        assert r.status_code == 201, r.text
        pid = r.json()["id"]
        jid = httpx.post(base + "/api/jobs", json={"pair_id": pid}, timeout=60).json()["id"]
        job = wait_done(base, jid, timeout=400)
        assert job["status"] == "done", job
        m = job["result"]["metrics"]
        assert job["outcome"]["label"] != "registered" and m["rre_deg"] > 15, (job["outcome"], m)
        yield base, pid, p, job


def _manual(base: str, job_id: str) -> dict:
    return httpx.get(f"{base}/api/jobs/{job_id}/scene/manual", timeout=60).json()


def _open(page, base: str, job_id: str):
    page.goto(f"{base}/?job={job_id}")
    page.wait_for_selector("#job:not([hidden])", timeout=30_000)
    canvas = page.frame_locator("#scene").locator("canvas").first
    canvas.wait_for(timeout=60_000)
    _wait(lambda: _scene(base, job_id)["clients"] >= 1, what="the viser client to connect")
    _wait(lambda: _pixels(canvas).std() > 5, timeout=60, what="a non-blank WebGL canvas")
    return canvas


def _opened(page, old: str, what: str, timeout: float = 30.0) -> str:
    """The id of the job the page opened after ``what`` (the page's error line if it opened none)."""
    def now() -> str | None:
        url = page.evaluate("location.href")  # page.url can lag behind the page's history.pushState
        return url.split("job=")[1].split("&")[0] if "job=" in url else None

    deadline = time.time() + timeout
    while time.time() < deadline and now() in (None, old):
        time.sleep(0.25)
    assert now() not in (None, old), f"{what}: no new job opened; the page says {page.inner_text('#job-error')!r}"
    return now()


def _settled_camera(base: str, job_id: str):
    a = _scene(base, job_id)["camera"]
    time.sleep(0.5)
    b = _scene(base, job_id)["camera"]
    return a == b and a["position"] != [3.0, 3.0, 3.0] and a


def test_manual_start_then_refine_from_here_registers(browser, failing):
    base, pid, p, job = failing
    jid = job["id"]
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    canvas = _open(page, base, jid)
    _wait(lambda: _label(page.inner_text("#job-status")) == job["outcome"]["label"], what="the failed job's badge")
    assert page.is_disabled("#manual-refine")  # nothing to refine from before a manual pose
    time.sleep(1.0)
    before = _pixels(canvas)

    # real clicks in the scene pick a source point, then a target point
    page.click("#manual-pick")
    _wait(lambda: _manual(base, jid)["picking"], what="pick mode")
    _wait(lambda: "click a source point" in page.inner_text("#manual-state"), what="the page to ask for a source point")
    box = canvas.bounding_box()
    for k, (fx, fy) in enumerate(((0.3, 0.5), (0.4, 0.55))):
        page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])
        side = "src" if k == 0 else "tgt"
        _wait(lambda s=side: len(_manual(base, jid)["picks"][s]) == 1, timeout=20, what=f"a click to pick a {side} point")
    st = _manual(base, jid)
    assert st["next_pick"] == "src" and not st["active"]  # one pair: no pose yet (3 are needed)
    page.click("#manual-pick")  # picking off
    _wait(lambda: not _manual(base, jid)["picking"], what="pick mode off")

    # the gizmo on the source, from the pose shown; then a rough pose from picked pairs (through the route the
    # scene's picking uses): four source points and where a pose 10 deg / 20 cm off the ground truth puts them
    page.click("#manual-start")
    _wait(lambda: _manual(base, jid)["active"], what="manual alignment to start")
    T0 = rough(p.T_gt, deg=10.0, cm=20.0)
    P = p.src.xyz[np.linspace(0, len(p.src.xyz) - 1, 4).astype(int)].astype(float)
    r = httpx.post(f"{base}/api/jobs/{jid}/scene/manual",
                   json={"pairs": {"src": P.tolist(), "tgt": apply(T0, P).tolist()}}, timeout=60)
    assert r.status_code == 200, r.text
    st = r.json()
    assert np.allclose(st["T"], T0, atol=1e-6) and st["error"]["rre_deg"] == pytest.approx(10.0, abs=1e-3)
    _wait(lambda: "set by pairs" in page.inner_text("#manual-state") and "RRE 10.00 deg" in page.inner_text("#manual-state"),
          what="the page to show the manual pose and its error")
    assert len(page.inner_text("#manual-pose").splitlines()) == 4
    time.sleep(1.0)
    moved = np.abs(_pixels(canvas) - before).mean()
    assert moved > 1.0, f"the source did not move in the scene (mean |diff| {moved:.3f})"
    page.screenshot(path=str(SCREENSHOTS / "manual_start.png"))

    assert not page.is_disabled("#manual-refine")
    page.click("#manual-refine")
    new_id = _opened(page, jid, "refine from here")
    new = wait_done(base, new_id, timeout=400)
    assert new["status"] == "done", new
    assert new["parent"] == jid and new["pair_id"] == pid and new["config"]["coarse"] == "none"
    assert np.allclose(new["init"], T0, atol=1e-6)
    m = new["result"]["metrics"]
    assert m["rre_deg"] < 2.0 and m["rte_m"] < 0.05, m  # at the ground truth
    _wait(lambda: _label(page.inner_text("#job-status")) == "registered", timeout=60, what="the new job's badge")
    assert jid in page.inner_text("#job-parent") and "manual start" in page.inner_text("#job-parent")
    item = page.locator(f"#jobs li[data-job='{new_id}']")
    assert "manual start" in item.inner_text()
    # both runs listed under their pair, the refined one linked to the failed one
    assert page.locator(f"#jobs li.group[data-group='{pid}']").count() == 1
    assert page.locator(f"#jobs li[data-pair='{pid}']").count() >= 2
    _wait(lambda: page.locator("#metrics tr[data-k=RRE]").count() == 1, what="the refined job's result card")
    time.sleep(1.0)
    page.screenshot(path=str(SCREENSHOTS / "manual_refine.png"))
    assert not errors, errors
    _made["refined"] = new_id
    page.close()


def test_compare_two_runs_and_switch_their_poses(browser, failing):
    base, pid, p, job = failing
    refined = _made.get("refined")
    if refined is None:  # this test alone: a registered run from a start pose, through the API
        r = httpx.post(base + "/api/jobs", json={"pair_id": pid, "init": rough(p.T_gt, 10.0, 20.0).tolist(),
                                                 "parent": job["id"]})
        refined = r.json()["id"]
    ref = wait_done(base, refined, timeout=400)
    assert ref["status"] == "done" and ref["result"]["metrics"]["rre_deg"] < 2.0, ref
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    _open(page, base, refined)
    # one click: the same pair and config with the training-free matcher (the whole pipeline again)
    page.click("#job-run-fpfh")
    fid = _opened(page, refined, "run with the training-free matcher")
    fj = wait_done(base, fid, timeout=400)
    assert fj["status"] == "done" and fj["parent"] == refined and fj["config"]["matcher"] == "fpfh", fj
    assert "coarse" not in fj["config"] and fj["init"] is None
    canvas = _open(page, base, fid)

    # compare it with the registered run: both cards side by side, the config keys that differ
    _wait(lambda: page.locator(f"#compare-with option[value='{refined}']").count() == 1, what="the run in the compare list")
    page.select_option("#compare-with", refined)
    page.click("#compare-go")
    page.wait_for_selector("#compare:not([hidden]) table.cards", timeout=30_000)
    d = httpx.get(f"{base}/api/jobs/{fid}/compare", params={"other": refined}, timeout=60).json()
    row = lambda k: page.locator(f"#compare tr[data-k='{k}']")  # noqa: E731
    assert row("run").inner_text().split("\t")[1:] == [fid, refined]
    assert row("outcome").locator("td.b").inner_text().startswith("registered")
    assert row("RRE (deg)").locator("td.b").inner_text() == f"{d['b']['rre_deg']:.3f}"
    assert row("RRE (deg)").locator("td.a").inner_text() == f"{d['a']['rre_deg']:.3f}"
    assert row("RTE (cm)").locator("td.a").inner_text() == f"{100 * d['a']['rte_m']:.2f}"
    assert row("start").inner_text().split("\t")[1:] == ["coarse stage", "manual start pose"]
    assert row("total (s)").count() == 1 and row("inliers").count() == 1
    keys = {r["key"] for r in d["config_diff"]}
    assert {"matcher", "coarse", "init (start pose)"} <= keys, keys
    for k in ("matcher", "coarse"):
        assert page.locator(f"#compare table.diff tr[data-key='{k}']").count() == 1
    assert page.locator("#compare table.diff tr[data-key='matcher']").inner_text().split("\t")[1:] == ["fpfh", "learned"]

    # the scene switches between the two final poses; the camera stays where it is
    cam0 = _wait(lambda: _settled_camera(base, fid), what="the camera to settle")
    time.sleep(0.5)
    own = _pixels(canvas)
    page.click("#compare-show-b")
    sc = _wait(lambda: (s := _scene(base, fid))["pinned"] and s, what="the other run's pose in the scene")
    assert np.allclose(sc["pinned_pose"], ref["result"]["transform"]), sc["pinned"]
    _wait(lambda: refined in page.inner_text("#compare-shown"), what="the page to say which pose is shown")
    time.sleep(1.5)
    other = _pixels(canvas)
    assert np.abs(other - own).mean() > 1.0, "the scene did not change with the other run's pose"
    page.screenshot(path=str(SCREENSHOTS / "compare.png"))
    page.click("#compare-show-a")
    sc = _wait(lambda: (s := _scene(base, fid))["pinned"] is None and s, what="this run's own pose again")
    assert np.allclose(sc["src_pose"], fj["result"]["transform"])
    time.sleep(1.5)
    back = _pixels(canvas)
    assert np.abs(back - own).mean() < 0.5 * np.abs(other - own).mean()
    cam1 = _scene(base, fid)["camera"]
    assert np.allclose(cam1["position"], cam0["position"]) and np.allclose(cam1["look_at"], cam0["look_at"]), (cam0, cam1)

    # and one click for RANSAC
    page.click("#job-run-ransac")
    rid = _opened(page, fid, "run with RANSAC")
    rj = httpx.get(f"{base}/api/jobs/{rid}").json()
    assert rj["config"]["coarse"] == "ransac" and rj["config"]["matcher"] == "fpfh" and rj["parent"] == fid, rj
    httpx.delete(f"{base}/api/jobs/{rid}")
    assert not errors, errors
    page.close()
