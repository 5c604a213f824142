"""The page in a real browser: Debian's Chromium, headless, driven by Playwright (never `playwright install`).

One job on the built-in demo pair, then ``/?job=ID``: the embedded viser scene must render (a non-blank
WebGL canvas), and moving viser's own step slider must move the source cloud in the scene: the server
reports the selected pose, and the pixels change with it (and come back when the slider does).
"""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import running_app, wait_done

CHROMIUM = os.environ.get("GEGS_CHROMIUM", "/usr/bin/chromium")
SCREENSHOTS = Path(__file__).resolve().parent.parent / "out" / "screenshots"  # kept by every run (git-ignored)
SCREENSHOTS.mkdir(parents=True, exist_ok=True)
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _have_browser() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright (Python package) is not installed: bash scripts/setup.sh --dev"
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        return f"{CHROMIUM} not found: apt-get install chromium (scripts/setup.sh --dev does it as root)"
    return None


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    why = _have_browser()
    if why:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(why + " (CI=true: the browser test must run in CI)")
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(tmp_path_factory.mktemp("chromium-profile")),
                                                   executable_path=CHROMIUM, headless=True, args=ARGS,
                                                   viewport={"width": 1400, "height": 900})
        try:
            yield ctx
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def done_job(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("home")) as base:
        job = httpx.post(base + "/api/jobs", json={"pair_id": "demo"}, timeout=120).json()
        st = wait_done(base, job["id"], timeout=180)
        assert st["status"] == "done", st
        yield base, job["id"]


def _pixels(locator) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB"), np.float64)


def _scene(base: str, job_id: str) -> dict:
    return httpx.get(f"{base}/api/jobs/{job_id}/scene", timeout=60).json()


def _label(badge: str) -> str:
    """A status badge less its confidence: "registered 0.97" -> "registered"."""
    import re

    return re.sub(r" \d\.\d\d$", "", badge)


def _wait(pred, timeout: float = 30.0, what: str = "condition"):
    """Poll ``pred`` until it returns something truthy; a poll that raises (an HTTP timeout under load,
    a page mid-navigation) is retried too, and its last error is reported if time runs out."""
    deadline = time.time() + timeout
    last: Exception | None = None
    while time.time() < deadline:
        try:
            v = pred()
        except Exception as e:  # noqa: BLE001 - retried; reported below
            last, v = e, None
        if v is not None and v is not False:
            return v
        time.sleep(0.25)
    pytest.fail(f"timed out waiting for {what}" + (f" (last error: {last!r})" if last else ""))


