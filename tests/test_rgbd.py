"""RGB-D frames -> pairs: rebuild the shared RGB-D pairs from the raw frames and check they match."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

from gegs.data.pairs import load_pair
from gegs.data.rgbd import (
    ICL_CLEAN_MICRO,
    ICL_NOISY,
    SEVEN_SCENES,
    Intrinsics,
    RGBDSequence,
    frame_cloud,
    make_pair,
    read_intrinsics_json,
    read_pair_index,
    read_trajectory_log,
)
from gegs.errors import InputError
from gegs.geometry.neighbors import chamfer, nearest
from gegs.geometry.se3 import is_rigid

pytestmark = pytest.mark.shared_data

ICL = "icl_nuim_livingroom1"
CASES = [
    # (folder, src, tgt, shared pair, layout)
    ("7scenes_redkitchen/frames", 8, 18, "7scenes_redkitchen_f0008_f0018", SEVEN_SCENES),
    (f"{ICL}/sample5_noisy", 0, 4, "icl_lr1_f0000_f0004_noisy", ICL_NOISY),
    (f"{ICL}/clean_micro", 0, 30, "icl_lr1_f0000_f0030_clean_pseudogt", ICL_CLEAN_MICRO),
]


@pytest.mark.parametrize("folder, src, tgt, ref_name, layout", CASES, ids=[c[3] for c in CASES])
def test_rebuild_shared_pair(shared_data, folder, src, tgt, ref_name, layout):
    """THE acceptance test: the README's recipe on the raw frames gives the shared pair back."""
    seq = RGBDSequence.detect(shared_data / folder)
    assert seq.layout == layout
    pair = make_pair(seq, src, tgt)
    ref = load_pair(shared_data / "pairs" / f"{ref_name}.npz")
    assert pair.name == ref.name
    np.testing.assert_allclose(pair.T_gt, ref.T_gt, atol=1e-9, rtol=0)
    for side in ("src", "tgt"):
        mine, theirs = getattr(pair, side), getattr(ref, side)
        assert abs(len(mine) - len(theirs)) <= 0.01 * len(theirs)
        assert chamfer(mine.xyz, theirs.xyz) < 0.005
        d, idx = nearest(mine.xyz, theirs.xyz)
        close = d < 0.002
        assert close.mean() > 0.95
        assert np.abs(mine.rgb[close] - theirs.rgb[idx[close]]).mean() < 0.01
        assert mine.xyz.dtype == np.float32 and mine.rgb.dtype == np.float32
    # meta mirrors the shared pair's (plus the overlap fields)
    for k, v in ref.meta.items():
        assert pair.meta[k] == v, k
    assert {"overlap_src", "overlap_tgt", "overlap_bin"} <= set(pair.meta)
    assert pair.meta["overlap_bin"] == "3DMatch" and min(pair.meta["overlap_src"], pair.meta["overlap_tgt"]) > 0.5


def test_overlap_matches_pair_index(shared_data):
    """The csv's overlap is reproduced by the full-resolution back-projection voxelized directly at
    2.5 cm (3.75 cm radius); make_pair uses exactly that, so it agrees to the csv's 3 decimals."""
    rows = read_pair_index(shared_data / "7scenes_redkitchen" / "pair_index_every20.csv")
    seq = RGBDSequence.detect(shared_data / "7scenes_redkitchen")
    by = {(r["src_frame"], r["tgt_frame"]): r for r in rows}
    for key in [(0, 20), (160, 220), (120, 480)]:  # one per bin (by the smaller side): 3DMatch, 3DLoMatch, below10
        r = by[key]
        p = make_pair(seq, *key, overlap=True)
        assert abs(p.meta["overlap_src"] - r["overlap_src"]) <= 0.03
        assert abs(p.meta["overlap_tgt"] - r["overlap_tgt"]) <= 0.03
        # tighter: only the csv's rounding to 3 decimals separates them
        assert abs(p.meta["overlap_src"] - r["overlap_src"]) <= 0.0006
        assert abs(p.meta["overlap_tgt"] - r["overlap_tgt"]) <= 0.0006
        assert p.meta["overlap_bin"] == r["bin"]
    assert [by[k]["bin"] for k in [(0, 20), (160, 220), (120, 480)]] == ["3DMatch", "3DLoMatch", "below10"]


def test_read_pair_index(shared_data, tmp_path):
    rows = read_pair_index(shared_data / "7scenes_redkitchen" / "pair_index_every20.csv")
    assert len(rows) == 228
    bins = [r["bin"] for r in rows]
    assert (bins.count("3DMatch"), bins.count("3DLoMatch"), bins.count("below10")) == (147, 71, 10)
    assert rows[0] == {"src_frame": 0, "tgt_frame": 20, "rel_rot_deg": 1.58, "rel_trans_m": 0.024,
                       "overlap_src": 0.96, "overlap_tgt": 0.961, "bin": "3DMatch"}
    bad = tmp_path / "bad.csv"
    bad.write_text("src_frame,tgt_frame,overlap_src\n0,20,0.5\n")
    with pytest.raises(InputError, match=r"missing columns \['rel_rot_deg'.*got \['src_frame'"):
        read_pair_index(bad)
    bad.write_text("src_frame,tgt_frame,rel_rot_deg,rel_trans_m,overlap_src,overlap_tgt\n"
                   "0,20,1,1,0.5,0.5\n0,x,1,1,0.5,0.5\n")
    with pytest.raises(InputError, match="line 3: bad value"):
        read_pair_index(bad)


