"""The debugger's JSON API over real HTTP: uvicorn in a subprocess on a free port, httpx as the client."""

from __future__ import annotations

import io
import json
import os

import httpx
import numpy as np
import pytest
from conftest import running_app, wait_done

from gegs.data.pairs import load_pair, save_pair
from gegs.io import write_cloud
from gegs.types import Pair, PointCloud

CAP_MB = 1
FAST = {"fine": {"enabled": False}}
PAIR = "pairs/icl_lr1_f0000_f0004_clean.npz"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("home"), env={"GEGS_MAX_UPLOAD_MB": str(CAP_MB)}) as base:
        yield base


@pytest.fixture(scope="module")
def small_pair(shared_data):
    pair = load_pair(shared_data / PAIR)
    sub = lambda c: PointCloud(c.xyz[::4].copy(), None if c.rgb is None else c.rgb[::4].copy(), c.name)  # noqa: E731
    return Pair(sub(pair.src), sub(pair.tgt), pair.T_gt, dict(pair.meta), name=pair.name)


def sse_events(base: str, job_id: str, last_event_id: str | None = None) -> list[dict]:
    headers = {"Last-Event-ID": last_event_id} if last_event_id is not None else {}
    out, cur = [], {}
    with httpx.stream("GET", f"{base}/api/jobs/{job_id}/events", headers=headers, timeout=120) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line == "":
                if "data" in cur:
                    out.append(cur)
                cur = {}
            elif line.startswith(":"):
                continue
            else:
                key, _, value = line.partition(":")
                cur[key] = value[1:] if value.startswith(" ") else value
    return out


def test_health_and_demo_listed(server):
    assert httpx.get(server + "/api/health").json()["status"] == "ok"
    pairs = httpx.get(server + "/api/pairs", timeout=60).json()
    demo = next(p for p in pairs if p["id"] == "demo")
    assert demo["source"] == "demo" and demo["n_src"] > 1000 and demo["has_gt"]
    assert set(demo) >= {"id", "name", "n_src", "n_tgt", "has_gt", "source"}


def test_upload_src_tgt(server, small_pair, tmp_path):
    write_cloud(tmp_path / "s.ply", small_pair.src)
    write_cloud(tmp_path / "t.ply", small_pair.tgt)
    T = "\n".join(" ".join(f"{v:.12g}" for v in row) for row in small_pair.T_gt)
    r = httpx.post(server + "/api/pairs", data={"T_gt": T},
                   files={"src": ("s.ply", (tmp_path / "s.ply").read_bytes()),
                          "tgt": ("t.PLY", (tmp_path / "t.ply").read_bytes())})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    listed = {p["id"]: p for p in httpx.get(server + "/api/pairs").json()}
    assert listed[pid]["n_src"] == len(small_pair.src) and listed[pid]["has_gt"]
    assert listed[pid]["source"] == "upload"


