"""The ``gegs`` command line as a user runs it (subprocesses): output, exit codes, one-line errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from gegs.geometry.se3 import make_T
from gegs.io import write_cloud
from gegs.types import PointCloud

GEGS = [sys.executable, "-m", "gegs.cli"]


def run(*args, cwd=None):
    return subprocess.run([*GEGS, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


def assert_one_line_error(p, *words):
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.startswith("gegs: error")]
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_info_on_a_cloud_and_a_pair(shared_data, tmp_path):
    p = run("info", shared_data / "open3d_testdata/Feature/cloud_bin_0.pcd", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["num_points"] == 3903 and d["has_color"]
    p = run("info", shared_data / "pairs/7scenes_redkitchen_f0008_f0018.npz")
    assert p.returncode == 0 and "61901" in p.stdout and "T_gt" in p.stdout


def test_errors_are_one_clear_line(tmp_path):
    assert_one_line_error(run("info", tmp_path / "missing.ply"), "missing.ply")
    empty = tmp_path / "empty.pcd"
    empty.write_bytes(b"")
    assert_one_line_error(run("info", empty), "empty.pcd", "empty")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"\x00\x01 not a ply at all" * 10)
    assert_one_line_error(run("register", garbage, garbage), "garbage.ply")
    assert_one_line_error(run("register", tmp_path / "a.ply", "--matcher", "learned", "--weights",
                              tmp_path / "missing.pt"), "model.weights", "missing.pt", "no such checkpoint")


def test_register_two_clouds_and_json(shared_data, tmp_path):
    d = np.load(shared_data / "pairs/icl_lr1_f0000_f0004_clean.npz")
    src, tgt = tmp_path / "src.ply", tmp_path / "tgt.xyzrgb"
    write_cloud(src, PointCloud(d["src_xyz"], d["src_rgb"]))
    write_cloud(tgt, PointCloud(d["tgt_xyz"], d["tgt_rgb"]))
    gt = tmp_path / "gt.txt"
    np.savetxt(gt, d["T_gt"])
    out = tmp_path / "res.json"
    p = run("register", src, tgt, "--gt", gt, "--json", out)
    assert p.returncode == 0, p.stderr
    T_printed = np.array([[float(v) for v in ln.split()] for ln in p.stdout.strip().splitlines()])
    assert T_printed.shape == (4, 4)
    r = json.loads(out.read_text())
    for key in ("transform", "coarse_transform", "timings", "iterations", "metrics"):
        assert key in r
    assert r["timings"]["total"] > 0
    np.testing.assert_allclose(np.array(r["transform"]), T_printed, atol=1e-8)
    assert r["metrics"]["rre_deg"] < 5 and r["metrics"]["success"]
    assert r["details"]["evidence"]["free_space"] is None  # two plain files: no viewpoint, not checked
    told = tmp_path / "told.json"  # the user says they are depth scans in their cameras' frames (they are)
    p = run("register", src, tgt, "--camera-frame", "--no-fine", "--json", told)
    assert p.returncode == 0, p.stderr
    assert 0 <= json.loads(told.read_text())["details"]["evidence"]["free_space"] < 0.05


def test_register_coarse_none_needs_init_and_uses_it(shared_data, tmp_path):
    pair = shared_data / "pairs/icl_lr1_f0000_f0004_clean.npz"
    assert_one_line_error(run("register", pair, "--coarse", "none"), "--init")
    init = tmp_path / "init.txt"
    T0 = make_T(t=[0.01, 0, 0]) @ np.load(pair)["T_gt"]
    np.savetxt(init, T0)
    p = run("register", pair, "--coarse", "none", "--init", init)
    assert p.returncode == 0, p.stderr
    bad = tmp_path / "bad_init.txt"
    bad.write_text("1 2 3\n")
    assert_one_line_error(run("register", pair, "--coarse", "none", "--init", bad), "bad_init.txt", "16")


def test_config_file_is_not_overridden_by_flags_the_user_did_not_type(shared_data, tmp_path):
    """``--config`` choosing RANSAC and the training-free matcher holds unless a flag says otherwise."""
    pair = shared_data / "pairs/icl_lr1_f0000_f0004_clean.npz"
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"coarse": "ransac", "matcher": "fpfh", "fine": {"enabled": False}}))
    out = tmp_path / "r.json"
    p = run("register", pair, "--config", cfg, "--json", out, "--quiet")
    assert p.returncode == 0, p.stderr
    assert json.loads(out.read_text())["method"] == "ransac"
    p = run("register", pair, "--config", cfg, "--coarse", "lgr", "--json", out, "--quiet")
    assert p.returncode == 0, p.stderr
    assert json.loads(out.read_text())["method"] == "lgr"  # a typed flag wins


def test_register_reports_failure_on_unrelated_clouds(shared_data, tmp_path):
    a = np.load(shared_data / "pairs/7scenes_redkitchen_f0008_f0018.npz")
    b = np.load(shared_data / "pairs/icl_lr1_f0000_f0004_clean.npz")
    s, t = tmp_path / "a.npy", tmp_path / "b.npy"
    np.save(s, np.c_[a["src_xyz"], a["src_rgb"]])
    np.save(t, np.c_[b["tgt_xyz"], b["tgt_rgb"]])
    p = run("register", s, t)
    assert p.returncode == 3, p.stderr  # ran, but found no trustworthy pose
    assert "may not overlap" in p.stderr


def test_synth_writes_a_loadable_pair(tmp_path):
    out = tmp_path / "pair.npz"
    p = run("synth", "--overlap", "0.4", "--seed", "3", "--out", out)
    assert p.returncode == 0, p.stderr
    from gegs.data.pairs import load_pair

    pair = load_pair(out)
    assert pair.T_gt is not None and len(pair.src) > 1000
    assert abs(min(pair.meta["overlap_src"], pair.meta["overlap_tgt"]) - 0.4) <= 0.05
    assert_one_line_error(run("synth", "--overlap", "0.99", "--out", tmp_path / "x.npz"), "overlap")


def test_register_refuses_a_missing_gpu_clearly(shared_data):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    p = run("register", shared_data / "pairs/icl_lr1_f0000_f0004_clean.npz", "--device", "cuda")
    assert_one_line_error(p, "cuda", "no CUDA device")
    assert_one_line_error(run("register", shared_data / "pairs/icl_lr1_f0000_f0004_clean.npz", "--device", "banana"),
                          "banana")
