"""3DMatch gt.log / gt.info and Color3DMatch-style scene folders, against the shared Predator demo."""

from __future__ import annotations

import numpy as np
import pytest

from gegs.data.pairs import load_pair
from gegs.data.threedmatch import (
    Color3DMatchScene,
    LogEntry,
    is_adjacent,
    load_color3dmatch_cloud,
    log_entry_to_pair_T,
    read_gt_info,
    read_gt_log,
    write_gt_info,
    write_gt_log,
)
from gegs.errors import InputError
from gegs.geometry.neighbors import overlap_fraction
from gegs.geometry.se3 import is_rigid, make_T, so3_exp

pytestmark = pytest.mark.shared_data

DEMO = "3dmatch_geometry_only/predator_demo/3DLoMatch_7-scenes-redkitchen_gt"


@pytest.fixture(scope="module")
def log_entries(shared_data):
    return read_gt_log(shared_data / f"{DEMO}.log")


@pytest.fixture(scope="module")
def info(shared_data):
    return read_gt_info(shared_data / f"{DEMO}.info")


def test_read_gt_log_and_info(log_entries, info):
    assert len(log_entries) == 525 and len(info) == 525
    assert {(e.i, e.j) for e in log_entries} == set(info)
    e = next(e for e in log_entries if (e.i, e.j) == (21, 34))
    assert e.n == 60 and (e.src, e.tgt) == (34, 21)
    assert e.T.dtype == np.float64 and is_rigid(e.T, tol=1e-3)
    assert all(is_rigid(x.T, tol=1e-3) and x.n == 60 for x in log_entries)
    M = info[(21, 34)]
    assert M.shape == (6, 6) and M.dtype == np.float64
    np.testing.assert_allclose(M, M.T, atol=1e-9)
    assert M[0, 0] > 0


def test_entry_21_34_is_the_predator_pair_gt(shared_data, log_entries):
    """The entry '21 34 60' maps fragment 34 into 21's frame: it is T_gt of the bin34 -> bin21 pair."""
    e = next(e for e in log_entries if (e.i, e.j) == (21, 34))
    pair = load_pair(shared_data / "pairs" / "nocolor_predator_demo_rk_bin34_to_bin21.npz")
    T = log_entry_to_pair_T(e)
    np.testing.assert_allclose(T, pair.T_gt, atol=1e-9, rtol=0)
    # and it really aligns src (fragment 34) onto tgt (fragment 21), its inverse does not
    moved = pair.src.xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    inv = np.linalg.inv(T)
    wrong = pair.src.xyz.astype(np.float64) @ inv[:3, :3].T + inv[:3, 3]
    assert overlap_fraction(moved, pair.tgt.xyz, 0.0375) > 0.15
    assert overlap_fraction(wrong, pair.tgt.xyz, 0.0375) < 0.05


def test_write_read_round_trip(tmp_path, log_entries, info):
    p = write_gt_log(tmp_path / "gt.log", log_entries)
    back = read_gt_log(p)
    assert [(e.i, e.j, e.n) for e in back] == [(e.i, e.j, e.n) for e in log_entries]
    for a, b in zip(back, log_entries, strict=True):
        np.testing.assert_array_equal(a.T, b.T)
    q = write_gt_info(tmp_path / "gt.info", info, n=60)
    back_info = read_gt_info(q)
    assert list(back_info) == list(info)
    for k in info:
        np.testing.assert_array_equal(back_info[k], info[k])
    # arbitrary doubles survive too
    T = make_T(so3_exp([0.3, 0.2, -1.1]), [1 / 3, -2 / 7, 1e-17])
    write_gt_log(tmp_path / "x.log", [LogEntry(0, 5, 9, T)])
    np.testing.assert_array_equal(read_gt_log(tmp_path / "x.log")[0].T, T)


GOOD = "0\t2\t3\n1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"


