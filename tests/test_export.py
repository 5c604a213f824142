"""A done job's exports over real HTTP (``GET /api/jobs/{id}/export/{what}``): the transform as text and
.npy, the aligned source and the merged cloud as PLY (read back with Open3D), the result JSON; and the
errors: unknown job, unknown export, a job not done, a job whose pair is gone."""

from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from conftest import wait_done

from app.pairs import PairStore
from gegs.data.pairs import save_pair
from gegs.geometry.se3 import apply
from gegs.io import read_transform
from gegs.types import Pair, PointCloud

FAST = {"fine": {"enabled": False}}
EXPORTS = ("transform.txt", "transform.npy", "source_aligned.ply", "merged.ply", "result.json")


@pytest.fixture(scope="module")
def done(quiet_app):
    base, home = quiet_app
    r = httpx.post(base + "/api/jobs", json={"pair_id": "demo", "config": FAST}, timeout=60)
    assert r.status_code == 201, r.text
    job = wait_done(base, r.json()["id"], timeout=240)
    assert job["status"] == "done", job
    return base, home, job


def _get(base: str, job_id: str, what: str) -> httpx.Response:
    return httpx.get(f"{base}/api/jobs/{job_id}/export/{what}", timeout=120)


def _json_error(r: httpx.Response, status: int) -> str:
    assert r.status_code == status, (r.status_code, r.text[:300])
    assert r.headers["content-type"].startswith("application/json"), r.headers
    msg = r.json()["error"]
    assert isinstance(msg, str) and msg and "\n" not in msg and "Traceback" not in r.text, msg
    return msg


def _read_ply(tmp_path, name: str, content: bytes):
    import open3d as o3d

    path = tmp_path / name
    path.write_bytes(content)
    pc = o3d.io.read_point_cloud(str(path))
    return np.asarray(pc.points), np.asarray(pc.colors)


def test_exports_of_a_done_job(done, tmp_path):
    base, home, job = done
    jid = job["id"]
    T = np.asarray(job["result"]["transform"], dtype=np.float64)
    pair = PairStore(home).get("demo")  # the pair the server ran, from the same store
    got = {}
    for what in EXPORTS:
        r = _get(base, jid, what)
        assert r.status_code == 200, (what, r.status_code, r.text[:300])
        assert r.headers["content-disposition"] == f'attachment; filename="{jid}_{what}"', (what, r.headers)
        got[what] = r.content

    text = got["transform.txt"].decode()
    assert len(text.strip().splitlines()) == 4 and all(len(line.split()) == 4 for line in text.strip().splitlines())
    assert np.array_equal(read_transform(got["transform.txt"]), T)
    (tmp_path / "T.npy").write_bytes(got["transform.npy"])
    assert np.array_equal(read_transform(str(tmp_path / "T.npy")), T)
    a = np.load(io.BytesIO(got["transform.npy"]), allow_pickle=False)
    assert a.dtype == np.float64 and a.shape == (4, 4) and np.array_equal(a, T)

    xyz, rgb = _read_ply(tmp_path, "src.ply", got["source_aligned.ply"])
    assert got["source_aligned.ply"].startswith(b"ply\nformat binary_little_endian")
    assert xyz.shape == (len(pair.src), 3) and rgb.shape == (len(pair.src), 3)
    assert np.allclose(xyz, apply(T, pair.src.xyz.astype(np.float64)), atol=1e-5)
    assert np.abs(rgb - pair.src.rgb).max() <= 0.5 / 255 + 1e-6

    xyz, rgb = _read_ply(tmp_path, "merged.ply", got["merged.ply"])
    n_t = len(pair.tgt)
    assert xyz.shape == (len(pair.src) + n_t, 3) and rgb.shape == xyz.shape
    assert np.allclose(xyz[:n_t], pair.tgt.xyz, atol=1e-6)  # target first, in its own frame
    assert np.allclose(xyz[n_t:], apply(T, pair.src.xyz.astype(np.float64)), atol=1e-5)

    import json

    assert json.loads(got["result.json"]) == httpx.get(f"{base}/api/jobs/{jid}/result.json").json()
    # nothing left behind in the job's folder (the PLYs went through temporary files there)
    assert not [p.name for p in (home / "jobs" / jid).iterdir() if p.name.startswith(".")]


def test_export_errors(done):
    base, _, job = done
    jid = job["id"]
    msg = _json_error(_get(base, "nope", "transform.txt"), 404)
    assert "nope" in msg
    r = _get(base, jid, "cloud.zip")
    msg = _json_error(r, 404)
    assert all(w in msg for w in EXPORTS) and r.json()["allowed"] == list(EXPORTS), msg
    for bad in ("transform.TXT", "..%2Fjob.json", "source_aligned.pcd", "x" * 300):
        r = _get(base, jid, bad)
        assert r.status_code == 404 and "error" in r.json(), (bad, r.text[:200])
        assert len(r.json()["error"]) < 300
    # a job not done yet (the fine stage on: it runs for a while), then the same job cancelled
    new = httpx.post(base + "/api/jobs", json={"pair_id": "demo"}, timeout=60).json()["id"]
    for what in ("transform.txt", "merged.ply", "result.json"):
        msg = _json_error(_get(base, new, what), 409)
        assert "not done" in msg and new in msg, msg
    assert httpx.delete(f"{base}/api/jobs/{new}").status_code == 200
    assert wait_done(base, new)["status"] == "cancelled"
    msg = _json_error(_get(base, new, "source_aligned.ply"), 409)
    assert "cancelled" in msg and "not done" in msg, msg


