"""Tests for gegs.io: round trips of every format, the real shared files, and malformed inputs.

Every malformed case asserts an InputError whose message names the file and says what is wrong.
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import numpy as np
import pytest

from gegs.errors import InputError
from gegs.io import (
    DEFAULT_MIN_POINTS,
    SUPPORTED_EXTENSIONS,
    describe,
    read_cloud,
    read_transform,
    write_cloud,
    write_ply,
)
from gegs.types import PointCloud


def _cloud(n: int = 200, color: bool = True, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-3.0, 3.0, size=(n, 3)).astype(np.float32)
    rgb = rng.uniform(0.0, 1.0, size=(n, 3)).astype(np.float32) if color else None
    return PointCloud(xyz, rgb, "synthetic")


def _raises(path: Path | str, *words: str, **kw) -> InputError:
    """read_cloud(path) must raise an InputError naming the file and containing each word (any case)."""
    with pytest.raises(InputError) as ei:
        read_cloud(path, **kw)
    msg = str(ei.value)
    assert Path(path).name in msg, msg
    for w in words:
        assert re.search(w, msg, re.IGNORECASE), f"{w!r} not in {msg!r}"
    assert "\n" not in msg
    return ei.value


def _rigid(angle: float = 0.3) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [0.1, -2.0, 3.5]
    return T


# --------------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", SUPPORTED_EXTENSIONS)
@pytest.mark.parametrize("color", [True, False])
def test_round_trip_every_format(tmp_path: Path, ext: str, color: bool) -> None:
    cloud = _cloud(color=color)
    p = tmp_path / f"cloud{ext}"
    write_cloud(p, cloud)
    back = read_cloud(p)
    assert back.name == p.name
    assert back.xyz.dtype == np.float32 and back.xyz.shape == cloud.xyz.shape
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    if color:
        assert back.rgb is not None and back.rgb.dtype == np.float32
        assert np.abs(back.rgb - cloud.rgb).max() <= 1 / 255 + 1e-6
        assert back.rgb.min() >= 0.0 and back.rgb.max() <= 1.0
        assert back.warnings == []
    else:
        assert back.rgb is None
        assert any("no color" in w for w in back.warnings)


def test_ascii_ply_round_trip(tmp_path: Path) -> None:
    cloud = _cloud(50)
    p = tmp_path / "a.ply"
    write_ply(p, cloud, binary=False)
    assert p.read_bytes().startswith(b"ply\nformat ascii 1.0\n")
    back = read_cloud(p)
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    assert np.abs(back.rgb - cloud.rgb).max() <= 1 / 255 + 1e-6


def test_color3dmatch_npy_n6(tmp_path: Path) -> None:
    xyz = np.random.default_rng(1).normal(size=(100, 3))
    rgb = np.linspace(0, 1, 300).reshape(100, 3)
    p = tmp_path / "cloud_bin_3.npy"
    np.save(p, np.hstack([xyz, rgb]))  # float64, the Color3DMatch layout
    c = read_cloud(p)
    np.testing.assert_allclose(c.xyz, xyz.astype(np.float32))
    np.testing.assert_allclose(c.rgb, rgb, atol=1e-7)
    assert c.warnings == []


def test_uint8_colors_scaled(tmp_path: Path) -> None:
    xyz = np.random.default_rng(2).normal(size=(40, 3)).astype(np.float32)
    rgb = np.tile(np.array([[0, 128, 255]], dtype=np.uint8), (40, 1))
    p = tmp_path / "u8.npz"
    np.savez(p, points=xyz, colors=rgb)
    c = read_cloud(p)
    np.testing.assert_allclose(c.rgb[0], [0.0, 128 / 255, 1.0], atol=1e-7)
    assert c.warnings == []


def test_float_colors_0_255_scaled_with_warning(tmp_path: Path) -> None:
    xyz = np.random.default_rng(3).normal(size=(30, 3))
    rgb = np.full((30, 3), 200.0)
    p = tmp_path / "c255.xyzrgb"
    np.savetxt(p, np.hstack([xyz, rgb]), delimiter=",", header="x,y,z,r,g,b")
    c = read_cloud(p)
    np.testing.assert_allclose(c.rgb, 200 / 255, atol=1e-6)
    assert any("0-255" in w for w in c.warnings)


def test_ply_float_color_properties_not_divided_twice(tmp_path: Path) -> None:
    # Open3D divides float color properties by 255 too; read_cloud must undo that.
    rows = "\n".join(f"{i} {i * 2} {i * 3} 0.5 0.25 1.0" for i in range(20))
    hdr = ("ply\nformat ascii 1.0\nelement vertex 20\nproperty float x\nproperty float y\nproperty float z\n"
           "property float red\nproperty float green\nproperty float blue\nend_header\n")
    p = tmp_path / "fc.ply"
    p.write_text(hdr + rows + "\n")
    c = read_cloud(p)
    np.testing.assert_allclose(c.rgb[0], [0.5, 0.25, 1.0], atol=1e-6)


def test_nan_colors_become_grey(tmp_path: Path) -> None:
    xyz = np.random.default_rng(4).normal(size=(50, 3))
    rgb = np.full((50, 3), 0.2)
    rgb[[3, 7], 1] = np.nan
    p = tmp_path / "nancol.npz"
    np.savez(p, xyz=xyz, rgb=rgb)
    c = read_cloud(p)
    np.testing.assert_allclose(c.rgb[3], 0.5)
    np.testing.assert_allclose(c.rgb[0], 0.2, atol=1e-7)
    assert any("set 2 of 50" in w and "grey" in w for w in c.warnings)


def test_describe(tmp_path: Path) -> None:
    xyz = np.array([[0, 0, 0], [2, 4, 6]] * 10, dtype=np.float32)
    rgb = np.array([[0, 0.5, 1], [1, 0.5, 0]] * 10, dtype=np.float32)
    d = describe(PointCloud(xyz, rgb, "x", ["w"]))
    assert d["num_points"] == 20
    assert d["bounds_min"] == [0, 0, 0] and d["bounds_max"] == [2, 4, 6]
    assert d["extent"] == [2, 4, 6] and d["centroid"] == [1, 2, 3]
    assert d["has_color"] is True
    np.testing.assert_allclose(d["color_mean"], [0.5, 0.5, 0.5])
    np.testing.assert_allclose(d["color_std"], [0.5, 0.0, 0.5])
    assert d["warnings"] == ["w"]
    d2 = describe(PointCloud(xyz))
    assert d2["has_color"] is False and d2["color_mean"] is None


# --------------------------------------------------------------------------------------------------
# the real shared files
# --------------------------------------------------------------------------------------------------


def test_shared_feature_pcd(shared_data: Path) -> None:
    c = read_cloud(shared_data / "open3d_testdata/Feature/cloud_bin_0.pcd")
    assert len(c) == 3903 and c.rgb is not None and c.rgb.shape == (3903, 3)
    assert 0.0 <= c.rgb.min() and c.rgb.max() <= 1.0 and c.rgb.max() > 0.5
    assert np.isfinite(c.xyz).all()


def test_shared_mesh_ply_reads_vertices(shared_data: Path) -> None:
    c = read_cloud(shared_data / "open3d_testdata/ColoredICP/frag_115.ply")
    assert len(c) == 64365 and c.rgb is not None
    assert c.warnings == []
    d = describe(c)
    assert all(0.1 < e < 20 for e in d["extent"])  # a room-scale fragment, in metres


def test_shared_legacy_pth(shared_data: Path) -> None:
    c = read_cloud(shared_data / "3dmatch_geometry_only/predator_demo/cloud_bin_21.pth")
    assert len(c) == 25337 and c.rgb is None
    assert any("no color" in w for w in c.warnings)
    assert c.xyz.dtype == np.float32


def test_shared_geotransformer_npy(shared_data: Path) -> None:
    p = shared_data / "3dmatch_geometry_only/geotransformer_demo/src.npy"
    c = read_cloud(p)
    assert len(c) == 15953 and c.rgb is None
    np.testing.assert_array_equal(c.xyz, np.load(p).astype(np.float32))
    T = read_transform(shared_data / "3dmatch_geometry_only/geotransformer_demo/gt.npy")
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])


def test_truncated_shared_mesh_ply(shared_data: Path, tmp_path: Path) -> None:
    data = (shared_data / "open3d_testdata/ColoredICP/frag_115.ply").read_bytes()
    body = data.index(b"end_header\n") + len(b"end_header\n")
    # Open3D returns all 64365 "vertices" for this (zeros after the cut); read_cloud must refuse.
    p = tmp_path / "frag_cut.ply"
    p.write_bytes(data[: body + 64365 * 27 // 2])
    _raises(p, "truncated", "64365")
    # Cut inside the faces: the vertices are complete, so they are read, with a warning.
    p2 = tmp_path / "frag_faces_cut.ply"
    p2.write_bytes(data[: body + 64365 * 27 + 1000])
    c = read_cloud(p2)
    assert len(c) == 64365 and any("truncated" in w for w in c.warnings)


# --------------------------------------------------------------------------------------------------
# malformed inputs
# --------------------------------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    _raises(tmp_path / "nope.ply", "not found")


def test_empty_file(tmp_path: Path) -> None:
    p = tmp_path / "empty.pcd"
    p.write_bytes(b"")
    _raises(p, "empty")


def test_unknown_extension(tmp_path: Path) -> None:
    p = tmp_path / "cloud.las"
    p.write_bytes(b"1 2 3\n")
    e = _raises(p, "extension", r"\.ply", r"\.pth")
    assert ".las" in str(e)


def test_garbage_ply(tmp_path: Path) -> None:
    p = tmp_path / "garbage.ply"
    p.write_bytes(bytes(range(256)) * 20)
    _raises(p, "not a PLY")


def test_truncated_binary_ply(tmp_path: Path) -> None:
    p = tmp_path / "cut.ply"
    write_ply(p, _cloud(1000))
    data = p.read_bytes()
    p.write_bytes(data[:-5000])
    _raises(p, "truncated", "1000 vertices")


def test_ascii_ply_header_lies(tmp_path: Path) -> None:
    p = tmp_path / "lies.ply"
    write_ply(p, _cloud(100), binary=False)
    p.write_bytes(p.read_bytes().replace(b"element vertex 100", b"element vertex 150"))
    e = _raises(p, "header lies", "150 vertex lines", "got 100")
    assert e.field == "element vertex"


def test_ply_without_xyz(tmp_path: Path) -> None:
    p = tmp_path / "noxyz.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n")
    _raises(p, "x/y/z")


def test_truncated_pcd(tmp_path: Path) -> None:
    p = tmp_path / "cut.pcd"
    write_cloud(p, _cloud(500))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    _raises(p, "truncated", "500 points")


def test_pcd_points_inconsistent(tmp_path: Path) -> None:
    p = tmp_path / "inc.pcd"
    write_cloud(p, _cloud(100))
    p.write_bytes(p.read_bytes().replace(b"POINTS 100\n", b"POINTS 90\n"))
    _raises(p, "POINTS", "WIDTH")


def test_nan_inf_points_dropped_with_count(tmp_path: Path) -> None:
    xyz = np.random.default_rng(5).normal(size=(5000, 3))
    xyz[:10, 0] = np.nan
    xyz[10:12, 2] = np.inf
    rgb = np.random.default_rng(6).uniform(size=(5000, 3))
    p = tmp_path / "nan.ply"
    write_ply(p, PointCloud(xyz, rgb))
    c = read_cloud(p)
    assert len(c) == 4988 and c.rgb.shape == (4988, 3)
    np.testing.assert_allclose(c.rgb, rgb[12:], atol=1 / 255)
    assert "dropped 12 of 5000 points with NaN/Inf coordinates" in c.warnings


def test_all_nan_refused(tmp_path: Path) -> None:
    p = tmp_path / "allnan.npy"
    np.save(p, np.full((100, 3), np.nan))
    _raises(p, "NaN/Inf", "100 of 100")


def test_too_few_points(tmp_path: Path) -> None:
    p = tmp_path / "few.xyzrgb"
    write_cloud(p, _cloud(DEFAULT_MIN_POINTS - 1))
    _raises(p, "too few points", f"at least {DEFAULT_MIN_POINTS}", f"got {DEFAULT_MIN_POINTS - 1}")
    assert len(read_cloud(p, min_points=5)) == DEFAULT_MIN_POINTS - 1


def test_coordinates_absurd(tmp_path: Path) -> None:
    xyz = np.random.default_rng(7).normal(size=(100, 3))
    xyz[5] = [1e7, 0, 0]
    p = tmp_path / "big.npy"
    np.save(p, xyz)
    _raises(p, "coordinates", "not in metres", "1e\\+07")


def test_npy_four_columns(tmp_path: Path) -> None:
    p = tmp_path / "four.npy"
    np.save(p, np.zeros((100, 4)))
    _raises(p, "shape", r"\(N, 6\)", r"\(100, 4\)")


def test_npz_wrong_keys(tmp_path: Path) -> None:
    p = tmp_path / "keys.npz"
    np.savez(p, foo=np.zeros((100, 3)), bar=np.zeros((100, 3)))
    _raises(p, "no positions", "'bar', 'foo'", "xyz/points/pos")


def test_npz_pair_file(tmp_path: Path) -> None:
    p = tmp_path / "pair.npz"
    z = np.zeros((100, 3), np.float32)
    np.savez(p, src_xyz=z, src_rgb=z, tgt_xyz=z, tgt_rgb=z, T_gt=np.eye(4))
    _raises(p, "pair file", "load_pair")


def test_npz_mismatched_lengths(tmp_path: Path) -> None:
    p = tmp_path / "mis.npz"
    np.savez(p, xyz=np.zeros((100, 3)), rgb=np.zeros((90, 3)))
    e = _raises(p, "do not match", r"\(100, 3\)", r"\(90, 3\)")
    assert e.field == "rgb"


def test_xyzrgb_non_numeric_line(tmp_path: Path) -> None:
    lines = ["# x y z r g b"] + [f"{i} {i} {i} 0.1 0.2 0.3" for i in range(30)]
    lines[8] = "7 7 seven 0.1 0.2 0.3"
    p = tmp_path / "bad.xyzrgb"
    p.write_text("\n".join(lines) + "\n")
    _raises(p, "non-numeric", "line 9", "seven")


def test_txt_inconsistent_columns(tmp_path: Path) -> None:
    lines = [f"{i} {i} {i}" for i in range(30)]
    lines[4] = "1 2 3 4 5 6"
    p = tmp_path / "cols.txt"
    p.write_text("\n".join(lines))
    _raises(p, "columns", "line 5")


def test_pickled_object_npy_refused(tmp_path: Path) -> None:
    p = tmp_path / "obj.npy"
    np.save(p, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    _raises(p, "pickled")


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_legacy_pth_refused(tmp_path: Path) -> None:
    marker = tmp_path / "PWNED"
    p = tmp_path / "evil.pth"
    p.write_bytes(pickle.dumps(_Evil(marker), protocol=2))
    _raises(p, "refusing", "system")
    assert not marker.exists()


def test_malicious_zip_pth_refused(tmp_path: Path) -> None:
    import torch

    marker = tmp_path / "PWNED"
    p = tmp_path / "evil_zip.pth"
    torch.save({"xyz": _Evil(marker)}, p)
    _raises(p, "refusing", "system")
    assert not marker.exists()


def test_legacy_pth_with_tensor(tmp_path: Path) -> None:
    import torch

    xyz = torch.rand(64, 3)
    p = tmp_path / "legacy_tensor.pth"
    torch.save(xyz, p, _use_new_zipfile_serialization=False)
    c = read_cloud(p)
    np.testing.assert_array_equal(c.xyz, xyz.numpy())


def test_garbage_pth_npz(tmp_path: Path) -> None:
    for name in ("junk.pth", "junk.npz", "junk.npy", "junk.pcd"):
        p = tmp_path / name
        p.write_bytes(b"\x00\x01garbage\xff" * 50)
        with pytest.raises(InputError) as ei:
            read_cloud(p)
        assert name in str(ei.value)


# --------------------------------------------------------------------------------------------------
# read_transform
# --------------------------------------------------------------------------------------------------


def test_read_transform_good_file_and_text(tmp_path: Path) -> None:
    T = _rigid()
    p = tmp_path / "T.txt"
    np.savetxt(p, T)
    np.testing.assert_allclose(read_transform(p), T, atol=1e-15)
    np.testing.assert_allclose(read_transform(str(p)), T, atol=1e-15)
    text = "\n".join(", ".join(f"{v:.17g}" for v in row) for row in T)
    np.testing.assert_allclose(read_transform(text), T, atol=1e-15)
    np.testing.assert_allclose(read_transform(text.encode()), T, atol=1e-15)
    assert read_transform(p).dtype == np.float64


def test_read_transform_3x4() -> None:
    T = _rigid(1.0)
    text = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in T[:3])
    np.testing.assert_allclose(read_transform(text), T, atol=1e-15)


def test_read_transform_bad_count(tmp_path: Path) -> None:
    p = tmp_path / "T15.txt"
    p.write_text(" ".join(["0"] * 15))
    with pytest.raises(InputError) as ei:
        read_transform(p)
    msg = str(ei.value)
    assert "T15.txt" in msg and "16" in msg and "got 15" in msg


def test_read_transform_non_rigid() -> None:
    T = _rigid()
    T[:3, :3] *= 1.1  # scaled
    with pytest.raises(InputError, match="orthonormal") as ei:
        read_transform("\n".join(" ".join(map(str, r)) for r in T))
    assert str(ei.value).startswith("transform")
    R = np.diag([1.0, 1.0, -1.0, 1.0])  # a reflection
    with pytest.raises(InputError, match="reflection"):
        read_transform("\n".join(" ".join(map(str, r)) for r in R))
    B = np.eye(4)
    B[3, 0] = 0.5
    with pytest.raises(InputError, match="last row"):
        read_transform("\n".join(" ".join(map(str, r)) for r in B))


def test_read_transform_nan_and_non_numeric(tmp_path: Path) -> None:
    T = np.eye(4).astype(object)
    T[0, 3] = "nan"
    with pytest.raises(InputError, match="NaN"):
        read_transform("\n".join(" ".join(map(str, r)) for r in T))
    p = tmp_path / "Tx.txt"
    p.write_text("1 0 0 0\n0 1 0 abc\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"Tx\.txt.*non-numeric.*line 2"):
        read_transform(p)
    with pytest.raises(InputError, match=r"missing\.txt.*not found"):
        read_transform(tmp_path / "missing.txt")
