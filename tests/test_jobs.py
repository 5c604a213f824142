"""The app's job system (app/jobs/): queueing, persistence, cancellation, failures, restart, SSE waits."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from app.jobs import INTERRUPTED, Job, JobManager, JobStore, dumps, sanitize
from gegs.data.synthetic import make_pair
from gegs.errors import ConfigError
from gegs.types import Pair, PointCloud

FAST = {"fine": {"enabled": False}}
TIMEOUT = 30.0


def _strict(s: str):
    def bad(c):
        raise ValueError(f"non-strict JSON constant {c}")
    return json.loads(s, parse_constant=bad)


@pytest.fixture(scope="module")
def pair() -> Pair:
    return make_pair(overlap=0.5, seed=1)


@pytest.fixture(scope="module")
def tiny_pair() -> Pair:
    rng = np.random.default_rng(0)

    def cloud():
        return PointCloud(rng.random((20, 3)).astype(np.float32), rng.random((20, 3)).astype(np.float32))

    return Pair(cloud(), cloud(), name="tiny")


@pytest.fixture
def pairs(pair, tiny_pair):
    return {"demo": pair, "tiny": tiny_pair}


@pytest.fixture
def manager(tmp_path, pairs):
    mgr = JobManager(JobStore(tmp_path), pairs.__getitem__, workers=2)
    yield mgr
    mgr.shutdown(wait=True)


def _wait_status(mgr: JobManager, job_id: str, statuses, timeout: float = TIMEOUT) -> Job:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = mgr.get(job_id)
        if job.status in statuses:
            return job
        time.sleep(0.01)
    raise AssertionError(f"job {job_id} still {mgr.get(job_id).status!r} after {timeout}s (wanted {statuses})")


def test_submit_runs_to_done_and_persists_result_and_events(manager, tmp_path):
    job = manager.submit("demo", FAST)
    assert job.status in ("queued", "running") and len(job.id) == 12
    job = manager.wait(job.id, TIMEOUT)
    assert job.status == "done", job.error
    assert job.started is not None and job.finished >= job.started >= job.created
    T = np.asarray(job.result["transform"])
    assert T.shape == (4, 4) and job.result["success"] is True
    json.dumps(job.to_json(), allow_nan=False)

    d = tmp_path / "jobs" / job.id
    on_disk = _strict((d / "job.json").read_text())
    assert on_disk["status"] == "done" and on_disk["pair_id"] == "demo" and on_disk["config"] == FAST
    assert np.allclose(_strict((d / "result.json").read_text())["transform"], T)

    lines = (d / "events.jsonl").read_text().splitlines()
    recs = [_strict(line) for line in lines]  # every line is strict JSON
    assert recs[0]["type"] == "PairLoaded" and recs[-1]["type"] == "Finished"
    assert [r["seq"] for r in recs] == list(range(len(recs)))
    assert job.progress == len(recs)
    assert recs[-1]["data"]["result"]["transform"] == job.result["transform"]
    assert manager.events(job.id) == recs
    assert manager.events(job.id, after_seq=len(recs) - 3) == recs[-2:]

    # a fresh store over the same home reads the job back, result included
    again = JobStore(tmp_path).get(job.id)
    assert again.status == "done" and np.allclose(again.result["transform"], T)


def test_two_concurrent_jobs_both_finish(manager):
    a = manager.submit("demo", FAST)
    b = manager.submit("demo", FAST)
    ja, jb = manager.wait(a.id, TIMEOUT), manager.wait(b.id, TIMEOUT)
    assert ja.status == jb.status == "done"
    assert np.allclose(ja.result["transform"], jb.result["transform"], atol=1e-6)
    assert {j.id for j in manager.list()} >= {a.id, b.id}


def test_cancel_a_queued_job(tmp_path, pairs):
    gate = threading.Event()

    def hold(job):  # keeps both workers busy until the gate opens
        return [lambda ev: gate.wait(TIMEOUT) if ev.type == "PairLoaded" else None]

    mgr = JobManager(JobStore(tmp_path), pairs.__getitem__, workers=2, observers_factory=hold)
    try:
        a, b, c = (mgr.submit("demo", FAST) for _ in range(3))
        _wait_status(mgr, a.id, ("running",))
        _wait_status(mgr, b.id, ("running",))
        assert mgr.get(c.id).status == "queued"
        assert mgr.cancel(c.id).status == "cancelled"
        gate.set()
        assert mgr.wait(a.id, TIMEOUT).status == "done"
        assert mgr.wait(b.id, TIMEOUT).status == "done"
        jc = mgr.get(c.id)
        assert jc.status == "cancelled" and jc.started is None and mgr.events(c.id) == []
        assert _strict((tmp_path / "jobs" / c.id / "job.json").read_text())["status"] == "cancelled"
    finally:
        gate.set()
        mgr.shutdown()


def test_cancel_a_running_job(tmp_path, pairs):
    started = threading.Event()
    gate = threading.Event()

    def hold(job):  # pause the run inside its first event so the cancel lands mid-run
        def obs(ev):
            if ev.type == "PairLoaded":
                started.set()
                gate.wait(TIMEOUT)
        return [obs]

    mgr = JobManager(JobStore(tmp_path), pairs.__getitem__, workers=1, observers_factory=hold)
    try:
        job = mgr.submit("demo", {})  # fine stage enabled
        assert started.wait(TIMEOUT)
        assert mgr.get(job.id).status == "running"
        mgr.cancel(job.id)
        gate.set()
        job = _wait_status(mgr, job.id, ("cancelled", "done", "failed"))
        assert job.status == "cancelled" and job.result is None
        recs = mgr.events(job.id)
        assert recs[-1]["type"] == "Failed" and recs[-1]["data"]["kind"] == "cancelled"
        # the worker is free again
        assert mgr.wait(mgr.submit("demo", FAST).id, TIMEOUT).status == "done"
    finally:
        gate.set()
        mgr.shutdown()


def test_unknown_pair_and_bad_config_raise_at_submit_and_queue_nothing(manager, tmp_path):
    with pytest.raises(KeyError):
        manager.submit("nope", FAST)
    with pytest.raises(ConfigError):
        manager.submit("demo", {"fine": {"enabeld": False}})
    with pytest.raises(ConfigError):
        manager.submit("demo", {"estimator": {"inlier_threshold": -1.0}})
    with pytest.raises(ConfigError):
        manager.submit("demo", {"matcher": "nope"})
    with pytest.raises(ConfigError, match="model.weights"):
        manager.submit("demo", {"matcher": "learned", "model": {"weights": str(tmp_path / "missing.pt")}})
    assert manager.list() == []
    assert list((tmp_path / "jobs").iterdir()) == []


def test_failing_jobs_do_not_hang_or_break_the_workers(tmp_path, pair, tiny_pair):
    def loader(pid):
        if pid == "broken":
            raise RuntimeError("disk on fire\nsecond line")
        return {"demo": pair, "tiny": tiny_pair}[pid]

    calls = []

    def crash(job):
        calls.append(job.id)
        if job.pair_id == "tiny":
            return []
        def obs(ev):
            raise RuntimeError("observer bug")  # detached by the dispatcher; never fails a run
        return [obs]

    mgr = JobManager(JobStore(tmp_path), loader, workers=1, observers_factory=crash)
    try:
        with pytest.raises(RuntimeError):
            mgr.submit("broken", FAST)
        tiny = mgr.wait(mgr.submit("tiny", FAST).id, TIMEOUT)
        assert tiny.status in ("done", "failed")
        if tiny.status == "done":
            assert tiny.result["success"] is False and tiny.result["reason"]
        else:
            assert tiny.error and "\n" not in tiny.error
        nxt = mgr.wait(mgr.submit("demo", FAST).id, TIMEOUT)
        assert nxt.status == "done" and nxt.result["success"] is True
    finally:
        mgr.shutdown()


def test_jobs_with_one_config_share_one_pipeline_and_its_start_up(tmp_path, pairs):
    """The second job of a config pays no start-up (weights, warm-up: timings.startup ~0), the events of
    two jobs on one pipeline stay with their own job, and another config gets its own pipeline."""
    mgr = JobManager(JobStore(tmp_path), pairs.__getitem__, workers=2, max_pipelines=2)
    try:
        first = mgr.wait(mgr.submit("demo", FAST).id, TIMEOUT)
        a, b = mgr.submit("demo", FAST), mgr.submit("demo", FAST)
        ja, jb = mgr.wait(a.id, TIMEOUT), mgr.wait(b.id, TIMEOUT)
        assert first.status == ja.status == jb.status == "done"
        assert first.result["timings"]["startup"] > 0
        # (a job's startup is what it paid: here at most the moment it waited for the cache's lock)
        assert ja.result["timings"]["startup"] < 0.1 and jb.result["timings"]["startup"] < 0.1
        assert mgr.pipeline(FAST) is mgr.pipeline(dict(FAST))
        for j in (ja, jb):  # each job's stream holds its own run only
            ev = mgr.events(j.id)
            assert {e["data"]["run_id"] for e in ev if "run_id" in e.get("data", {})} == {j.id}
            assert sum(e["type"] == "Finished" for e in ev) == 1
        other = {"fine": {"enabled": False}, "coarse": "ransac"}
        assert mgr.pipeline(other) is not mgr.pipeline(FAST)
        mgr.pipeline({"fine": {"enabled": False}, "estimator": {"min_inliers": 5}})  # a third: the oldest goes
        assert len(mgr._pipelines) == 2
    finally:
        mgr.shutdown()


def test_an_exception_inside_the_pipeline_fails_only_that_job(tmp_path, pair):
    bad = Pair(PointCloud(np.zeros((0, 3), np.float32)), pair.tgt, name="empty")
    mgr = JobManager(JobStore(tmp_path), {"demo": pair, "empty": bad}.__getitem__, workers=1)
    try:
        failed = mgr.wait(mgr.submit("empty", FAST).id, TIMEOUT)
        assert failed.status == "failed" and failed.error and "\n" not in failed.error
        assert "\x1b" not in failed.error
        assert mgr.events(failed.id)[-1]["type"] == "Failed"
        assert mgr.wait(mgr.submit("demo", FAST).id, TIMEOUT).status == "done"
    finally:
        mgr.shutdown()


def test_restart_marks_active_jobs_interrupted_and_rerun_queues_a_copy(tmp_path, pairs):
    cfg = {"fine": {"enabled": False}, "coarse": "lgr"}
    for status in ("running", "queued", "done"):
        (tmp_path / "jobs" / status).mkdir(parents=True)
        j = Job(id=status, pair_id="demo", config=cfg, status=status, started=time.time())
        (tmp_path / "jobs" / status / "job.json").write_text(json.dumps(j.to_json()))
    (tmp_path / "jobs" / "garbage").mkdir()
    (tmp_path / "jobs" / "garbage" / "job.json").write_text("{not json")

    store = JobStore(tmp_path)
    for jid in ("running", "queued"):
        j = store.get(jid)
        assert j.status == "failed" and j.error == INTERRUPTED and j.finished is not None
        assert _strict((tmp_path / "jobs" / jid / "job.json").read_text())["error"] == INTERRUPTED
    assert store.get("done").status == "done"
    with pytest.raises(KeyError):
        store.get("garbage")

    fresh = store.rerun("running")
    assert fresh.id != "running" and fresh.status == "queued"
    assert fresh.pair_id == "demo" and fresh.config == cfg

    mgr = JobManager(store, pairs.__getitem__, workers=1)
    try:
        again = mgr.wait(mgr.rerun("running").id, TIMEOUT)
        assert again.status == "done" and again.config == cfg
    finally:
        mgr.shutdown()


def test_wait_events_returns_new_events_and_returns_promptly_at_the_end(manager):
    job = manager.submit("demo", FAST)
    first = manager.wait_events(job.id, -1, timeout=TIMEOUT)
    assert first and first[0]["seq"] == 0 and first[0]["type"] == "PairLoaded"
    seen = [r["seq"] for r in first]
    last = seen[-1]
    while True:
        new = manager.wait_events(job.id, last, timeout=TIMEOUT)
        assert all(r["seq"] > last for r in new)
        seen += [r["seq"] for r in new]
        if not new:
            break
        last = new[-1]["seq"]
    job = manager.get(job.id)
    assert job.status == "done" and seen == list(range(job.progress))

    t0 = time.monotonic()
    assert manager.wait_events(job.id, last, timeout=10.0) == []  # finished: no waiting
    assert time.monotonic() - t0 < 1.0
    assert [r["seq"] for r in manager.wait_events(job.id, last - 2, timeout=10.0)] == [last - 1, last]


def test_wait_events_times_out_while_queued(tmp_path, pairs):
    gate = threading.Event()
    mgr = JobManager(JobStore(tmp_path), pairs.__getitem__, workers=1,
                     observers_factory=lambda job: [lambda ev: gate.wait(TIMEOUT)])
    try:
        a = mgr.submit("demo", FAST)
        b = mgr.submit("demo", FAST)
        t0 = time.monotonic()
        assert mgr.wait_events(b.id, -1, timeout=0.2) == []
        assert 0.15 < time.monotonic() - t0 < 2.0
        mgr.cancel(b.id)
        assert mgr.wait_events(b.id, -1, timeout=10.0) == []
        gate.set()
        assert mgr.wait(a.id, TIMEOUT).status == "done"
    finally:
        gate.set()
        mgr.shutdown()


def test_sanitize_makes_strict_json():
    v = {"a": float("nan"), "b": [np.float32(np.inf), 1.5, (2, np.int64(3))], 4: np.array([np.nan, 1.0]),
         "c": np.bool_(True)}
    s = sanitize(v)
    assert s == {"a": None, "b": [None, 1.5, [2, 3]], "4": [None, 1.0], "c": True}
    assert _strict(dumps(v)) == s
    with pytest.raises(ValueError):
        json.dumps(v, allow_nan=False)
