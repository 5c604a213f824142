"""The debugger server under hostile input, load and faults (issue #12), over real HTTP.

Each test reproduces one defect the probe found; the server must stay healthy (``/api/health``
under 0.5 s) while the hostile request is handled, and answer with the JSON one-liner."""

from __future__ import annotations

import io
import os
import signal
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import Health, assert_responsive, running_app, running_app_process, wait_done

from gegs.data.pairs import save_pair
from gegs.data.synthetic import make_pair

FAST = {"matcher": "fpfh", "fine": {"enabled": False}}


@pytest.fixture(scope="module")
def home(tmp_path_factory) -> Path:
    h = tmp_path_factory.mktemp("home")
    stale = h / "tmp" / "upload-crashed"  # what an upload cut short by a crash leaves behind
    stale.mkdir(parents=True)
    (stale / "src.ply").write_bytes(b"x" * 1000)
    return h


@pytest.fixture(scope="module")
def server(home):
    with running_app(home, env={"GEGS_JOB_TIMEOUT": "8", "GEGS_RERUN_VIEWER": "0"}) as base:
        yield base


@pytest.fixture(scope="module")
def tiny_pair_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pair") / "tiny.npz"
    save_pair(path, make_pair(overlap=0.5, seed=3, width=96, height=72, voxel=0.05))
    return path


def assert_json_error(r: httpx.Response, status: int, *needles: str) -> str:
    assert r.status_code == status, (r.status_code, r.text[:300])
    msg = r.json()["error"]
    assert isinstance(msg, str) and "\n" not in msg and len(msg) < 700, msg
    for n in needles:
        assert n in msg, msg
    return msg


def test_stale_upload_folders_are_cleaned_at_start_up(server, home):
    assert not (home / "tmp" / "upload-crashed").exists()


def test_a_huge_ply_header_token_is_refused_at_once_and_the_server_stays_responsive(server):
    body = b"ply\nformat ascii 1.0\n" + b"comment ok\n" + b"x" * 40_000 + b" 1\nend_header\n"
    with Health(server) as h:
        t0 = time.perf_counter()
        r = httpx.post(server + "/api/pairs", files={"src": ("a.ply", body), "tgt": ("b.ply", body)}, timeout=60)
        took = time.perf_counter() - t0
    assert_json_error(r, 400, "upload 'src' (a.ply)")
    assert took < 5.0, took
    assert_responsive(h)


def test_a_compressed_bomb_is_refused_before_it_inflates(server, tmp_path):
    """290 KB of npz that inflates to 25M points (1.66 GB of server memory before)."""
    import psutil

    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, src_xyz=np.zeros((25_000_000, 3), np.float32), tgt_xyz=np.zeros((10, 3), np.float32))
    assert bomb.stat().st_size < 1_000_000
    proc = next(p for p in psutil.process_iter(["cmdline"]) if p.info["cmdline"] and str(server.rsplit(":", 1)[1])
                in p.info["cmdline"])
    rss0 = proc.memory_info().rss
    with Health(server) as h:
        t0 = time.perf_counter()
        r = httpx.post(server + "/api/pairs", files={"pair": ("bomb.npz", bomb.read_bytes())}, timeout=60)
        took = time.perf_counter() - t0
    assert_json_error(r, 400, "too many points", "GEGS_MAX_POINTS")
    assert took < 5.0, took
    assert_responsive(h)
    assert proc.memory_info().rss - rss0 < 200 * 2**20