def test_detect_layouts(shared_data, tmp_path):
    s7 = RGBDSequence.detect(shared_data / "7scenes_redkitchen")
    s7b = RGBDSequence.detect(shared_data / "7scenes_redkitchen" / "frames")
    assert s7.layout == s7b.layout == SEVEN_SCENES and s7.frames == s7b.frames
    assert len(s7.frames) == 30 and {8, 18, 57, 150, 199, 0, 480} <= set(s7.frames)
    assert s7.intrinsics == Intrinsics(585.0, 585.0, 320.0, 240.0) and s7.name == "7scenes_redkitchen"
    assert s7.color_paths[8].name == "frame-000008.color.png" and s7.color_paths[20].suffix == ".jpg"
    noisy = RGBDSequence.detect(shared_data / ICL / "sample5_noisy")
    assert noisy.layout == ICL_NOISY and noisy.frames == [0, 1, 2, 3, 4]
    assert noisy.intrinsics == (525.0, 525.0, 319.5, 239.5) and noisy.gt_kind.startswith("dataset_gt")
    clean = RGBDSequence.detect(shared_data / ICL / "clean_micro")
    assert clean.layout == ICL_CLEAN_MICRO and len(clean.frames) == 26 and clean.frames[:6] == [0, 1, 2, 3, 4, 10]
    assert clean.intrinsics == (525.0, 525.0, 319.5, 239.5) and clean.gt_kind.startswith("pseudo_gt")
    for bad in (shared_data / "open3d_testdata", tmp_path):
        with pytest.raises(InputError, match="unknown RGB-D folder layout"):
            RGBDSequence.detect(bad)
    with pytest.raises(InputError, match="RGB-D folder not found"):
        RGBDSequence.detect(tmp_path / "missing")
    with pytest.raises(InputError, match=r"frame 5 is not in this sequence"):
        noisy.pose(5)


def test_frame_access(shared_data):
    seq = RGBDSequence.detect(shared_data / "7scenes_redkitchen")
    d, c, P = seq.depth(8), seq.color(8), seq.pose(8)
    assert d.dtype == np.float32 and d.shape == (480, 640) and 0.1 < d[d > 0].min() and d.max() < 10
    assert seq.depth_raw(8).dtype == np.uint16 and seq.depth_raw(8).max() > 255  # 16 bits kept
    assert c.dtype == np.float32 and c.shape == (480, 640, 3) and 0 <= c.min() and c.max() <= 1
    assert P.shape == (4, 4) and is_rigid(P, tol=1e-3)
    cloud = frame_cloud(seq, 8)
    assert 50_000 < len(cloud) < 70_000 and cloud.rgb.shape == cloud.xyz.shape
    assert 0.1 < cloud.xyz[:, 2].min() and cloud.xyz[:, 2].max() < 4.0
    near = frame_cloud(seq, 8, voxel=0.05, depth_max=1.5)
    assert len(near) < len(cloud) and near.xyz[:, 2].max() < 1.5


def test_trajectory_logs(shared_data, tmp_path):
    gt = read_trajectory_log(shared_data / ICL / "sample5_noisy" / "trajectory.log")
    assert sorted(gt) == [0, 1, 2, 3, 4] and all(is_rigid(T, tol=1e-6) for T in gt.values())
    est = read_trajectory_log(shared_data / ICL / "clean_micro" / "trajectory_open3d_pipeline.log")
    assert len(est) == 211 and np.allclose(est[0], np.eye(4))
    # README: over 0 -> 4 the pipeline's relative pose matches the dataset GT to ~0.07 deg / 1.7 mm
    rel_gt = np.linalg.inv(gt[4]) @ gt[0]
    rel_est = np.linalg.inv(est[4]) @ est[0]
    assert np.linalg.norm(rel_gt[:3, 3] - rel_est[:3, 3]) < 0.003
    K = read_intrinsics_json(shared_data / ICL / "sample5_noisy" / "camera_primesense.json")
    assert K == Intrinsics(525.0, 525.0, 319.5, 239.5)
    bad = tmp_path / "t.log"
    bad.write_text("0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="line 6: frame 0 appears twice"):
        read_trajectory_log(bad)
    bad.write_text("0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(InputError, match="line 1: .*truncated"):
        read_trajectory_log(bad)


def test_bad_frames(shared_data, tmp_path):
    src = shared_data / "7scenes_redkitchen" / "frames"
    for name in ("frame-000008.color.png", "frame-000008.pose.txt", "frame-000018.color.png",
                 "frame-000018.depth.png"):
        shutil.copy(src / name, tmp_path / name)
    # an 8-bit depth image is refused, a missing pose leaves the frame out, bad poses are refused
    Image.fromarray(np.zeros((480, 640), np.uint8)).save(tmp_path / "frame-000008.depth.png")
    (tmp_path / "frame-000018.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    seq = RGBDSequence.detect(tmp_path)
    assert seq.frames == [8, 18] and any("camera-intrinsics" in w for w in seq.warnings)
    with pytest.raises(InputError, match=r"depth\.png: depth image is not 16-bit.*mode L"):
        seq.depth(8)
    with pytest.raises(InputError, match=r"pose\.txt: camera-to-world pose has the wrong shape"):
        seq.pose(18)
    (tmp_path / "frame-000018.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 inf\n")
    seq = RGBDSequence.detect(tmp_path)
    with pytest.raises(InputError, match="NaN/Inf"):
        seq.pose(18)
    (tmp_path / "frame-000018.pose.txt").unlink()
    assert RGBDSequence.detect(tmp_path).frames == [8]
    (tmp_path / "frame-000008.color.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="cannot read image"):
        RGBDSequence.detect(tmp_path).color(8)
