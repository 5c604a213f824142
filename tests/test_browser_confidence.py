"""Issue #21 in a real browser (Debian's Chromium, headless, through Playwright; fixtures and helpers from
``test_browser``): a correct low-overlap pair shows "registered" with its confidence, and the result card
lists the evidence behind it. (The unrelated pair's "not registered 0.0x" with its reason is
``test_browser.test_a_pair_that_does_not_register_says_so``.)"""

from __future__ import annotations

import time

import httpx
import pytest
import test_browser
from conftest import wait_done
from test_browser import SCREENSHOTS, _label, _wait

from gegs.config import RegistrationConfig
from gegs.data.pairs import save_pair

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.shared_data]
browser = test_browser.browser
done_job = test_browser.done_job


def test_a_correct_low_overlap_pair_shows_registered_with_its_confidence(browser, done_job, shared_data, tmp_path):
    """7-Scenes frames 300 and 400: 29% overlap, 0.8 m apart. The old threshold gate could not call this
    registered whatever the pose (it asked for 30% of the source on the target)."""
    from gegs.data.rgbd import RGBDSequence, make_pair
    from gegs.metrics import rre, rte

    base, _ = done_job
    seq = RGBDSequence.detect(shared_data / "7scenes_redkitchen" / "seq_0_499")
    pair = make_pair(seq, 300, 400)
    assert 0.1 < min(pair.meta["overlap_src"], pair.meta["overlap_tgt"]) < 0.3
    save_pair(tmp_path / "low.npz", pair)
    r = httpx.post(base + "/api/pairs", files={"pair": ("low.npz", (tmp_path / "low.npz").read_bytes())}, timeout=120)
    assert r.status_code == 201, r.text
    jid = httpx.post(base + "/api/jobs", json={"pair_id": r.json()["id"]}, timeout=60).json()["id"]
    job = wait_done(base, jid, timeout=400)
    res = job["result"]
    assert job["status"] == "done" and res["details"]["matcher"] == "learned", job
    T = res["transform"]
    import numpy as np

    assert rre(np.array(T), pair.T_gt) < 15 and rte(np.array(T), pair.T_gt) < 0.3  # the pose is right ...
    conf = job["outcome"]["confidence"]
    assert job["outcome"]["label"] == "registered" and conf >= RegistrationConfig().estimator.min_confidence
    assert res["iterations"], "the fine stage refined the pose"
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/?job={jid}")
    _wait(lambda: page.inner_text("#job-status") == f"registered {conf:.2f}", timeout=60,
          what="the header to say registered with the confidence")
    item = page.locator(f"#jobs li[data-job='{jid}'] .status")
    assert item.inner_text() == f"registered {conf:.2f}" and _label(item.inner_text()) == "registered"
    _wait(lambda: "evidence" in page.inner_text("#metrics"), timeout=60, what="the result card")
    card = page.inner_text("#metrics")
    ev = res["details"]["evidence"]
    assert f"{ev['n_inliers']} inliers" in card and f"in {ev['patches']} patch pairs" in card
    assert "within 1 and" in card and "next-best other pose" in card
    # the uploaded pair file says its clouds are camera-frame scans: the free space was read and is shown
    assert ev["free_space"] is not None and f"free space: {round(100 * ev['free_space'])}% of a scan" in card
    evf = res["details"]["evidence_final"]  # the fine stage ran: its pose's evidence is shown beside
    assert "evidence (refined pose)" in card and f"{evf['n_inliers']} inliers" in card
    assert f"registered {conf:.2f}: {res['reason']}" in card
    assert not errors, errors
    time.sleep(1.0)
    page.screenshot(path=str(SCREENSHOTS / "low_overlap_registered.png"))
    page.close()