def test_job_page_scene_and_iteration_slider(browser, done_job):
    base, job_id = done_job
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/?job={job_id}")
    page.wait_for_selector("#job:not([hidden])", timeout=30_000)
    assert job_id in page.inner_text("#job-title")
    _wait(lambda: _label(page.inner_text("#job-status")) == "registered", what="the page to show the job registered")
    # the SSE stream reached the page: the timeline lists the stages and the loss chart has points
    _wait(lambda: "finished: registered" in page.inner_text("#timeline"), what="the Finished event on the page")
    assert "coarse pose (lgr)" in page.inner_text("#timeline")
    assert page.evaluate("state.losses.length") >= 2
    assert page.get_attribute("#link-rrd", "href") == f"/api/jobs/{job_id}/recording.rrd"

    frame = page.frame_locator("#scene")
    canvas = frame.locator("canvas").first
    canvas.wait_for(timeout=60_000)
    sc = _wait(lambda: (s := _scene(base, job_id))["clients"] >= 1 and s, what="the viser client to connect")
    n = sc["n_steps"]
    assert n >= 4 and sc["shown"] == n - 1  # follows the last step

    def left(img: np.ndarray) -> np.ndarray:  # the GUI panel floats on the right: compare the left part
        return img[:, : int(img.shape[1] * 0.55)]

    end = _wait(lambda: (a := _pixels(canvas)).std() > 5 and a, timeout=60, what="a non-blank WebGL canvas")
    # viser's client notices ("Software WebGL rendering detected" in headless Chromium) keep off the data:
    # bottom-left corner, narrow (they sat at the top-left, 20em wide, over the clouds)
    notice = frame.locator(".mantine-Notifications-root")
    if notice.count():
        nb, fb = notice.first.bounding_box(), page.locator("#scene").bounding_box()
        if nb and nb["height"] > 0:
            assert nb["y"] > fb["y"] + 0.5 * fb["height"] and nb["width"] <= 0.41 * fb["width"], (nb, fb)
    time.sleep(1.0)
    end = left(_pixels(canvas))
    assert end.std() > 5, f"blank scene (pixel std {end.std():.2f})"

    slider = frame.locator("div[role=slider]").first
    slider.focus()
    slider.press("Home")
    st = _wait(lambda: (s := _scene(base, job_id))["shown"] == 0 and s, what="the slider to select step 0")
    assert st["shown_label"].startswith("input")
    assert np.allclose(st["src_pose"], np.eye(4))
    time.sleep(1.0)
    home = left(_pixels(canvas))
    moved = np.abs(home - end).mean()

    slider.press("End")
    st = _wait(lambda: (s := _scene(base, job_id))["shown"] == n - 1 and s, what="the slider to select the last step")
    assert not np.allclose(st["src_pose"], np.eye(4))
    time.sleep(1.0)
    back = left(_pixels(canvas))
    returned = np.abs(back - end).mean()
    # the source cloud moved (input pose vs registered) and came back to the same picture
    assert moved > 1.0, f"the scene did not change when the slider moved (mean |diff| {moved:.3f})"
    assert returned < 0.5 * moved, f"End did not restore the final pose's picture ({returned:.3f} vs {moved:.3f})"

    # attention picking: "pick in scene", then a click picks the source superpoint nearest to that ray
    box = canvas.bounding_box()
    picked = []
    for fx, fy in ((0.25, 0.45), (0.4, 0.7)):
        frame.get_by_role("button", name="pick in scene").click()
        time.sleep(0.5)
        before = _scene(base, job_id)["picks"]
        page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])
        st = _wait(lambda b=before: (s := _scene(base, job_id))["picks"] > b and s, timeout=20,
                   what="a click to pick a superpoint")
        picked.append(st["attention_query"])
        assert st["attention_text"].startswith(f"superpoint {st['attention_query']} ->")
    assert picked[0] != picked[1], picked
    assert not errors, errors
    page.close()


def test_upload_run_and_rerun_links(browser, done_job, tmp_path):
    """The user's path without the API: upload two clouds with the form, run the new pair from the list
    (fine stage off in the run options), watch the job finish; then the recording opens in the rerun
    web viewer's origin (the .rrd is fetchable from there: CORS)."""
    from gegs.data.synthetic import demo_pair
    from gegs.io import write_cloud
    from gegs.types import PointCloud

    base, job_id = done_job
    pair = demo_pair()
    for name, c in (("s.ply", pair.src), ("t.pcd", pair.tgt)):
        write_cloud(tmp_path / name, PointCloud(c.xyz[::6].copy(), c.rgb[::6].copy(), c.name))
    page = browser.new_page()
    page.goto(base + "/")
    # the landing page opens the demo job (what `make demo` starts), the address staying "/"
    _wait(lambda: job_id in page.inner_text("#job-title"), what="the landing page to open the demo job")
    assert page.url.rstrip("/") == base
    page.set_input_files("input[name=src]", str(tmp_path / "s.ply"))
    page.set_input_files("input[name=tgt]", str(tmp_path / "t.pcd"))
    page.click("#upload button[type=submit]")
    page.wait_for_selector("#upload-msg.ok", timeout=60_000)
    # the answer names the pair (not its id), offers to run it, and the list shows it selected
    assert page.inner_text("#upload-msg").startswith("added: s / t")
    assert page.inner_text("#upload-run") == "run s / t"
    pair_id = page.get_attribute("#pairs tr.selected", "data-pair")
    assert pair_id and pair_id.startswith("up-")
    row = page.locator(f"tr[data-pair='{pair_id}']")
    row.wait_for(timeout=30_000)
    assert "s / t" in row.inner_text()
    page.screenshot(path=str(SCREENSHOTS / "upload_done.png"))
    # a bad upload shows the server's message and keeps the form usable
    (tmp_path / "bad.ply").write_bytes(b"ply\nnot really\n")
    page.set_input_files("input[name=src]", str(tmp_path / "bad.ply"))
    page.set_input_files("input[name=tgt]", str(tmp_path / "t.pcd"))
    page.click("#upload button[type=submit]")
    page.wait_for_selector("#upload-msg.err", timeout=60_000)
    assert "upload 'src' (bad.ply)" in page.inner_text("#upload-msg")

    page.click("#run-options summary")
    page.uncheck("#opt-fine")
    page.select_option("#opt-matcher", "fpfh")  # the training-free matcher: the model switched off
    row.locator("button.run").click()
    page.wait_for_url("**/?job=*", timeout=30_000)
    new_job = page.url.split("job=")[1]
    assert new_job != job_id
    ended = ("registered", "uncertain", "not registered", "failed")
    _wait(lambda: _label(page.inner_text("#job-status")) in ended, timeout=120, what="the uploaded job to end")
    assert page.inner_text("#job-status") != "failed", page.inner_text("#job-error")
    job = httpx.get(f"{base}/api/jobs/{new_job}").json()
    assert job["config"]["fine"]["enabled"] is False and job["pair_id"] == pair_id
    assert job["config"]["matcher"] == "fpfh"
    assert page.locator(f"#jobs li[data-job='{new_job}']").count() == 1

    href = page.get_attribute("#link-rerun-file", "href")
    assert href and "recording.rrd" in href
    viewer = browser.new_page()
    viewer.goto(href)
    rrd = f"{base}/api/jobs/{new_job}/recording.rrd"
    status = viewer.evaluate("async (u) => (await fetch(u)).status", rrd)
    assert status == 200
    viewer.close()
    page.close()