def test_a_home_that_cannot_be_written_gives_json_errors_and_no_ghosts(server, home, tiny_pair_file):
    """Read-only or full home at runtime: uploads and submits answer the JSON one-liner (5xx), and the
    pair and job lists are unchanged (before: plain-text 500s and a job stuck "queued")."""
    import shutil

    jobs_before = httpx.get(server + "/api/jobs").json()
    pairs_before = httpx.get(server + "/api/pairs").json()
    def blocked(name: str):  # a file where the folder was: every write under it fails
        shutil.move(home / name, home / f"{name}.aside")
        (home / name).write_text("not a folder")

    def restored(name: str):
        (home / name).unlink()
        shutil.move(home / f"{name}.aside", home / name)

    blocked("pairs")
    try:
        r = httpx.post(server + "/api/pairs", files={"pair": ("t2.npz", tiny_pair_file.read_bytes())}, timeout=60)
        assert r.status_code >= 500 and "could not" in r.json()["error"], r.text
    finally:
        restored("pairs")
    blocked("jobs")
    try:
        r = httpx.post(server + "/api/jobs", json={"pair_id": "demo", "config": FAST}, timeout=30)
        assert_json_error(r, 507, "could not create the job's files")
        assert len(httpx.get(server + "/api/jobs").json()) == len(jobs_before)
    finally:
        restored("jobs")
    assert [p["id"] for p in httpx.get(server + "/api/pairs").json()] == [p["id"] for p in pairs_before]


def test_a_field_named_backslash_one_is_a_400_not_a_500(server):
    r = httpx.post(server + "/api/pairs", files={"src": ("a.ply", b"ply\nnot a header"), "tgt": ("b.ply", b"ply\n"),
                                                 "\\1": ("c.ply", b"ply\n")}, timeout=30)
    assert_json_error(r, 400)


def test_every_body_is_capped(server):
    big = b'{"pair_id": "demo", "config": {"x": "' + b"a" * (3 << 20) + b'"}}'
    with Health(server) as h:
        r = httpx.post(server + "/api/jobs", content=big, headers={"content-type": "application/json"}, timeout=30)
    assert_json_error(r, 413, "request body too large")
    assert_responsive(h)

    def chunks():  # no Content-Length: counted as it arrives
        for _ in range(40):
            yield b"a" * (128 << 10)

    r = httpx.post(server + "/api/jobs/nope/scene/step", content=chunks(), headers={"content-type": "application/json"},
                   timeout=30)
    assert_json_error(r, 413)


def test_config_values_are_bounded(server):
    r = httpx.post(server + "/api/jobs", json={"pair_id": "demo", "config": {
        "fine": {"levels": [0.0001], "iterations": [1_000_000_000], "tolerance": 0}}}, timeout=30)
    assert_json_error(r, 422, "fine.levels")
    r = httpx.post(server + "/api/jobs", json={"pair_id": "demo", "config": {"model": {"weights": "/etc/passwd"}}},
                   timeout=30)
    assert_json_error(r, 422, "model.weights")
    assert not any(j["pair_id"] == "demo" and j["status"] == "queued" for j in httpx.get(server + "/api/jobs").json())


def test_a_job_past_the_wall_time_limit_ends_failed_with_that_reason(server):
    long_fine = {"matcher": "fpfh", "fine": {"levels": [0.02] * 6, "iterations": [500] * 6, "tolerance": 0,
                                             "photometric": "on", "photo_levels": "all"}}
    jid = httpx.post(server + "/api/jobs", json={"pair_id": "demo", "config": long_fine}, timeout=30).json()["id"]
    job = wait_done(server, jid)
    assert job["status"] == "failed" and "time limit of 8 s" in job["error"], job
    assert job["outcome"]["label"] == "failed"
    assert job["finished"] - job["started"] < 40


def test_unknown_routes_and_methods_answer_the_json_one_liner(server):
    assert_json_error(httpx.get(server + "/nope"), 404)
    assert_json_error(httpx.get(server + "/api/nope"), 404)
    assert_json_error(httpx.put(server + "/api/pairs"), 405)
    # a stream's own checks answer before the stream starts (raised inside it, they cut the stream)
    jid = httpx.post(server + "/api/jobs", json={"pair_id": "demo", "config": FAST}, timeout=30).json()["id"]
    assert_json_error(httpx.get(f"{server}/api/jobs/{jid}/events?arrays=bad"), 422, "arrays")


