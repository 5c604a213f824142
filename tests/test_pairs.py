"""The npz pair format: every shared pair loads, save/load round-trips, malformed files are refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gegs.data.pairs import load_pair, pair_summary, save_pair
from gegs.errors import InputError
from gegs.geometry.se3 import is_rigid, make_T, so3_exp
from gegs.types import Pair, PointCloud

pytestmark = pytest.mark.shared_data

SHARED_PAIRS = [
    "7scenes_redkitchen_f0008_f0018", "7scenes_redkitchen_f0008_f0057", "7scenes_redkitchen_f0150_f0199",
    "icl_lr1_f0000_f0004_clean", "icl_lr1_f0000_f0004_noisy", "icl_lr1_f0000_f0030_clean_pseudogt",
    "icl_lr1_f0000_f0060_clean_pseudogt", "icl_lr1_f0150_f0210_clean_pseudogt",
    "nocolor_geotransformer_demo_src_to_ref", "nocolor_predator_demo_rk_bin34_to_bin21",
    "open3d_feature_cloud_bin_0_to_1",
]


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _small_arrays(n: int = 40, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "src_xyz": rng.normal(size=(n, 3)).astype(np.float32),
        "src_rgb": rng.uniform(size=(n, 3)).astype(np.float32),
        "tgt_xyz": rng.normal(size=(n + 5, 3)).astype(np.float32),
        "tgt_rgb": rng.uniform(size=(n + 5, 3)).astype(np.float32),
        "T_gt": make_T(so3_exp([0.1, -0.2, 0.3]), [0.5, 0.0, -1.0]),
        "meta": np.array(json.dumps({"dataset": "unit", "has_rgb": True})),
    }


def _write(tmp_path: Path, arrays: dict[str, np.ndarray], name: str = "p.npz") -> Path:
    p = tmp_path / name
    np.savez(p, **arrays)
    return p


def test_all_shared_pairs_are_present(shared_data):
    found = sorted(p.stem for p in (shared_data / "pairs").glob("*.npz"))
    assert found == sorted(SHARED_PAIRS)


@pytest.mark.parametrize("stem", SHARED_PAIRS)
def test_load_shared_pair(shared_data, stem):
    path = shared_data / "pairs" / f"{stem}.npz"
    pair = load_pair(path)
    raw = _arrays(path)
    assert pair.name == stem
    for side in ("src", "tgt"):
        cloud = getattr(pair, side)
        assert cloud.xyz.dtype == np.float32 and cloud.xyz.ndim == 2 and cloud.xyz.shape[1] == 3
        assert len(cloud) == raw[f"{side}_xyz"].shape[0] >= 1000
        np.testing.assert_array_equal(cloud.xyz, raw[f"{side}_xyz"])
        assert np.isfinite(cloud.xyz).all()
        if stem.startswith("nocolor_"):
            assert cloud.rgb is None  # meta.has_rgb is false: the stored grey is not a color
        else:
            assert cloud.rgb is not None and cloud.rgb.dtype == np.float32 and cloud.rgb.shape == cloud.xyz.shape
            assert 0.0 <= cloud.rgb.min() and cloud.rgb.max() <= 1.0
    assert pair.T_gt.dtype == np.float64 and pair.T_gt.shape == (4, 4)
    assert is_rigid(pair.T_gt, tol=1e-3)
    assert isinstance(pair.meta, dict) and pair.meta["gt_kind"].split()[0] in (
        "dataset_gt", "pseudo_gt", "documented_identity")
    s = pair_summary(pair)
    assert s == {"name": stem, "n_src": len(pair.src), "n_tgt": len(pair.tgt), "has_gt": True,
                 "has_rgb": not stem.startswith("nocolor_"), "meta": pair.meta}
    json.dumps(s)


def test_round_trip_bit_exact(shared_data, tmp_path):
    src_file = shared_data / "pairs" / "icl_lr1_f0000_f0004_noisy.npz"
    pair = load_pair(src_file)
    out = save_pair(tmp_path / "sub" / "copy.npz", pair)
    assert out == tmp_path / "sub" / "copy.npz" and out.is_file()
    # the written archive has the format's keys/dtypes and loads without pickle
    orig, new = _arrays(src_file), _arrays(out)
    assert sorted(new) == sorted(orig)
    for k in ("src_xyz", "src_rgb", "tgt_xyz", "tgt_rgb", "T_gt"):
        assert new[k].dtype == orig[k].dtype and new[k].shape == orig[k].shape
        np.testing.assert_array_equal(new[k], orig[k])
    assert new["meta"].shape == () and new["meta"].dtype.kind == "U"
    assert json.loads(str(new["meta"])) == json.loads(str(orig["meta"]))
    back = load_pair(out)
    assert back.name == "copy" and back.meta == pair.meta
    np.testing.assert_array_equal(back.T_gt, pair.T_gt)
    for side in ("src", "tgt"):
        np.testing.assert_array_equal(getattr(back, side).xyz, getattr(pair, side).xyz)
        np.testing.assert_array_equal(getattr(back, side).rgb, getattr(pair, side).rgb)


def test_round_trip_no_rgb_and_no_gt(tmp_path):
    a = _small_arrays()
    pair = Pair(PointCloud(a["src_xyz"]), PointCloud(a["tgt_xyz"], a["tgt_rgb"]), None,
                {"dataset": "unit", "overlap_src": np.float32(0.5), "ids": np.arange(3)}, name="x")
    p = save_pair(tmp_path / "nogt.npz", pair)
    raw = _arrays(p)
    assert "T_gt" not in raw
    assert np.all(raw["src_rgb"] == np.float32(0.5)) and raw["src_rgb"].shape == a["src_xyz"].shape
    meta = json.loads(str(raw["meta"]))
    assert meta["has_rgb"] is False and meta["ids"] == [0, 1, 2] and meta["overlap_src"] == 0.5
    back = load_pair(p)
    assert back.T_gt is None and not back.has_gt
    assert back.src.rgb is None and back.tgt.rgb is None  # has_rgb is one flag for the pair
    np.testing.assert_array_equal(back.src.xyz, a["src_xyz"])
    assert pair_summary(back)["has_rgb"] is False


def test_missing_key_names_found_and_needed(tmp_path):
    a = _small_arrays()
    del a["tgt_xyz"]
    with pytest.raises(InputError) as e:
        load_pair(_write(tmp_path, a))
    msg = str(e.value)
    assert "p.npz" in msg and "missing keys ['tgt_xyz']" in msg and "src_rgb" in msg and "required" in msg


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("src_xyz", np.zeros((40, 2), np.float32), ["[src_xyz]", "wrong shape", "(N, 3)", "(40, 2)"]),
        ("src_xyz", np.array(["a"] * 120).reshape(40, 3), ["[src_xyz]", "real numbers"]),
        ("tgt_rgb", np.zeros((44, 3), np.float32), ["[tgt_rgb]", "different lengths", "45 rows", "44 rows"]),
        ("src_rgb", np.full((40, 3), 300.0, np.float32), ["[src_rgb]", "colors out of range", "0..255"]),
        ("src_rgb", np.full((40, 3), -1, np.int32), ["[src_rgb]", "colors out of range"]),
        ("src_rgb", np.full((40, 3), True), ["[src_rgb]", "not numbers"]),
        ("T_gt", make_T(1.2 * np.eye(3)), ["[T_gt]", "not rigid"]),
        ("T_gt", np.eye(3), ["[T_gt]", "(4, 4)"]),
        ("T_gt", np.full((4, 4), np.nan), ["[T_gt]", "NaN/Inf"]),
    ],
)
def test_malformed_arrays(tmp_path, key, value, words):
    a = _small_arrays()
    a[key] = value
    with pytest.raises(InputError) as e:
        load_pair(_write(tmp_path, a))
    for w in words:
        assert w in str(e.value)


def test_garbage_and_wrong_containers(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00\x01not a zip file at all" * 10)
    with pytest.raises(InputError, match=r"junk\.npz: not a readable npz archive"):
        load_pair(junk)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="npz"):
        load_pair(empty)
    npy = tmp_path / "single.npz"
    with npy.open("wb") as f:
        np.save(f, np.zeros((5, 3)))
    with pytest.raises(InputError, match="single .npy array"):
        load_pair(npy)
    obj = _small_arrays()
    obj["src_xyz"] = np.array([None] * 3, dtype=object)
    with pytest.raises(InputError, match="cannot be read"):
        load_pair(_write(tmp_path, obj, "obj.npz"))
    with pytest.raises(InputError, match="not found"):
        load_pair(tmp_path / "nope.npz")


def test_nan_rows_dropped_with_count(tmp_path):
    a = _small_arrays()
    a["src_xyz"][[3, 7, 11]] = np.nan
    a["src_xyz"][20, 1] = np.inf
    a["tgt_rgb"][0, 0] = np.nan
    with pytest.warns(UserWarning) as rec:
        pair = load_pair(_write(tmp_path, a))
    texts = [str(w.message) for w in rec]
    assert any("[src_xyz/src_rgb]: dropped 4 of 40 points with NaN/Inf" in t for t in texts)
    assert any("[tgt_xyz/tgt_rgb]: dropped 1 of 45 points" in t for t in texts)
    assert len(pair.src) == 36 and len(pair.src.rgb) == 36 and np.isfinite(pair.src.xyz).all()
    assert any("dropped 4 of 40" in w for w in pair.src.warnings)
    assert len(pair.tgt) == 44 and "dropped 1 of 45" in pair.tgt.warnings[0]
    keep = np.setdiff1d(np.arange(40), [3, 7, 11, 20])
    np.testing.assert_array_equal(pair.src.xyz, a["src_xyz"][keep])
    np.testing.assert_array_equal(pair.src.rgb, a["src_rgb"][keep])


def test_too_few_points_after_dropping(tmp_path):
    a = _small_arrays()
    a["tgt_xyz"][:30] = np.nan
    with pytest.warns(UserWarning), pytest.raises(InputError, match=r"\[tgt_xyz\]: too few valid points"):
        load_pair(_write(tmp_path, a))


def test_lenient_inputs(tmp_path):
    a = _small_arrays()
    a["src_rgb"] = (a["src_rgb"] * 255).astype(np.uint8)
    a["src_xyz"] = a["src_xyz"].astype(np.float64)
    a["meta"] = np.array("{not json")
    del a["tgt_rgb"]
    with pytest.warns(UserWarning) as rec:
        pair = load_pair(_write(tmp_path, a))
    texts = " | ".join(str(w.message) for w in rec)
    assert "not JSON" in texts and "no 'tgt_rgb' key" in texts
    assert pair.meta == {"raw": "{not json"}
    assert pair.src.xyz.dtype == np.float32 and pair.src.rgb.dtype == np.float32
    np.testing.assert_allclose(pair.src.rgb, a["src_rgb"] / 255.0, atol=1e-7)
    assert pair.tgt.rgb is None
    del a["meta"]
    del a["T_gt"]
    with pytest.warns(UserWarning):
        pair = load_pair(_write(tmp_path, a, "nometa.npz"))
    assert pair.meta == {} and pair.T_gt is None


def test_save_refuses_bad_pairs(tmp_path):
    a = _small_arrays()
    bad_T = Pair(PointCloud(a["src_xyz"]), PointCloud(a["tgt_xyz"]), 2 * np.eye(4), name="b")
    with pytest.raises(InputError, match=r"pair 'b' \[T_gt\]: transform is not rigid"):
        save_pair(tmp_path / "b.npz", bad_T)
    bad_rgb = Pair(PointCloud(a["src_xyz"], a["tgt_rgb"]), PointCloud(a["tgt_xyz"]))
    with pytest.raises(InputError, match=r"\[src_rgb\]"):
        save_pair(tmp_path / "c.npz", bad_rgb)
    assert not list(tmp_path.iterdir())  # nothing half-written


@pytest.mark.parametrize(
    "key, value, dtype, got",
    [
        ("src_xyz", 1e30, np.float32, "1e+30"),  # the probe's file: ended in "SVD did not converge"
        ("tgt_xyz", 1e300, np.float64, "1e+300"),  # overflows float32: must not be dropped as Inf
        ("src_xyz", 2e5, np.float64, "millimetres"),
    ],
)
def test_coordinates_out_of_range(tmp_path, key, value, dtype, got):
    """load_pair applies read_cloud's range check (|coord| <= DEFAULT_MAX_ABS_COORD metres, same message)."""
    from gegs.io import DEFAULT_MAX_ABS_COORD

    a = _small_arrays()
    xyz = a[key].astype(dtype)
    xyz[3, 1] = value
    a[key] = xyz
    with pytest.raises(InputError) as e:
        load_pair(_write(tmp_path, a))
    msg = str(e.value)
    assert e.value.field == key and "p.npz" in msg, msg
    for w in ("coordinates out of range", "not in metres", f"|coord| <= {DEFAULT_MAX_ABS_COORD:g} m", got):
        assert w in msg, msg
    a[key][3, 1] = DEFAULT_MAX_ABS_COORD  # the limit itself is allowed
    assert len(load_pair(_write(tmp_path, a, "ok.npz")).src) == 40