def test_a_pair_that_does_not_register_says_so(browser, done_job, tmp_path):
    """Two unrelated rooms: the job runs to the end ("done" in the API) but the page must not call it a
    success: "not registered" in the job list and the header, with the reason and the skipped fine stage."""
    from gegs.data.synthetic import make_pair
    from gegs.io import write_cloud
    from gegs.types import PointCloud

    base, _ = done_job
    a, b = make_pair(overlap=0.4, seed=9100), make_pair(overlap=0.4, seed=9200)
    for name, c in (("a.ply", a.src), ("b.ply", b.tgt)):
        write_cloud(tmp_path / name, PointCloud(c.xyz[::3].copy(), c.rgb[::3].copy(), c.name))
    r = httpx.post(base + "/api/pairs", files={"src": ("a.ply", (tmp_path / "a.ply").read_bytes()),
                                               "tgt": ("b.ply", (tmp_path / "b.ply").read_bytes())}, timeout=120)
    assert r.status_code == 201, r.text
    jid = httpx.post(base + "/api/jobs", json={"pair_id": r.json()["id"]}, timeout=60).json()["id"]
    _wait(lambda: httpx.get(f"{base}/api/jobs/{jid}").json()["status"] in ("done", "failed"), timeout=180,
          what="the unrelated pair's job to end")
    job = httpx.get(f"{base}/api/jobs/{jid}").json()
    assert job["status"] == "done" and job["result"]["success"] is False, job
    assert job["outcome"]["label"] == "not registered" and "fine stage skipped" in job["outcome"]["reason"]
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/?job={jid}")
    _wait(lambda: _label(page.inner_text("#job-status")) == "not registered", what="the header to say not registered")
    conf = job["outcome"]["confidence"]
    assert conf is not None and conf < 0.1 and page.inner_text("#job-status") == f"not registered {conf:.2f}"
    assert "may not overlap" in page.inner_text("#job-error")
    # the pair's name, not its id, in the pipeline's events (and so in the scene and the recording)
    _wait(lambda: "pair a / b:" in page.inner_text("#timeline"), what="the pair's name in the timeline")
    assert page.inner_text("#job-error").startswith("not registered: ")
    assert "evidence" in page.inner_text("#metrics") and "patch pairs" in page.inner_text("#metrics")
    item = page.locator(f"#jobs li[data-job='{jid}'] .status")
    assert _label(item.inner_text()) == "not registered" and "may not overlap" in item.get_attribute("title")
    assert not errors, errors
    time.sleep(1.0)
    page.screenshot(path=str(SCREENSHOTS / "job_not_registered.png"))
    page.close()