def test_host_header_and_cross_origin_requests_are_refused(server, tiny_pair_file):
    # DNS rebinding: a page on evil.example resolving to 127.0.0.1 sends Host: evil.example
    assert_json_error(httpx.get(server + "/api/pairs", headers={"host": "evil.example:80"}), 400, "Host")
    assert_json_error(httpx.get(server + "/api/pairs", headers={"host": "127.evil.example"}), 400, "Host")
    assert httpx.get(server + "/api/pairs", headers={"host": "localhost"}).status_code == 200
    # a cross-site form upload and a body-less cross-site POST
    evil = {"origin": "http://evil.example"}
    r = httpx.post(server + "/api/pairs", files={"pair": ("p.npz", tiny_pair_file.read_bytes())}, headers=evil)
    assert_json_error(r, 403, "cross-origin")
    assert_json_error(httpx.post(server + "/api/jobs/abc/rerun", headers=evil), 403)
    assert_json_error(httpx.post(server + "/api/jobs/abc/rerun", headers={"sec-fetch-site": "cross-site"}), 403)
    # the page's own origin passes (then 404: no such job)
    own = {"origin": server}
    assert httpx.post(server + "/api/jobs/abc/rerun", headers=own).status_code == 404
    # the scene WebSocket relay checks Origin too
    from websockets.sync.client import connect

    ws_url = server.replace("http", "ws") + "/api/jobs/abc/scene/ws"
    with pytest.raises(Exception) as e:
        with connect(ws_url, additional_headers={"Origin": "http://evil.example"}, open_timeout=10) as ws:
            ws.recv(timeout=5)
    assert "403" in str(e.value) or "1008" in str(e.value) or "rejected" in str(e.value).lower(), e.value


def test_pairs_are_deduplicated_and_can_be_deleted(server, tiny_pair_file):
    data = tiny_pair_file.read_bytes()
    r1 = httpx.post(server + "/api/pairs", files={"pair": ("tiny.npz", data)}, timeout=60)
    r2 = httpx.post(server + "/api/pairs", files={"pair": ("again.npz", data)}, timeout=60)
    assert r1.status_code == 201 and r2.status_code == 200
    assert r1.json()["id"] == r2.json()["id"] and r2.json()["existing"] is True
    pid = r1.json()["id"]
    assert [p["name"] for p in httpx.get(server + "/api/pairs").json() if p["id"] == pid] == ["tiny"]
    assert httpx.delete(f"{server}/api/pairs/{pid}").json() == {"id": pid, "deleted": True}
    assert pid not in [p["id"] for p in httpx.get(server + "/api/pairs").json()]
    assert_json_error(httpx.delete(f"{server}/api/pairs/{pid}"), 404)
    assert_json_error(httpx.delete(f"{server}/api/pairs/demo"), 409, "only uploaded pairs")