def test_the_demo_pair_is_the_packaged_real_scan_pair_unless_asked_for_the_synthetic_one(tmp_path):
    """'demo' is the two ICL-NUIM scans shipped in the package (origin and license beside the file), read
    from the package without copying; 'synthetic' generates the old demo into the home once; anything
    else is refused by name."""
    from app.pairs import PairStore
    from gegs.data.demo import REAL_DEMO

    assert REAL_DEMO.is_file() and (REAL_DEMO.parent / "README.md").is_file()
    assert "License" in (REAL_DEMO.parent / "README.md").read_text()
    real = PairStore(tmp_path / "a").get("demo")
    assert real.T_gt is not None and 20_000 < len(real.src.xyz) < 40_000 and real.src.rgb is not None
    assert "ICL-NUIM" in str(real.meta.get("dataset")) and not list((tmp_path / "a" / "pairs").glob("*.npz"))
    synth = PairStore(tmp_path / "b", demo="synthetic").get("demo")
    assert (tmp_path / "b" / "pairs" / "demo.npz").is_file() and len(synth.src.xyz) != len(real.src.xyz)
    with pytest.raises(ValueError, match="demo must be one of"):
        PairStore(tmp_path / "c", demo="fake")


def test_pair_colors_follow_the_one_color_rule_of_every_input(tmp_path):
    """Issue #24: a float color array peaking at 200 was rescaled by read_cloud and gegs.register but
    refused by load_pair. Now every way arrays enter reads it the same (COLOR_RULE: 0-255, noted)."""
    from gegs.io import read_cloud
    from gegs.types import cloud_from_arrays

    a = _small_arrays()
    a["src_rgb"] = (np.linspace(0, 200, a["src_xyz"].shape[0] * 3).reshape(-1, 3)).astype(np.float32)
    pair = load_pair(_write(tmp_path, a))
    mem = cloud_from_arrays(a["src_xyz"], a["src_rgb"], "source")
    ply = tmp_path / "src.xyzrgb"
    np.savetxt(ply, np.hstack([a["src_xyz"], a["src_rgb"]]))
    f = read_cloud(ply)
    assert np.allclose(pair.src.rgb, a["src_rgb"] / 255.0, atol=1e-6)
    assert np.allclose(mem.rgb, pair.src.rgb) and np.allclose(f.rgb, pair.src.rgb, atol=1e-5)
    for c in (pair.src, mem, f):
        assert any("0-255" in w for w in c.warnings), c.warnings


def test_saved_pairs_are_private_to_their_owner(tmp_path):
    """A pair file may hold a user's upload: written 0600 (as the mkstemp-based write was), atomically."""
    import os
    import stat

    path = _write(tmp_path, _small_arrays())
    pair = load_pair(path)
    out = save_pair(tmp_path / "again.npz", pair)
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o600
    assert not list(tmp_path.glob(".*.tmp"))