def test_export_of_a_job_whose_pair_is_gone(done, tmp_path):
    """The clouds need the pair: once it is deleted they are a 404 saying so; the transform still exports."""
    base, home, _ = done
    demo = PairStore(home).get("demo")
    sub = lambda c: PointCloud(c.xyz[::3].copy(), c.rgb[::3].copy(), c.name)  # noqa: E731
    save_pair(tmp_path / "p.npz", Pair(sub(demo.src), sub(demo.tgt), demo.T_gt, {}, name="small"))
    r = httpx.post(base + "/api/pairs", files={"pair": ("small.npz", (tmp_path / "p.npz").read_bytes())}, timeout=60)
    assert r.status_code in (200, 201), r.text
    pid = r.json()["id"]
    jid = httpx.post(base + "/api/jobs", json={"pair_id": pid, "config": FAST}, timeout=60).json()["id"]
    job = wait_done(base, jid, timeout=240)
    assert job["status"] == "done", job
    r = _get(base, jid, "source_aligned.ply")
    assert r.status_code == 200 and int(r.headers["content-length"]) == len(r.content)
    assert httpx.delete(f"{base}/api/pairs/{pid}").status_code == 200
    msg = _json_error(_get(base, jid, "merged.ply"), 404)
    assert "gone" in msg and pid in msg, msg
    r = _get(base, jid, "transform.txt")
    assert r.status_code == 200
    assert np.array_equal(read_transform(r.content), np.asarray(job["result"]["transform"]))


def test_a_failed_or_short_write_is_an_error_and_leaves_nothing(tmp_path, monkeypatch):
    """The PLY step alone: a writer that fails midway, or one that silently writes too little, is an
    error (the route answers 507), and the temporary file is gone either way."""
    import gegs.io
    from app.routes import export
    from gegs.errors import InputError

    cloud = PointCloud(np.random.default_rng(0).random((100, 3)), np.full((100, 3), 0.5))
    f, size = export._written_ply(tmp_path, cloud)
    assert size == len(f.read()) and not list(tmp_path.iterdir())  # open, already unlinked
    f.close()

    def torn(path, c, binary=True):  # what write_ply raises when the disk fills mid-write
        open(path, "wb").write(b"ply\n" + b"x" * 100)
        raise InputError(str(path), "cannot write file: [Errno 28] No space left on device")

    monkeypatch.setattr(gegs.io, "write_ply", torn)
    with pytest.raises(InputError):
        export._written_ply(tmp_path, cloud)
    assert not list(tmp_path.iterdir())
    monkeypatch.setattr(gegs.io, "write_ply", lambda path, c, binary=True: open(path, "wb").write(b"ply\n"))
    with pytest.raises(OSError, match="shorter"):
        export._written_ply(tmp_path, cloud)
    assert not list(tmp_path.iterdir())


def test_the_route_answers_507_for_a_failed_write(tmp_path, monkeypatch):
    """The route itself, in process with a stand-in job and pair: a write that fails is a JSON 507
    (never a 200 with a partial file, never a 500), and the job's folder keeps nothing."""
    from types import SimpleNamespace

    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    import gegs.io
    from app.routes import export
    from gegs.errors import InputError

    rng = np.random.default_rng(1)
    cloud = lambda n: PointCloud(rng.random((n, 3)), rng.random((n, 3)))  # noqa: E731
    pair = Pair(cloud(50), cloud(70))
    job = SimpleNamespace(id="abc123", status="done", pair_id="p", result={"transform": np.eye(4).tolist()})
    jobs = {"abc123": job}
    app = FastAPI()
    app.include_router(export.router)
    app.state.manager = SimpleNamespace(get=lambda i: jobs[i], pair_loader=lambda i: pair)
    app.state.jobs = SimpleNamespace(dir=lambda i: tmp_path)
    client = TestClient(app)
    r = client.get("/api/jobs/abc123/export/merged.ply")
    assert r.status_code == 200 and r.content.startswith(b"ply\n") and int(r.headers["content-length"]) == len(r.content)

    def full(path, c, binary=True):
        open(path, "wb").write(b"ply\n")
        raise InputError(str(path), "cannot write file: [Errno 28] No space left on device")

    monkeypatch.setattr(gegs.io, "write_ply", full)
    r = client.get("/api/jobs/abc123/export/source_aligned.ply")
    assert r.status_code == 507 and "could not write source_aligned.ply" in r.json()["error"], r.text
    assert "No space left" in r.json()["error"] and str(tmp_path) not in r.json()["error"]  # no server paths
    assert not list(tmp_path.iterdir())