def test_fifty_event_streams_do_not_starve_small_routes(server, tiny_pair_file):
    pid = httpx.post(server + "/api/pairs", files={"pair": ("tiny.npz", tiny_pair_file.read_bytes())},
                     timeout=60).json()["id"]
    # one job first: on a fresh checkout its first run compiles Numba kernels, which holds the GIL for
    # seconds; that cold start is not what this test measures
    warm = httpx.post(server + "/api/jobs", json={"pair_id": pid, "config": FAST}, timeout=30).json()["id"]
    assert wait_done(server, warm)["status"] == "done"
    assert httpx.get(f"{server}/api/jobs/{warm}/events?arrays=shapes", timeout=60).status_code == 200
    jid = httpx.post(server + "/api/jobs", json={"pair_id": pid, "config": FAST}, timeout=30).json()["id"]
    got: list[int] = []
    stop = threading.Event()

    def watch():
        with httpx.stream("GET", f"{server}/api/jobs/{jid}/events?arrays=shapes", timeout=120) as r:
            n = 0
            for line in r.iter_lines():
                n += line.startswith("event:")
                if stop.is_set():
                    break
            got.append(n)

    # a second job, queued behind nothing: the streams must not slow it to a crawl either
    watchers = [threading.Thread(target=watch, daemon=True) for _ in range(50)]
    with Health(server) as h:
        for t in watchers:
            t.start()
        for t in watchers:
            t.join(120)
    stop.set()
    assert len(got) == 50 and min(got) >= 3, got  # every stream got the events, through Finished
    job = httpx.get(f"{server}/api/jobs/{jid}").json()
    assert job["status"] == "done", (job["error"], job["started"] - job["created"], job["finished"] - job["started"])
    # Before: health queued behind the streams' worker threads (p99 2.2 s, max 6 s). Now typical answers
    # take milliseconds (p99 0.17 s warm, benchmarks/hostile_probe.py); on a fresh checkout, single
    # answers reach 0.5-0.8 s while the process still imports and compiles for the first time.
    assert_responsive(h)


def test_the_page_s_stream_carries_shapes_not_clouds(server):
    jobs = [j for j in httpx.get(server + "/api/jobs").json() if j["status"] == "done"]
    assert jobs
    jid = jobs[0]["id"]
    full = httpx.get(f"{server}/api/jobs/{jid}/events", timeout=60).content
    light = httpx.get(f"{server}/api/jobs/{jid}/events?arrays=shapes", timeout=60).content
    assert b'"base64"' in full and b'"base64"' not in light and b'"shape"' in light
    assert len(light) < len(full) / 5