@pytest.mark.parametrize(
    "text, line, words",
    [
        (GOOD + "\n1 2\n1 0 0 0\n", 7, ["bad header", "3 integers"]),
        (GOOD + "1 2 x\n", 6, ["bad header"]),
        (GOOD + "1 2 3\n1 0 0 0\n0 1 0\n", 8, ["bad matrix row", "4 numbers", "3 fields"]),
        (GOOD + "1 2 3\n1 0 0 0\n0 1 zero 0\n", 8, ["bad matrix row"]),
        (GOOD + "1 2 3\n1 0 0 0\n0 1 0 nan\n", 8, ["non-finite"]),
        (GOOD + "1 2 3\n1 0 0 0\n0 1 0 0\n", 6, ["truncated", "2 lines before end of file"]),
        (GOOD + "1 2 3\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 6, ["not rigid"]),
    ],
)
def test_malformed_gt_log(tmp_path, text, line, words):
    p = tmp_path / "gt.log"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        read_gt_log(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: line {line}:"), msg
    for w in words:
        assert w in msg


def test_malformed_gt_info(tmp_path):
    row = " ".join(["1"] * 6) + "\n"
    p = tmp_path / "gt.info"
    p.write_text("0 1 3\n" + row * 6 + "0 1 3\n" + row * 6)
    with pytest.raises(InputError, match=r"line 8: duplicate entry '0 1'"):
        read_gt_info(p)
    p.write_text("0 1 3\n" + row * 5 + "1 1 1 1 1\n")
    with pytest.raises(InputError, match=r"line 7: bad matrix row.*6 numbers"):
        read_gt_info(p)
    with pytest.raises(InputError, match="not found"):
        read_gt_info(tmp_path / "missing.info")
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match="not text"):
        read_gt_info(p)


def test_color3dmatch_scene(shared_data, tmp_path):
    pair = load_pair(shared_data / "pairs" / "7scenes_redkitchen_f0008_f0018.npz")
    scene = tmp_path / "7-scenes-redkitchen"
    scene.mkdir()
    # fragment 1 = the pair's source, fragment 0 = its target; the log entry "0 1 2" maps 1 into 0
    np.save(scene / "cloud_bin_0.npy", np.hstack([pair.tgt.xyz, pair.tgt.rgb]))
    np.save(scene / "cloud_bin_1.npy", np.hstack([pair.src.xyz, pair.src.rgb]))
    write_gt_log(scene / "gt.log", [LogEntry(0, 1, 2, pair.T_gt)])
    info = np.diag([5000.0, 5000, 5000, 30000, 30000, 4000])
    write_gt_info(scene / "gt.info", {(0, 1): info}, n=2)

    s = Color3DMatchScene(scene)
    assert s.fragments == [0, 1] and s.name == "7-scenes-redkitchen"
    c = s.load_cloud(1)
    np.testing.assert_array_equal(c.xyz, pair.src.xyz)
    np.testing.assert_array_equal(c.rgb, pair.src.rgb)
    pairs = list(s.pairs())
    assert len(pairs) == 1
    p = pairs[0]
    assert p.name == "7-scenes-redkitchen_bin1_to_bin0"
    np.testing.assert_array_equal(p.T_gt, pair.T_gt)
    np.testing.assert_array_equal(p.src.xyz, pair.src.xyz)
    np.testing.assert_array_equal(p.tgt.rgb, pair.tgt.rgb)
    assert p.meta["src_fragment"] == 1 and p.meta["tgt_fragment"] == 0 and p.meta["scene"] == s.name
    assert p.meta["adjacent"] is True and p.meta["info"] == info.tolist()
    assert p.meta["gt_kind"].startswith("dataset_gt")
    # 3DMatch RR evaluates only j - i > 1
    assert s.is_adjacent(0, 1) and is_adjacent(4, 3) and not is_adjacent(0, 2)
    assert list(s.pairs(skip_adjacent=True)) == []


def test_color3dmatch_errors(tmp_path):
    with pytest.raises(InputError, match="scene folder not found"):
        Color3DMatchScene(tmp_path / "none")
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(InputError, match=r"no fragments.*readme\.txt"):
        Color3DMatchScene(tmp_path)
    np.save(tmp_path / "cloud_bin_0.npy", np.zeros((100, 3)))
    s = Color3DMatchScene(tmp_path)
    with pytest.raises(InputError, match=r"cloud_bin_0\.npy: cloud array has the wrong shape.*\(100, 3\)"):
        s.load_cloud(0)
    with pytest.raises(InputError, match="fragment 7 is not in scene"):
        s.load_cloud(7)
    with pytest.raises(InputError, match="no pair list"):
        list(s.pairs())
    np.save(tmp_path / "cloud_bin_1.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="not a readable .npy"):
        load_color3dmatch_cloud(tmp_path / "cloud_bin_1.npy")
    bad = np.random.default_rng(0).uniform(size=(100, 6))
    bad[:, 3] *= 1000  # beyond 0-255 too: the one color rule (gegs.types.COLOR_RULE) refuses it
    np.save(tmp_path / "cloud_bin_2.npy", bad)
    with pytest.raises(InputError, match=r"rgb \(cols 3-5\).*colors out of range"):
        load_color3dmatch_cloud(tmp_path / "cloud_bin_2.npy")