def test_upload_pair_npz(server, small_pair, tmp_path):
    save_pair(tmp_path / "p.npz", small_pair)
    r = httpx.post(server + "/api/pairs", files={"pair": ("mine.npz", (tmp_path / "p.npz").read_bytes())})
    assert r.status_code == 201, r.text
    listed = {p["id"]: p for p in httpx.get(server + "/api/pairs").json()}
    assert listed[r.json()["id"]]["name"] == "mine"


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_malformed_uploads(server, small_pair, tmp_path):
    write_cloud(tmp_path / "s.ply", small_pair.src)
    good = (tmp_path / "s.ply").read_bytes()
    pts = np.random.default_rng(0).random((100, 3))
    nan = np.full((100, 3), np.nan)
    nan[::2] = np.inf
    lying = b"ply\nformat ascii 1.0\nelement vertex 1000\nproperty float x\nproperty float y\n" \
            b"property float z\nend_header\n0 0 0\n1 1 1\n"
    cases = {
        "empty": {"src": ("a.ply", b""), "tgt": ("b.ply", good)},
        "truncated": {"src": ("a.ply", good[: len(good) // 2]), "tgt": ("b.ply", good)},
        "garbage": {"src": ("a.ply", os.urandom(5000)), "tgt": ("b.ply", good)},
        "lying header": {"src": ("a.ply", lying), "tgt": ("b.ply", good)},
        "nan/inf": {"src": ("a.npy", _npy(nan)), "tgt": ("b.ply", good)},
        "one point": {"src": ("a.npy", _npy(pts[:1])), "tgt": ("b.ply", good)},
        "npz missing keys": {"pair": ("p.npz", _npz_bytes(src_xyz=pts))},
        "unsupported suffix": {"src": ("a.exe", good), "tgt": ("b.ply", good)},
        "traversal garbage": {"src": ("../../etc/x.ply", b"not a ply"), "tgt": ("b.ply", good)},
        "only src": {"src": ("a.ply", good)},
    }
    for what, files in cases.items():
        r = httpx.post(server + "/api/pairs", files=files)
        assert r.status_code in (400, 422), (what, r.status_code, r.text)
        msg = r.json()["error"]
        assert isinstance(msg, str) and msg and "\n" not in msg, (what, msg)
        assert "/upload-" not in msg and "/tmp" not in msg, (what, msg)  # no server-side paths
        if what in ("truncated", "garbage", "lying header", "nan/inf", "one point"):
            assert "upload 'src'" in msg and "a." in msg, (what, msg)  # names the field and the user's file
    r = httpx.post(server + "/api/pairs", files={"src": ("a.ply", good), "tgt": ("b.ply", good)},
                   data={"T_gt": "1 2 3"})
    assert r.status_code == 400 and "transform" in r.json()["error"]
    r = httpx.post(server + "/api/pairs", data={"x": "1"})
    assert r.status_code == 400 and "no point clouds" in r.json()["error"]
    # a traversal name is reduced to its suffix: read fine, nothing written outside
    r = httpx.post(server + "/api/pairs", files={"src": ("../../../x.ply", good), "tgt": ("..\\..\\y.ply", good)})
    assert r.status_code == 201, r.text
    assert httpx.get(server + "/api/health").status_code == 200


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def test_oversize_413(server):
    big = b"x" * int(CAP_MB * 1.5 * (1 << 20))
    r = httpx.post(server + "/api/pairs", files={"src": ("a.ply", big), "tgt": ("b.ply", b"y")})
    assert r.status_code == 413 and "too large" in r.json()["error"]

    def chunks():  # a valid multipart start, then a file part that never ends (no Content-Length)
        yield b'--abc\r\nContent-Disposition: form-data; name="src"; filename="a.ply"\r\n\r\n'
        for _ in range(24):
            yield b"z" * 65536
        yield b"\r\n--abc--\r\n"

    r = httpx.post(server + "/api/pairs", content=chunks(),
                   headers={"content-type": "multipart/form-data; boundary=abc"})
    assert r.status_code == 413 and "too large" in r.json()["error"]
    assert httpx.get(server + "/api/health").status_code == 200


@pytest.mark.slow  # > 30 s: make test-slow (CI runs it)
def test_job_poll_and_sse(server):
    r = httpx.post(server + "/api/jobs", json={"pair_id": "demo", "config": FAST}, timeout=60)
    assert r.status_code == 201, r.text
    jid = r.json()["id"]
    events = sse_events(server, jid)  # joins while running (or late): replays from the start
    job = wait_done(server, jid)
    assert job["status"] == "done", job
    T = np.asarray(job["result"]["transform"])
    assert T.shape == (4, 4)
    assert events[0]["event"] == "PairLoaded" and events[-1]["event"] == "Finished"
    ids = [int(e["id"]) for e in events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert json.loads(events[-1]["data"])["type"] == "Finished"
    mid = ids[len(ids) // 2]
    later = sse_events(server, jid, last_event_id=str(mid))
    assert [int(e["id"]) for e in later] == [i for i in ids if i > mid]
    assert any(j["id"] == jid for j in httpx.get(server + "/api/jobs").json())


def test_job_errors(server):
    r = httpx.post(server + "/api/jobs", json={"pair_id": "nope"})
    assert r.status_code == 404 and "error" in r.json()
    r = httpx.post(server + "/api/jobs", json={"pair_id": "demo", "config": {"no_such_key": 1}})
    assert r.status_code == 422 and r.json()["error"]
    r = httpx.post(server + "/api/jobs", json={"config": {}})
    assert r.status_code == 422
    for method, path in [("GET", "/api/jobs/nope"), ("DELETE", "/api/jobs/nope"),
                         ("GET", "/api/jobs/nope/events"), ("GET", "/api/jobs/nope/iterations/1")]:
        r = httpx.request(method, server + path)
        assert r.status_code == 404 and "nope" in r.json()["error"], (method, path, r.text)


def test_fine_iterations_and_cancel(server):
    jid = httpx.post(server + "/api/jobs", json={"pair_id": "demo"}, timeout=60).json()["id"]
    victim = httpx.post(server + "/api/jobs", json={"pair_id": "demo"}, timeout=60).json()["id"]
    r = httpx.delete(f"{server}/api/jobs/{victim}")
    assert r.status_code == 200 and r.json()["id"] == victim
    assert wait_done(server, victim)["status"] == "cancelled"
    job = wait_done(server, jid)
    assert job["status"] == "done", job
    it = httpx.get(f"{server}/api/jobs/{jid}/iterations/1")
    assert it.status_code == 200, it.text
    body = it.json()
    assert np.asarray(body["pose"]).shape == (4, 4) and "total" in body["losses"]
    assert httpx.get(f"{server}/api/jobs/{jid}/iterations/{body['n_iterations'] + 1}").status_code == 404


def _rerun_exe() -> str:
    from app.rerun_viewer import rerun_binary

    exe = rerun_binary()
    assert exe, "the rerun CLI ships with rerun-sdk"
    return exe


def test_fine_job_artifacts(server, tmp_path):
    """A full job (fine stage, renders): every refinement step streamed, renders as PNG, a complete
    .rrd that rerun verifies, the result JSON and the viser scene with the whole pose history."""
    import subprocess

    from PIL import Image

    jid = httpx.post(server + "/api/jobs", json={"pair_id": "demo"}, timeout=60).json()["id"]
    events = sse_events(server, jid)
    job = wait_done(server, jid)
    assert job["status"] == "done", job
    n_it = len(job["result"]["iterations"])
    steps = [json.loads(e["data"]) for e in events if e["event"] == "RefineStep"]
    assert n_it >= 2 and [s["iteration"] for s in steps] == list(range(1, n_it + 1))
    views = [json.loads(e["data"]) for e in events if e["event"] == "RenderViews"]
    assert len(views) == 1 and len(views[0]["names"]) >= 1
    # large arrays travel packed (base64 float32), and unpack to the cloud's shape
    pl = json.loads(events[0]["data"])
    from gegs.events import unpack_array

    assert unpack_array(pl["src_xyz"]).shape[1] == 3

    it = httpx.get(f"{server}/api/jobs/{jid}/iterations/{n_it}").json()
    assert set(it["renders"]) == set(views[0]["names"])
    r = httpx.get(server + it["renders"]["view0"]["src"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = np.asarray(Image.open(io.BytesIO(r.content)))
    assert img.shape == (views[0]["height"], views[0]["width"], 3) and img.std() > 0
    assert httpx.get(f"{server}/api/jobs/{jid}/renders/..%2Fjob.json").status_code == 404
    assert httpx.get(f"{server}/api/jobs/{jid}/renders/0001_view0_xxx.png").status_code == 404

    r = httpx.get(f"{server}/api/jobs/{jid}/recording.rrd")
    viewer = httpx.get(f"{server}/api/viewer").json()["rerun"]
    allowed = f"http://127.0.0.1:{viewer['web_port']}" if viewer else None  # the rerun viewer's origin only
    assert r.status_code == 200 and r.headers.get("access-control-allow-origin") == allowed
    assert r.headers["x-recording-complete"] == "true"
    rrd = tmp_path / "job.rrd"
    rrd.write_bytes(r.content)
    out = subprocess.run([_rerun_exe(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr

    res = httpx.get(f"{server}/api/jobs/{jid}/result.json")
    assert res.status_code == 200 and np.allclose(res.json()["transform"], job["result"]["transform"])

    sc = httpx.get(f"{server}/api/jobs/{jid}/scene", timeout=60).json()
    assert sc["status"] == "done" and sc["n_steps"] >= 3 + n_it and sc["shown"] == sc["n_steps"] - 1
    assert sc["steps"][0].startswith("input") and np.allclose(sc["src_pose"], job["result"]["transform"])
    page = httpx.get(sc["url"])  # the viser client is served by the job's own server
    assert page.status_code == 200 and "<html" in page.text.lower()
    r = httpx.post(f"{server}/api/jobs/{jid}/scene/step", json={"step": 1})
    assert r.status_code == 200 and r.json()["shown"] == 1 and r.json()["shown_label"].startswith("coarse")
    assert httpx.post(f"{server}/api/jobs/{jid}/scene/step", json={"step": 999}).status_code == 422

    again = httpx.post(f"{server}/api/jobs/{jid}/rerun")
    assert again.status_code == 201 and again.json()["id"] != jid
    assert wait_done(server, again.json()["id"])["status"] == "done"


def test_two_concurrent_jobs_and_queued_recording(server):
    ids = [httpx.post(server + "/api/jobs", json={"pair_id": "demo"}, timeout=60).json()["id"] for _ in range(3)]
    r = httpx.get(f"{server}/api/jobs/{ids[2]}/recording.rrd")  # two workers busy: the third is queued
    assert r.status_code == 409 and "complete when it ends" in r.json()["error"]
    jobs = [wait_done(server, i, timeout=240) for i in ids]
    assert [j["status"] for j in jobs] == ["done"] * 3, [j.get("error") for j in jobs]
    a, b = jobs[0], jobs[1]
    assert a["started"] < b["finished"] and b["started"] < a["finished"]  # they ran at the same time
    for j in jobs:
        assert httpx.get(f"{server}/api/jobs/{j['id']}/recording.rrd").status_code == 200


def test_live_rerun_viewer(server):
    v = httpx.get(server + "/api/viewer").json()
    assert v["rerun"] is not None, v
    web = v["rerun"]["web_url"]
    assert web.startswith("http://127.0.0.1:") and "rerun%2Bhttp" in web
    assert httpx.get(f"http://127.0.0.1:{v['rerun']['web_port']}/", timeout=10).status_code == 200


def test_scene_survives_restart(tmp_path):
    """A finished job's scene is rebuilt from its stored events (renders from the PNGs) after a restart."""
    home = tmp_path / "home"
    env = {"GEGS_RERUN_VIEWER": "0"}
    with running_app(home, env=env) as base:
        jid = httpx.post(base + "/api/jobs", json={"pair_id": "demo"}, timeout=60).json()["id"]
        assert wait_done(base, jid)["status"] == "done"
        before = httpx.get(f"{base}/api/jobs/{jid}/scene", timeout=60).json()
        assert httpx.get(base + "/api/viewer").json()["rerun"] is None
    with running_app(home, env=env) as base:
        after = httpx.get(f"{base}/api/jobs/{jid}/scene", timeout=60).json()
        assert after["steps"] == before["steps"] and after["status"] == "done"
        assert np.allclose(after["src_pose"], before["src_pose"])
        assert httpx.get(f"{base}/api/jobs/{jid}/recording.rrd").status_code == 200