def test_a_token_guards_everything_but_health(tmp_path):
    with running_app(tmp_path, env={"GEGS_TOKEN": "s3cret-token", "GEGS_RERUN_VIEWER": "0"}) as base:
        assert httpx.get(base + "/api/health").status_code == 200
        assert_json_error(httpx.get(base + "/api/pairs"), 401, "access token")
        assert_json_error(httpx.get(base + "/api/pairs", headers={"authorization": "Bearer wrong"}), 401)
        assert httpx.get(base + "/api/pairs", headers={"authorization": "Bearer s3cret-token"}).status_code == 200
        # the printed URL: the first visit keeps the token as a cookie and drops it from the address
        r = httpx.get(base + "/?token=s3cret-token&job=x", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/?job=x"
        cookie = r.headers["set-cookie"]
        assert "gegs_token=s3cret-token" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        with httpx.Client(base_url=base, cookies={"gegs_token": "s3cret-token"}) as c:
            assert c.get("/api/pairs").status_code == 200 and c.get("/").status_code == 200
        # any Host is fine with a token (a shared host's name), the token is what counts
        assert httpx.get(base + "/api/pairs", headers={"host": "gpu-box.lan:8000",
                                                       "authorization": "Bearer s3cret-token"}).status_code == 200


@pytest.mark.slow
def test_soak_thirty_jobs_with_twenty_streams_then_threads_and_memory_flat_and_sigterm_leaves_no_child(
        tmp_path, tiny_pair_file):
    """30 jobs through the API with 20 SSE clients attached, then the server's thread count and RSS are
    back near where they were after the first job; SIGTERM leaves no child process."""
    import psutil

    args = ("--keep-scenes", "1")
    with running_app_process(tmp_path, env={"GEGS_RERUN_VIEWER": "1"}, args=args) as (base, proc):
        server = psutil.Process(proc.pid)
        pid = httpx.post(base + "/api/pairs", files={"pair": ("tiny.npz", tiny_pair_file.read_bytes())},
                         timeout=60).json()["id"]

        def run_job(watchers: int) -> None:
            jid = httpx.post(base + "/api/jobs", json={"pair_id": pid, "config": FAST}, timeout=30).json()["id"]
            threads = [threading.Thread(target=lambda: httpx.get(f"{base}/api/jobs/{jid}/events?arrays=shapes",
                                                                 timeout=120), daemon=True) for _ in range(watchers)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(120)
            job = httpx.get(f"{base}/api/jobs/{jid}").json()
            assert job["status"] == "done", (job["error"], job["started"] - job["created"], job["finished"] - job["started"])

        def names() -> Counter:
            """The server's threads by their OS name (Rust threads name themselves; Python ones read 'python')."""
            out = Counter()
            for task in Path(f"/proc/{proc.pid}/task").iterdir():
                try:
                    out[(task / "comm").read_text().strip()] += 1
                except OSError:  # the thread ended while listed
                    pass
            return out

        def settle() -> tuple[int, float, Counter]:
            """The thread count once idle. AnyIO's worker threads (the server's short blocking calls) idle out
            after 10 s, but are only stopped by the next blocking call (the pool prunes itself on use): so wait
            11 s, make one such call (a sync route), and count once the stopped ones have ended."""
            time.sleep(11)
            assert httpx.get(base + "/api/pairs", timeout=30).status_code == 200
            time.sleep(1)
            return server.num_threads(), server.memory_info().rss / 2**20, names()

        # CI saw 21 -> 26 over 28 jobs when counted 11 s after the last request: those were AnyIO's idle
        # worker threads (up to 40), which settle() now prunes. Pools that grow on demand up to a bound may
        # still fill during the first jobs; a leak is growth that goes on, so the count after 10 jobs is
        # compared with the count after 30: a thread per job would show as +20.
        for _ in range(10):
            run_job(20)
        threads0, rss0, names0 = settle()
        for _ in range(20):
            run_job(20)
        threads1, rss1, names1 = settle()
        grew = {k: names1[k] - names0[k] for k in names1 | names0 if names1[k] != names0[k]}
        print(f"soak: threads {threads0} -> {threads1}, RSS {rss0:.0f} -> {rss1:.0f} MB, by name: {dict(names1)}")
        if threads1 > threads0 + 2:  # what the extra threads run: the server dumps its stacks on SIGUSR1
            proc.send_signal(signal.SIGUSR1)
            time.sleep(1)
            proc.log.seek(0)
            dump = proc.log.read().decode(errors="replace")
            print(dump[dump.rfind("Current thread") - 20000:])
        assert threads1 <= threads0 + 2, (threads0, threads1, grew)
        assert rss1 <= rss0 + max(120.0, 0.25 * rss0), (rss0, rss1)
        children = server.children(recursive=True)
        proc.terminate()
        proc.wait(30)
        time.sleep(0.5)
        alive = [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
        assert not alive, [c.cmdline() for c in alive]


def test_an_interrupted_job_s_stream_ends_with_failed(tmp_path):
    from app.jobs import JobStore

    store = JobStore(tmp_path)
    job = store.create("demo", {})
    job.status = "running"
    store.save(job)
    store.append_event(job.id, 0, {"type": "PairLoaded", "x": 1})
    with open(store.dir(job.id) / "events.jsonl", "a") as f:
        f.write('{"seq": 1, "type": "Coarse')  # a write the stop cut short
    with running_app(tmp_path, env={"GEGS_RERUN_VIEWER": "0"}) as base:
        j = httpx.get(f"{base}/api/jobs/{job.id}").json()
        assert j["status"] == "failed" and j["error"] == "interrupted"
        with httpx.stream("GET", f"{base}/api/jobs/{job.id}/events", timeout=30) as r:
            blocks = [b for b in "".join(r.iter_text()).split("\n\n") if b.strip()]
        last = dict(line.split(": ", 1) for line in blocks[-1].splitlines())
        assert last["event"] == "Failed" and '"error": "interrupted"' in last["data"], blocks[-1]
        assert blocks[0].startswith("event: PairLoaded")  # the torn line is skipped, the rest kept


def test_the_job_list_is_unchanged_by_a_submit_that_cannot_be_saved(tmp_path):
    """A read-only or full home: the submit is a JSON 507 and leaves no ghost job "queued"."""
    from app.jobs import JobManager, JobStore, StorageError
    from app.pairs import PairStore

    store = JobStore(tmp_path)
    pairs = PairStore(tmp_path)
    mgr = JobManager(store, pair_loader=pairs.get, workers=1)
    try:
        blocker = tmp_path / "blocked"
        blocker.write_text("a file where the jobs folder should be")
        store.root = blocker / "jobs"  # every mkdir under it fails, as on a read-only or full disk
        with pytest.raises(StorageError, match="could not create the job's files"):
            mgr.submit("demo", FAST)
        assert store.list() == []
    finally:
        mgr.shutdown()


def test_a_job_whose_events_cannot_be_saved_ends_failed_not_done(tmp_path):
    """Disk full mid-job: the job stops and ends "failed" with the reason; nothing claims a result."""
    import errno

    from app.jobs import JobManager, JobStore
    from app.pairs import PairStore

    class FullDisk(JobStore):
        writes = 0

        def append_event(self, job_id, seq, event):
            FullDisk.writes += 1
            if FullDisk.writes > 2:  # the disk fills after two events
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().append_event(job_id, seq, event)

    store = FullDisk(tmp_path)
    pairs = PairStore(tmp_path)
    mgr = JobManager(store, pair_loader=pairs.get, workers=1)
    try:
        job = mgr.wait(mgr.submit("demo", FAST).id, timeout=120)
        assert job.status == "failed" and "No space left on device" in job.error, (job.status, job.error)
        assert job.result is None and job.recording_complete is False
        assert job.outcome()["label"] == "failed"
        again = JobStore(tmp_path).get(job.id)  # what a restart reads back
        assert again.status == "failed" and again.result is None
    finally:
        mgr.shutdown()


def test_a_result_that_cannot_be_saved_is_not_reported_done(tmp_path):
    import errno

    from app.jobs import JobManager, JobStore
    from app.pairs import PairStore

    class FullAtTheEnd(JobStore):
        def save(self, job):
            if job.status == "done":
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().save(job)

    store = FullAtTheEnd(tmp_path)
    mgr = JobManager(store, pair_loader=PairStore(tmp_path).get, workers=1)
    try:
        job = mgr.wait(mgr.submit("demo", FAST).id, timeout=120)
        assert job.status == "failed" and job.error.startswith("could not save the result"), job.error
        assert job.result is None and job.recording_complete is False
    finally:
        mgr.shutdown()


def test_upload_with_io_bytes_io_roundtrip_sanity(server, tiny_pair_file):
    """An ordinary upload still works through every guard (no Origin: not a browser)."""
    r = httpx.post(server + "/api/pairs", files={"pair": ("x.npz", io.BytesIO(tiny_pair_file.read_bytes()))},
                   headers={"origin": server}, timeout=60)
    assert r.status_code in (200, 201), r.text
    assert os.path.basename(str(tiny_pair_file)) == "tiny.npz"


def test_a_recording_written_on_a_full_disk_is_not_marked_complete(tmp_path, monkeypatch):
    """rerun's file sink reports no write error to Python: with (almost) no space left beside it after
    the job, the recording is marked incomplete rather than served as complete."""
    import shutil
    from collections import namedtuple

    from app.jobs import Job
    from app.main import recording_check

    rrd = tmp_path / "recording.rrd"
    rrd.write_bytes(b"x" * 100)
    job = Job(id="j", pair_id="demo")
    recording_check(job, rrd)
    assert job.recording_complete is None  # untouched: room to spare
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9, 1024))
    recording_check(job, rrd)
    assert job.recording_complete is False
    job2 = Job(id="k", pair_id="demo")
    monkeypatch.undo()
    recording_check(job2, tmp_path / "missing.rrd")
    assert job2.recording_complete is False
