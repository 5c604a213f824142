"""``gegs bench``: sources and readers on fixtures in the real formats, the runner (serial, process pool,
Ray) with resume and a dying worker, the metrics it computes, the report in Chromium and its debugger links.

The pairs are small generated ones (160 x 120 px scans, ~5-15k points), so a method takes well under a
second on a pair; the real-data run is the benchmark itself (benchmarks/README.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gegs.bench import runner as R
from gegs.bench.sources import PairRef, load, resolve
from gegs.errors import GegsError, InputError

FAST = ["gegs_coarse", "fpfh_ransac"]


@pytest.fixture(scope="module")
def pair_dir(tmp_path_factory) -> Path:
    """Three small npz pairs (overlaps 0.7, 0.5, 0.3) and one that does not overlap at all."""
    from gegs.data.pairs import save_pair
    from gegs.data.synthetic import make_pair
    from gegs.types import Pair

    d = tmp_path_factory.mktemp("pairs")
    for k, ov in enumerate((0.7, 0.5, 0.3)):
        save_pair(d / f"small_{k}.npz", make_pair(overlap=ov, seed=9300 + k, width=160, height=120))
    a, b = make_pair(overlap=0.5, seed=9310, width=160, height=120), make_pair(overlap=0.5, seed=9311, width=160,
                                                                               height=120)
    T = np.eye(4)
    T[:3, 3] = 0.05  # a "ground truth" between two different rooms: every method must fail it
    save_pair(d / "unrelated.npz", Pair(a.src, b.tgt, T, {"gt_kind": "made up"}, name="unrelated"))
    return d


def _key(rows):
    """What must not depend on the executor: everything but the seconds (poses: see :func:`_same`)."""
    return [(r["pair"], r["method"], r.get("error"), r.get("ir"), r.get("pir"), r.get("success")) for r in rows]


def _same(a, b) -> bool:
    """Equal rows, poses to 1e-8 (m, rotation entries): a worker runs torch on 1 thread, the serial run on 2,
    and float32 sums in another order move a pose by ~1e-10, which a comparison rounded to 9 decimals
    caught whenever an entry sat at a rounding boundary."""
    return _key(a) == _key(b) and all(np.allclose(r.get("T", np.eye(4)), q.get("T", np.eye(4)), rtol=0, atol=1e-8)
                                      for r, q in zip(a, b))


# ------------------------------------------------------------------------------------------ sources
def test_sources_resolve_a_folder_of_pairs_with_overlap_bins_and_reject_unknown_specs(pair_dir):
    refs = resolve([str(pair_dir)])
    assert [r.id for r in refs] == [f"{pair_dir.name}/{n}" for n in ("small_0", "small_1", "small_2", "unrelated")]
    ov = {r.id.split("/")[1]: r.overlap for r in refs}
    assert ov["small_0"] > ov["small_1"] > ov["small_2"] > 0.1
    assert refs[0].bin == "3DMatch" and {r.bin for r in refs} <= {"3DMatch", "3DLoMatch", "below10"}
    assert resolve([str(pair_dir), str(pair_dir / "small_0.npz")])[0].id == refs[0].id  # no duplicates
    p = load(PairRef.from_dict(json.loads(json.dumps(refs[1].to_dict()))))  # the recipe survives JSON
    assert p.meta["bench_id"] == refs[1].id and p.T_gt is not None and len(p.src) > 1000
    with pytest.raises(InputError, match="unknown benchmark source.*kitti:ROOT"):
        resolve(["nonsense"])
    with pytest.raises(InputError, match="not found"):
        resolve([str(pair_dir / "missing.npz")])
    s = resolve(["synth:2"])
    assert len(s) == 8 and len({r.id for r in s}) == 8 and all(int(r.id.split("_s")[1]) >= 9100 for r in s)


def _kitti_fixture(root: Path, n: int = 25, step: float = 1.0) -> np.ndarray:
    """poses/00.txt (camera 0 moving ``step`` m along z a frame), calib.txt (KITTI's axis swap as Tr),
    velodyne/*.bin (a random cloud per frame, in its own LiDAR frame)."""
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    Tr = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.05], [1, 0, 0, -0.3], [0, 0, 0, 1.0]])
    (seq / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\nTr: " + " ".join(f"{v:.9f}" for v in Tr[:3].ravel()) + "\n")
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 2, 3] = step * np.arange(n)
    (root / "poses" / "00.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in p[:3].ravel()) for p in P) + "\n")
    rng = np.random.default_rng(0)
    for k in range(n):
        pts = np.c_[rng.normal(size=(500, 3)) * 10, rng.random(500)].astype(np.float32)
        pts.tofile(seq / "velodyne" / f"{k:06d}.bin")
    return Tr


def test_kitti_reader_poses_pairs_and_bad_files(tmp_path):
    from gegs.data.kitti import KittiOdometry, read_pair_list, read_poses, read_scan

    Tr = _kitti_fixture(tmp_path)
    ds = KittiOdometry(tmp_path)
    assert ds.sequences() == [0]
    assert ds.default_pairs(sequences=(0,)) == [(0, 0, 10), (0, 10, 20)]  # the first frame >= 10 m on
    p = ds.pair(0, 0, 10)
    # src LiDAR point -> world -> tgt LiDAR frame, by hand: the camera moved 10 m along its z
    x = p.src.xyz[:5].astype(np.float64)
    world = (np.c_[x, np.ones(5)] @ Tr.T)[:, :3]  # P_0 = I
    expect = (np.c_[world - [0, 0, 10.0], np.ones(5)] @ np.linalg.inv(Tr).T)[:, :3]
    np.testing.assert_allclose(x @ p.T_gt[:3, :3].T + p.T_gt[:3, 3], expect, atol=1e-5)
    assert p.src.rgb is None and p.meta["outdoor"] and abs(p.meta["distance_m"] - 10) < 1e-6
    (tmp_path / "pairs.txt").write_text("# seq i j\n0 3 9\n0, 1, 2\n")
    assert read_pair_list(tmp_path / "pairs.txt") == [(0, 3, 9), (0, 1, 2)]
    refs = resolve([f"kitti:{tmp_path}:{tmp_path / 'pairs.txt'}"])
    assert [r.id for r in refs] == ["kitti/00_000003_000009", "kitti/00_000001_000002"]
    (tmp_path / "bad.txt").write_text("0 3\n")
    with pytest.raises(InputError, match="line 1: bad pair"):
        read_pair_list(tmp_path / "bad.txt")
    (tmp_path / "odd.bin").write_bytes(b"\0" * 15)
    with pytest.raises(InputError, match="not a Velodyne scan.*15 bytes"):
        read_scan(tmp_path / "odd.bin")
    (tmp_path / "poses" / "01.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="line 2: bad row"):
        read_poses(tmp_path / "poses" / "01.txt")
    with pytest.raises(InputError, match="not a KITTI odometry folder"):
        KittiOdometry(tmp_path / "sequences")


def test_3dmatch_layout_skips_adjacent_fragments_and_takes_rmse_from_gt_info(tmp_path):
    from gegs.data.synthetic import make_pair
    from gegs.data.threedmatch import LogEntry, write_gt_info, write_gt_log

    scene = tmp_path / "3DMatch" / "kitchen"
    scene.mkdir(parents=True)
    p = make_pair(overlap=0.6, seed=9320, width=160, height=120)
    clouds = [p.tgt, p.src, p.src]  # fragment 0 = target; 1 and 2 = the source
    for k, c in enumerate(clouds):
        np.save(scene / f"cloud_bin_{k}.npy", np.c_[c.xyz, c.rgb].astype(np.float64))
    write_gt_log(scene / "gt.log", [LogEntry(0, 1, 3, p.T_gt), LogEntry(0, 2, 3, p.T_gt)])
    write_gt_info(scene / "gt.info", {(0, 1): np.eye(6), (0, 2): np.eye(6) * 2}, 3)
    refs = resolve([f"3dmatch:{tmp_path / '3DMatch'}"])
    assert [r.id for r in refs] == ["3DMatch/kitchen/bin2_to_bin0"]  # 0-1 is adjacent: not evaluated
    pair = load(refs[0])
    assert np.allclose(pair.T_gt, p.T_gt) and np.allclose(pair.meta["info"], np.eye(6) * 2)
    T = p.T_gt.copy()
    T[:3, 3] += [0.3, 0, 0]  # 30 cm off: RMSE from the info matrix is sqrt(2 * 0.09 / 2) = 0.3
    row = R.evaluate(refs[0], pair, "x", R.MethodRun(T, {"model": 0, "pose": 0, "fine": 0, "total": 0}))
    assert abs(row["rmse_m"] - 0.3) < 1e-9 and row["success_rmse"] is False and row["success"] is False


# ------------------------------------------------------------------------------------------- runner
class _Counting(R._Serial):
    def __init__(self) -> None:
        self.ran: list[str] = []

    def run(self, tasks, on_done):
        self.ran += [k for k, _ in tasks]
        super().run(tasks, on_done)


@pytest.fixture(scope="module")
def serial_run(pair_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial") / "bench.json"
    refs = resolve([str(pair_dir)])
    doc = R.run(refs, FAST, json_path=out, samples=[1000, 250], specs=[str(pair_dir)], execute=R._Serial())
    return refs, out, doc


def test_serial_run_computes_every_metric_and_resumes_without_redoing_pairs(serial_run):
    refs, out, doc = serial_run
    rows = doc["rows"]
    base = [r for r in rows if "@" not in r["method"]]
    assert [(r["pair"], r["method"]) for r in base] == [(p.id, m) for p in refs for m in FAST]  # interleaved
    assert {r["method"] for r in rows} >= {"gegs_coarse@ransac1000", "fpfh_ransac@ransac250"}
    good = [r for r in base if r["pair"].endswith("small_0")]
    for r in good:
        assert r["success"] and r["rre_deg"] < 5 and r["rte_m"] < 0.1 and 0 < r["rmse_m"] < 0.2, r
        assert 0 < r["ir"] <= 1 and r["n_corr"] > 10 and set(r["seconds"]) == {"model", "pose", "fine", "total"}
    g = next(r for r in good if r["method"] == "gegs_coarse")
    assert 0 < g["pir"] <= 1 and g["reported_success"] is True
    bad = [r for r in base if r["pair"].endswith("unrelated")]
    assert all(not r["success"] for r in bad) and all(r["ir"] < 0.05 for r in bad)
    # the file on disk is the document, and a second run redoes nothing
    assert R.load_results(out)["rows"] == json.loads(json.dumps(rows))
    again = _Counting()
    doc2 = R.run(refs, FAST, json_path=out, samples=[1000, 250], execute=again)
    assert again.ran == [] and _same(doc2["rows"], rows)
    # an interrupted run (two pairs saved) redoes only the rest
    d = R.load_results(out)
    d["rows"] = [r for r in d["rows"] if r["pair"] in (refs[0].id, refs[1].id)]
    out.write_text(json.dumps(d))
    part = _Counting()
    doc3 = R.run(refs, FAST, json_path=out, samples=[1000, 250], execute=part)
    assert part.ran == [refs[2].id, refs[3].id] and _same(doc3["rows"], rows)
    with pytest.raises(GegsError, match="other methods, config or samples"):
        R.run(refs, ["gegs_coarse"], json_path=out, samples=[1000, 250], execute=R._Serial())


def test_summary_tables_hold_both_recalls_the_sweep_and_the_overlap_bins(serial_run):
    from gegs.bench.summary import markdown_tables, summarize, sweep_table

    _, _, doc = serial_run
    rows = doc["rows"]
    s = {x["method"]: x for x in summarize([r for r in rows if "@" not in r["method"]]) if x["group"].startswith("all") and x["group"] == "all"} \
        or {x["method"]: x for x in summarize([r for r in rows if "@" not in r["method"]])}
    g = s["gegs_coarse"]
    assert g["n"] == 4 and 0 < g["rr_rre_rte"] < 1 and g["rr_rmse"] is not None and 0 < g["fmr"] <= 1
    assert sorted({d["samples"] for d in sweep_table(rows)}) == [250, 1000]
    md = markdown_tables(rows, FAST)
    assert "RR rmse<0.2m" in md and "RR 15°/30cm" in md and "Table 1" in md and "Table 7" in md


@pytest.fixture(scope="module")
def pool_run(serial_run, tmp_path_factory):
    """The same run on a 2-process pool, the worker running the second pair killed once (it exits)."""
    refs, _, _ = serial_run
    tmp = tmp_path_factory.mktemp("pool")
    mp = pytest.MonkeyPatch()
    mp.setenv("GEGS_BENCH_CRASH_ONCE", refs[1].id)
    mp.setenv("GEGS_BENCH_CRASH_FLAG", str(tmp / "crashed"))
    try:
        doc = R.run(refs, FAST, json_path=tmp / "pool.json", samples=[1000, 250], execute=R.executor("process", 2))
    finally:
        mp.undo()
    return doc, tmp / "crashed"


@pytest.mark.slow  # > 30 s: make test-slow (CI runs it)
def test_process_pool_gives_the_serial_numbers_and_retries_a_pair_whose_worker_died(serial_run, pool_run):
    _, _, doc = serial_run
    doc2, crashed = pool_run
    assert crashed.exists()  # the worker did die on that pair
    assert not [r for r in doc2["rows"] if r["error"]] and _same(doc2["rows"], doc["rows"])


@pytest.mark.slow
def test_ray_gives_the_process_pool_numbers_and_survives_a_killed_worker(pair_dir, pool_run, tmp_path):
    """``ray.init(num_cpus=2)``, then ``gegs bench --ray`` (the CLI, in this process: it joins that
    instance) over the pairs; one Ray worker process is SIGKILLed while it runs a pair, and the run still
    ends with every pair done (Ray reruns the task), pair for pair equal to the process pool's."""
    ray = pytest.importorskip("ray")
    import threading

    import psutil

    from gegs.cli import main

    doc_pool, _ = pool_run
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    killed: list[int] = []

    def kill_one():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            for p in psutil.process_iter(["pid", "cmdline"]):
                if "ray::bench_pair" in " ".join(p.info["cmdline"] or []):
                    time.sleep(0.5)  # mid-task
                    p.kill()
                    killed.append(p.info["pid"])
                    return
            time.sleep(0.1)

    out = tmp_path / "ray.json"
    t = threading.Thread(target=kill_one, daemon=True)
    t.start()
    try:
        rc = main(["bench", str(pair_dir), "--methods", ",".join(FAST), "--samples", "1000,250", "--ray",
                   "--json", str(out)])
        t.join(5)
    finally:
        ray.shutdown()
    assert rc == 0 and killed, "no Ray worker was seen running a pair"
    doc = R.load_results(out)
    assert not [r for r in doc["rows"] if r["error"]] and _same(doc["rows"], doc_pool["rows"])


# ----------------------------------------------------------------------------- the fast anchors (#22)
ANCHORS = ["ransac_gicp", "kiss_matcher", "kiss_cicp", "kiss_gicp"]


def test_fast_anchors_register_an_easy_pair_through_the_bench(pair_dir, tmp_path):
    """small_gicp's GICP after FPFH + RANSAC, and KISS-Matcher's global registration alone and then colored
    ICP / GICP, through ``runner.run`` like every method: each registers the 70%-overlap pair."""
    pytest.importorskip("small_gicp")
    pytest.importorskip("kiss_matcher")
    refs = [r for r in resolve([str(pair_dir)]) if r.id.endswith("small_0")]
    doc = R.run(refs, ANCHORS, json_path=tmp_path / "anchors.json", execute=R._Serial())
    rows = {r["method"]: r for r in doc["rows"]}
    assert list(rows) == ANCHORS
    for m, r in rows.items():
        assert not r["error"] and r["success"] and r["rre_deg"] < 5 and r["rte_m"] < 0.1, (m, r)
        sec = r["seconds"]
        assert set(sec) == {"model", "pose", "fine", "total"} and min(sec.values()) >= 0, (m, sec)
        assert sec["total"] == pytest.approx(sec["model"] + sec["pose"] + sec["fine"])
        assert (sec["fine"] > 0) == (m != "kiss_matcher"), (m, sec)
    assert rows["ransac_gicp"]["extra"]["gicp"] == "small_gicp" and rows["kiss_gicp"]["extra"]["gicp"] == "small_gicp"
    k = rows["kiss_matcher"]
    assert k["reported_success"] is True and k["extra"]["kiss_valid"] and k["extra"]["kiss_inliers"] >= 3
    assert 0 < k["ir"] <= 1 and k["n_corr"] >= 3 and k["seconds"]["model"] > 0 and k["seconds"]["pose"] > 0
    # the three share one KISS-Matcher run: the same global pose's seconds and correspondences
    assert all(rows[m]["seconds"]["pose"] == k["seconds"]["pose"] and rows[m]["n_corr"] == k["n_corr"]
               for m in ("kiss_cicp", "kiss_gicp"))


def test_generalized_icp_backends_agree_and_the_fallback_names_itself():
    pytest.importorskip("small_gicp")
    from gegs.baselines import generalized_icp
    from gegs.data.synthetic import make_pair
    from gegs.metrics import evaluate_pose

    p = make_pair(overlap=0.7, seed=9330, width=160, height=120)
    init = p.T_gt.copy()
    init[:3, 3] += [0.03, -0.02, 0.02]  # 4 cm off
    for backend, name in (("small_gicp", "small_gicp"), ("open3d", "open3d_generalized_icp")):
        b = generalized_icp(p.src, p.tgt, init, backend=backend)
        pm = evaluate_pose(b.T, p.T_gt, p.src.xyz, p.tgt.xyz)
        assert b.method == name and pm.rte_m < 0.01 and pm.rre_deg < 0.5 and 0 < b.fitness <= 1, (backend, pm)


def test_kiss_matcher_finding_nothing_or_crashing_never_ends_the_run(pair_dir, tmp_path, monkeypatch):
    """Two planes (no usable FPFH): KISS-Matcher says invalid, the row has the identity and
    reported_success False. Twenty scattered points: KISS-Matcher 1.0.2 segfaults, which kills only its
    helper process: that pair's KISS rows carry the error, and the next pair runs on a new helper."""
    pytest.importorskip("kiss_matcher")
    from gegs.data.pairs import save_pair
    from gegs.types import Pair, PointCloud

    monkeypatch.setenv("GEGS_KISS_THREADS", "1")  # a repeatable KISS-Matcher for the invalid case
    rng = np.random.default_rng(0)
    plane = [PointCloud(np.c_[rng.random((5000, 2)) * 2, np.zeros(5000)], np.full((5000, 3), 0.5)) for _ in range(2)]
    save_pair(tmp_path / "a_planes.npz", Pair(plane[0], plane[1], np.eye(4), {}, name="a_planes"))
    tiny = [PointCloud(rng.random((20, 3)), np.full((20, 3), 0.5)) for _ in range(2)]
    save_pair(tmp_path / "b_tiny.npz", Pair(tiny[0], tiny[1], np.eye(4), {}, name="b_tiny"))
    refs = resolve([str(tmp_path / "a_planes.npz"), str(tmp_path / "b_tiny.npz"), str(pair_dir / "small_0.npz")])
    doc = R.run(refs, ["kiss_matcher", "kiss_gicp"], json_path=tmp_path / "kiss.json", execute=R._Serial())
    rows = {(r["pair"].split("/")[-1], r["method"]): r for r in doc["rows"]}
    planes = rows[("a_planes", "kiss_matcher")]
    assert not planes["error"] and planes["reported_success"] is False and np.allclose(planes["T"], np.eye(4))
    assert rows[("a_planes", "kiss_gicp")]["reported_success"] is False
    for m in ("kiss_matcher", "kiss_gicp"):
        assert "KissMatcherCrashed" in rows[("b_tiny", m)]["error"] and "SIGSEGV" in rows[("b_tiny", m)]["error"]
        good = rows[("small_0", m)]
        assert not good["error"] and good["success"] and good["reported_success"] is True, good


# ------------------------------------------------------------------------------------- CLI, report
def test_cli_writes_the_report_and_names_a_bad_method(pair_dir, tmp_path):
    env = dict(os.environ, GEGS_DEBUG="")
    bad = subprocess.run([sys.executable, "-m", "gegs.cli", "bench", str(pair_dir), "--methods", "gegs,nope"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode != 0 and "unknown method 'nope'" in bad.stderr and "Traceback" not in bad.stderr
    every = subprocess.run([sys.executable, "-m", "gegs.cli", "bench", str(pair_dir / "missing.npz"), "--methods", "all"],
                           capture_output=True, text=True, env=env, timeout=120)  # 'all' passes; the file does not
    assert every.returncode == 2 and "missing.npz: pair file not found" in every.stderr, every.stderr
    rep = tmp_path / "rep"
    ok = subprocess.run([sys.executable, "-m", "gegs.cli", "bench", str(pair_dir / "small_0.npz"), str(pair_dir / "unrelated.npz"),
                         "--methods", "gegs_coarse,fpfh_ransac", "--executor", "serial", "--report", str(rep)],
                        capture_output=True, text=True, env=env, timeout=300)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "| all | gegs_coarse | 2 |" in ok.stdout
    for f in ("index.html", "tables.md", "results.json", "plots/rr_vs_overlap.png", "plots/error_cdf.png",
              "plots/time_per_stage.png"):
        assert (rep / f).is_file() and (rep / f).stat().st_size > 100, f
    assert "/bench/open?run=rep&amp;pair=pairs%2Funrelated&amp;method=gegs_coarse" in (rep / "index.html").read_text()