def test_result_card_loss_chart_and_step_buttons(browser, done_job):
    """The result as a card (errors with ground truth, inliers, timings, the 4x4 at 4 decimals), the loss
    chart's legend telling the photometric term is off, and prev / next stepping the scene from the page."""
    base, job_id = done_job
    page = browser.new_page()
    console: list[str] = []
    page.on("console", lambda m: console.append(f"{m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
    page.goto(f"{base}/?job={job_id}")
    _wait(lambda: page.locator("#metrics tr[data-k=RRE]").count() == 1, what="the result card")
    rre = page.inner_text("#metrics tr[data-k=RRE]")
    assert "deg" in rre and "coarse" in rre, rre
    assert "cm" in page.inner_text("#metrics tr[data-k=RTE]")
    assert page.inner_text("#metrics tr[data-k=outcome]").startswith("outcome\tregistered")
    pose = page.inner_text("#pose").splitlines()
    assert len(pose) == 4 and all(len(r.split()) == 4 for r in pose)
    assert all(len(v.split(".")[1]) == 4 for r in pose for v in r.split())
    legend = page.inner_text("#loss-legend")
    assert "total" in legend and "photometric term: off" in legend and "- photo" not in legend, legend

    sc = _wait(lambda: (s := _scene(base, job_id))["n_steps"] >= 3 and s, what="the scene's steps")
    last = sc["n_steps"] - 1
    def settled_camera():  # the scene sets its initial view once the client connects: wait for it to stay
        a = _scene(base, job_id)["camera"]
        time.sleep(0.5)
        b = _scene(base, job_id)["camera"]
        return a == b and a["position"] != [3.0, 3.0, 3.0] and a  # viser's default before the initial view

    cam0 = _wait(settled_camera, what="the client's camera to settle")
    page.click("#step-prev")
    _wait(lambda: _scene(base, job_id)["shown"] == sc["shown"] - 1, what="prev to show the step before")
    _wait(lambda: page.inner_text("#step-label").startswith(f"step {sc['shown']} / {sc['n_steps']}"),
          what="the step label")
    # the demo pair has ground truth: the label carries that step's own RRE / RTE (the scene's numbers)
    prev = _scene(base, job_id)
    rre_deg, rte_cm = prev["step_errors"][prev["shown"]]
    _wait(lambda: f" · RRE {rre_deg:.3f} deg · RTE {rte_cm:.2f} cm · " in page.inner_text("#step-label"),
          what="the step's own errors in the label")
    page.click("#step-next")
    _wait(lambda: _scene(base, job_id)["shown"] == sc["shown"], what="next to come back")
    page.click("#step-next")  # already at the last step: stays
    time.sleep(0.5)
    assert _scene(base, job_id)["shown"] == min(sc["shown"], last)
    # the arrow keys on the page step too (viser's own slider took them for its camera as well)
    shown = _scene(base, job_id)["shown"]
    page.locator("#job-title").click()  # focus on the page, outside the scene's iframe
    page.keyboard.press("ArrowLeft")
    _wait(lambda: _scene(base, job_id)["shown"] == shown - 1, what="the left arrow to show the step before")
    page.keyboard.press("ArrowRight")
    _wait(lambda: _scene(base, job_id)["shown"] == shown, what="the right arrow to come back")
    # the buttons and keys step the scene, never its camera
    cam1 = _scene(base, job_id)["camera"]
    assert np.allclose(cam1["position"], cam0["position"]) and np.allclose(cam1["look_at"], cam0["look_at"]), (cam0, cam1)
    # drag the view away, then "fit to data" brings the camera back to the view of the whole scene
    box = page.locator("#scene").bounding_box()
    x, y = box["x"] + 0.3 * box["width"], box["y"] + 0.5 * box["height"]
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 150, y + 60, steps=10)
    page.mouse.up()
    _wait(lambda: not np.allclose(_scene(base, job_id)["camera"]["position"], cam0["position"], atol=1e-3),
          what="the drag to move the camera")
    page.click("#fit-camera")
    _wait(lambda: np.allclose(_scene(base, job_id)["camera"]["position"], cam0["position"], atol=1e-3)
          and np.allclose(_scene(base, job_id)["camera"]["look_at"], cam0["look_at"], atol=1e-3),
          what="fit to data to bring the camera back")
    # fast stepping, as the play button or a held key does: the renders panel updates every step
    for _ in range(4):
        page.click("#step-prev")
        time.sleep(0.1)
    for _ in range(4):
        page.click("#step-next")
        time.sleep(0.1)
    time.sleep(2.0)
    # no console error on the job page: before, a failed favicon request, viser's image component
    # revoking its blob URLs on every update (4 a step; the renders are data-URI markdown now) and a
    # NaN bounding sphere from the (hidden) Gaussian splats (made only when their layer is on now)
    assert not console, console
    page.screenshot(path=str(SCREENSHOTS / "job_demo.png"))
    # the side column collapses: the scene takes its width, and comes back
    w0 = page.locator("#scene").bounding_box()["width"]
    page.click("#toggle-side")
    _wait(lambda: page.locator("#scene").bounding_box()["width"] > w0 + 200, what="the scene to widen")
    assert not page.locator("aside").is_visible() and page.inner_text("#toggle-side") == "show pairs & jobs"
    page.click("#toggle-side")
    _wait(lambda: abs(page.locator("#scene").bounding_box()["width"] - w0) < 2, what="the scene to narrow again")
    page.close()


def test_residual_heat_map_and_threshold_change_the_inlier_fraction(browser, done_job, tmp_path):
    """Colors from the page: the residual view recolors the source (the scene's pixels change), and a
    larger inlier threshold shows a larger inlier fraction; an earlier step (the input pose) has fewer
    inliers than the registered one. Saves a screenshot of the residual view for the session note."""
    base, job_id = done_job
    page = browser.new_page()
    page.goto(f"{base}/?job={job_id}")
    canvas = page.frame_locator("#scene").locator("canvas").first
    canvas.wait_for(timeout=60_000)
    _wait(lambda: _scene(base, job_id)["clients"] >= 1, what="the viser client to connect")
    _wait(lambda: (a := _pixels(canvas)).std() > 5 and a, timeout=60, what="a non-blank WebGL canvas")
    time.sleep(1.0)
    before = _pixels(canvas)
    page.select_option("#color-mode", "residual")
    _wait(lambda: "inliers <" in page.inner_text("#res-stats"), what="the residual statistics")
    r1 = _scene(base, job_id)["residual"]
    assert 0.2 <= r1["threshold_cm"] < 10 and 0.0 < r1["inlier_fraction"] <= 1.0
    assert sum(r1["histogram"]["counts"]) == r1["n"]
    time.sleep(1.0)
    after = _pixels(canvas)
    assert np.abs(after - before).mean() > 1.0, "the residual colors did not reach the scene"
    page.screenshot(path=str(SCREENSHOTS / "job_residual_view.png"))
    # source orange / target blue: both clouds take their flat color (pixels of each hue appear)
    from app.viser_scene import FLAT

    def hue_pixels(img: np.ndarray, rgb) -> int:
        return int((np.abs(img - np.asarray(rgb, float)).max(axis=2) < 30).sum())

    page.select_option("#color-mode", "two")
    _wait(lambda: _scene(base, job_id)["color_mode"] == "two", what="the two-color mode")
    time.sleep(1.0)
    two = _pixels(canvas)
    for side in ("src", "tgt"):  # the demo's own textures hold some of each hue: many times more now
        n_two, n_own = hue_pixels(two, FLAT[side]), hue_pixels(before, FLAT[side])
        assert n_two > max(5000, 5 * n_own), (side, n_two, n_own)
    page.select_option("#color-mode", "residual")
    _wait(lambda: _scene(base, job_id)["color_mode"] == "residual", what="back to the residual view")
    page.evaluate("() => { const s = document.querySelector('#res-thresh'); s.value = '10';"
                  " s.dispatchEvent(new Event('change')); }")
    r2 = _wait(lambda: (r := _scene(base, job_id)["residual"])["threshold_cm"] == 10.0 and r, what="threshold 10 cm")
    assert r2["inlier_fraction"] > r1["inlier_fraction"], (r1, r2)
    _wait(lambda: f"{100 * r2['inlier_fraction']:.1f}%" in page.inner_text("#res-stats"), what="the page's statistics")
    # the input pose (step 0) lays the source off the target: fewer inliers than the registered pose
    httpx.post(f"{base}/api/jobs/{job_id}/scene/step", json={"step": 0}, timeout=30)
    r0 = _wait(lambda: (r := _scene(base, job_id)["residual"])["step"] == 0 and r, what="the residual of step 0")
    assert r0["inlier_fraction"] < r2["inlier_fraction"], (r0, r2)
    httpx.post(f"{base}/api/jobs/{job_id}/scene/colors", json={"mode": "own"}, timeout=30)
    last = _scene(base, job_id)["n_steps"] - 1
    httpx.post(f"{base}/api/jobs/{job_id}/scene/step", json={"step": last}, timeout=30)
    page.close()


def test_benchmark_report_opens_offline_and_a_failure_link_opens_its_job(browser, tmp_path):
    """``gegs bench --report``: the page opens from disk (tables, three plots drawn, failure links); then
    with ``gegs-app --bench DIR``, ``/bench`` lists the run and one click on a failure opens that pair
    as a job with the benchmark's config, whose page and scene load."""
    from gegs.bench import runner as R
    from gegs.bench.report import write_report
    from gegs.bench.sources import resolve
    from gegs.data.pairs import save_pair
    from gegs.data.synthetic import make_pair

    pairs = tmp_path / "pairs"
    pairs.mkdir()
    save_pair(pairs / "good.npz", make_pair(overlap=0.7, seed=9330, width=160, height=120))
    save_pair(pairs / "low.npz", make_pair(overlap=0.3, seed=9331, width=160, height=120))
    rep = tmp_path / "run1"
    doc = R.run(resolve([str(pairs)]), ["gegs_coarse", "fpfh_ransac"], json_path=rep / "results.json",
                execute=R._Serial(), config={"estimator": {"min_inliers": 10}})
    write_report(doc, rep)
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto((rep / "index.html").as_uri())
    assert "gegs_coarse" in page.inner_text("table") and "RR 15°/30cm" in page.inner_text("table")
    widths = page.evaluate("[...document.images].map(i => i.complete ? i.naturalWidth : 0)")
    assert len(widths) == 3 and min(widths) > 100, widths
    links = page.locator("#failures a.open")
    assert links.count() >= 2 and "/bench/open?run=run1" in links.first.get_attribute("href")
    page.screenshot(path=str(SCREENSHOTS / "bench_report.png"), full_page=True)
    with running_app(tmp_path / "home", args=("--bench", str(rep))) as base:
        page.goto(f"{base}/bench")
        assert "run1" in page.inner_text("h2")
        link = page.locator("table.failures a.open", has_text="open").first
        tr = link.locator("xpath=ancestor::tr")
        row, pair_id = tr.inner_text(), tr.locator("td").nth(1).inner_text()
        assert ("gegs_coarse" in row or "fpfh_ransac" in row) and pair_id.startswith("pairs/")
        link.click()
        page.wait_for_url("**/?job=*", timeout=60_000)
        job_id = page.url.split("job=")[1].split("&")[0]
        job = wait_done(base, job_id, timeout=180)
        assert job["status"] == "done", job
        if "gegs_coarse" in row:  # the exact config the run used reached the job
            assert job["config"]["estimator"]["min_inliers"] == 10 and job["config"]["fine"]["enabled"] is False
        page.wait_for_selector("#job:not([hidden])", timeout=30_000)
        page.frame_locator("#scene").locator("canvas").first.wait_for(timeout=60_000)
        _wait(lambda: _scene(base, job_id)["clients"] >= 1, what="the opened job's scene to connect")
        # the job runs on the pair the run named, by that name (the timeline's first line names the pair)
        _wait(lambda: f"pair {pair_id}:" in page.inner_text("#timeline"), what="the benchmark pair's name on the page")
        page.screenshot(path=str(SCREENSHOTS / "bench_open_job.png"))
    assert not errors, errors
    page.close()


def test_result_card_export_downloads_the_aligned_source(browser, done_job, tmp_path):
    """The result card's Export group (done jobs only): the "source aligned .ply" link downloads the
    source cloud in the target's frame, named after the job, with the source's point count (Open3D)."""
    import open3d as o3d

    base, job_id = done_job
    n_src = next(p for p in httpx.get(base + "/api/pairs", timeout=60).json() if p["id"] == "demo")["n_src"]
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/?job={job_id}")
    page.wait_for_selector("#metrics #export:not([hidden])", timeout=60_000)
    links = page.locator("#export a[data-export]")
    assert [links.nth(i).get_attribute("data-export") for i in range(links.count())] == [
        "transform.txt", "transform.npy", "source_aligned.ply", "merged.ply", "result.json"]
    link = page.locator("#export a[data-export='source_aligned.ply']")
    assert link.get_attribute("href") == f"/api/jobs/{job_id}/export/source_aligned.ply"
    with page.expect_download(timeout=120_000) as info:
        link.click()
    download = info.value
    assert download.failure() is None, download.failure()
    assert download.suggested_filename == f"{job_id}_source_aligned.ply"
    path = tmp_path / download.suggested_filename
    download.save_as(str(path))
    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == n_src and pc.has_colors(), (len(pc.points), n_src)
    page.locator("#export").scroll_into_view_if_needed()
    page.screenshot(path=str(SCREENSHOTS / "export.png"))
    assert not errors, errors
    page.close()
