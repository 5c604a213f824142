"""The Python API (issue 15): ``gegs.register`` on Open3D clouds, arrays, tensors, gegs clouds and files;
Open3D's ``fitness``/``inlier_rmse``; bad inputs named; the README's Python section and the Open3D example."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import gegs
from gegs.errors import ConfigError, InputError
from gegs.types import Pair, PointCloud

REPO = Path(__file__).resolve().parents[1]
PAIR = "pairs/icl_lr1_f0000_f0004_clean.npz"


def o3d_cloud(xyz, rgb=None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(xyz, np.float64))
    if rgb is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(rgb, np.float64))
    return pc


@pytest.fixture(scope="module")
def small(shared_data) -> Pair:
    """A shared ICL-NUIM pair, every 4th point (~15k a side), colors on the 8-bit grid so that every
    input form (floats in [0, 1], 0-255, 8-bit PLY) holds exactly the same data."""
    pair = gegs.load_pair(shared_data / PAIR)

    def sub(c: PointCloud) -> PointCloud:
        return PointCloud(c.xyz[::4].copy(), (np.round(c.rgb[::4].astype(np.float64) * 255) / 255), c.name)

    return Pair(sub(pair.src), sub(pair.tgt), pair.T_gt, dict(pair.meta), name=pair.name)


@pytest.fixture(scope="module")
def coarse_only() -> gegs.RegistrationConfig:
    cfg = gegs.RegistrationConfig()
    cfg.fine.enabled = False  # what differs between the input forms is their conversion, not the fine stage
    return cfg


@pytest.fixture(scope="module")
def reference(small, coarse_only):
    res = gegs.register(small.src, small.tgt, config=coarse_only)
    assert res.success, res.reason
    return res


def test_import_gegs_is_light_and_the_api_is_at_the_top_level():
    code = ("import sys, gegs; heavy = [m for m in ('torch', 'open3d', 'scipy', 'numba', 'gegs.pipeline', "
            "'gegs.api') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    for name in ("register", "register_pair", "Pipeline", "RegistrationConfig", "RegistrationResult", "load_pair",
                 "PointCloud", "Pair", "InputError", "ConfigError"):
        assert name in dir(gegs) and name in gegs.__all__ and getattr(gegs, name) is not None
    from gegs.pipeline import Pipeline as BasePipeline
    from gegs.pipeline import RegistrationResult as BaseResult

    assert issubclass(gegs.Pipeline, BasePipeline) and issubclass(gegs.RegistrationResult, BaseResult)
    with pytest.raises(AttributeError, match="no_such_thing"):
        gegs.no_such_thing  # noqa: B018


def _forms(small: Pair, tmp: Path) -> dict[str, tuple]:
    import open3d as o3d
    import torch

    from gegs.io import write_cloud

    s, t = small.src, small.tgt
    tensor_pc = []
    for c in (s, t):
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(c.xyz))
        pc.point.colors = o3d.core.Tensor(np.round(c.rgb * 255).astype(np.uint8))  # the tensor API's 8-bit colors
        tensor_pc.append(pc)
    for c, side in ((s, "src"), (t, "tgt")):
        write_cloud(tmp / f"{side}.ply", c)
        write_cloud(tmp / f"{side}.npy", c)
    grad = torch.from_numpy(np.hstack([s.xyz, s.rgb]).astype(np.float32)).requires_grad_()
    return {
        "open3d": (o3d_cloud(s.xyz, s.rgb), o3d_cloud(t.xyz, t.rgb)),
        "open3d_tensor_api": tuple(tensor_pc),
        "array_rgb_0_1": (np.hstack([s.xyz, s.rgb]), np.hstack([t.xyz, t.rgb])),
        "array_rgb_0_255": (np.hstack([s.xyz, s.rgb * 255]), np.hstack([t.xyz, t.rgb * 255])),
        "tensor_rgb_0_1": (grad, torch.from_numpy(np.hstack([t.xyz, t.rgb]))),
        "tensor_rgb_0_255": (torch.from_numpy(np.hstack([s.xyz, s.rgb * 255])),
                             torch.from_numpy(np.hstack([t.xyz, t.rgb * 255]))),
        "path_ply": (tmp / "src.ply", str(tmp / "tgt.ply")),
        "path_npy": (str(tmp / "src.npy"), tmp / "tgt.npy"),
        "mixed": (o3d_cloud(s.xyz, s.rgb), str(tmp / "tgt.ply")),
    }


FORMS = ["open3d", "open3d_tensor_api", "array_rgb_0_1", "array_rgb_0_255", "tensor_rgb_0_1", "tensor_rgb_0_255",
         "path_ply", "path_npy", "mixed"]


@pytest.mark.parametrize("form", FORMS)
def test_every_input_form_gives_the_same_transform(small, coarse_only, reference, tmp_path, form):
    source, target = _forms(small, tmp_path)[form]
    res = gegs.register(source, target, config=coarse_only)
    assert isinstance(res, gegs.RegistrationResult) and res.success, res.reason
    np.testing.assert_allclose(res.transformation, reference.transform, rtol=0, atol=1e-6)
    assert res.fitness == pytest.approx(reference.fitness, abs=1e-6)
    assert res.inlier_rmse == pytest.approx(reference.inlier_rmse, rel=1e-5)


def test_a_reused_pipeline_gives_the_same_results(small, coarse_only, reference):
    events = []
    pipe = gegs.Pipeline(coarse_only, observers=[events.append])
    a = pipe.register(o3d_cloud(small.src.xyz, small.src.rgb), np.hstack([small.tgt.xyz, small.tgt.rgb]))
    b = pipe.run(small)  # a Pair, with its ground truth: metrics too
    for r in (a, b):
        np.testing.assert_array_equal(r.transform, reference.transform)
        assert r.fitness == reference.fitness
    assert b.metrics["rre_deg"] < 15 and a.metrics == {}
    assert [e.type for e in events].count("Finished") == 2


def test_fitness_and_inlier_rmse_are_open3ds(small, coarse_only, reference):
    import open3d as o3d

    evaluate = o3d.pipelines.registration.evaluate_registration
    src, tgt = o3d_cloud(small.src.xyz, small.src.rgb), o3d_cloud(small.tgt.xyz, small.tgt.rgb)
    default = gegs.register(src, tgt, config=coarse_only)
    assert default.max_correspondence_distance == pytest.approx(2 * coarse_only.preprocess.voxel)  # 0.05 m
    tight = gegs.register(src, tgt, config=coarse_only, max_correspondence_distance=0.01)
    for res in (default, tight):
        assert res.transformation is res.transform
        want = evaluate(src, tgt, res.max_correspondence_distance, res.transformation)
        assert res.fitness == pytest.approx(want.fitness, abs=1e-12)
        assert res.inlier_rmse == pytest.approx(want.inlier_rmse, rel=1e-9)
        assert 0 < res.fitness < 1
    assert tight.fitness < default.fitness
    # the same measure of any pose, e.g. the identity (the clouds as given)
    from gegs.api import evaluate_registration

    want = evaluate(src, tgt, 0.05, np.eye(4))
    got = evaluate_registration(src, tgt, 0.05, np.eye(4))
    assert got == (pytest.approx(want.fitness, abs=1e-12), pytest.approx(want.inlier_rmse, rel=1e-9))
    assert got[0] < default.fitness
    assert "fitness" in default.to_json() and "inlier_rmse" in default.to_json()


def _good(n: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.hstack([rng.uniform(-1, 1, (n, 3)), rng.uniform(0, 1, (n, 3))])


def _with(a: np.ndarray, row: int, col: int, value: float) -> np.ndarray:
    a = a.copy()
    a[row, col] = value
    return a


def _tensor(a):
    import torch

    return torch.from_numpy(a)


G = _good()
BAD = {  # id: (argument, keywords of gegs.register, how its message starts)
    "columns": ("source", lambda: dict(source=G[:, :4]), "source: wrong array shape"),
    "1-d": ("source", lambda: dict(source=G[:, 0]), "source: wrong array shape"),
    "tensor-columns": ("target", lambda: dict(target=_tensor(G[:, :5])), "target: wrong array shape"),
    "nan-xyz": ("target", lambda: dict(target=_with(G, 3, 1, np.nan)), "target [xyz]: positions contain NaN/Inf"),
    "inf-open3d": ("source", lambda: dict(source=o3d_cloud(_with(G, 0, 0, np.inf)[:, :3])),
                   "source [xyz]: positions contain NaN/Inf"),
    "nan-rgb": ("source", lambda: dict(source=_with(G, 5, 4, np.nan)), "source [rgb]: colors contain NaN/Inf"),
    "negative-rgb": ("source", lambda: dict(source=_with(G, 5, 4, -0.2)), "source [rgb]: colors out of range"),
    "rgb-over-255": ("target", lambda: dict(target=_with(G, 5, 4, 300.0)), "target [rgb]: colors out of range"),
    "open3d-rgb-out-of-range": ("target", lambda: dict(target=o3d_cloud(G[:, :3], G[:, 3:] - 0.5)),
                                "target [rgb]: colors out of range"),
    "empty-pointcloud": ("source", lambda: dict(source=PointCloud(np.zeros((0, 3)))), "source [xyz]: too few points"),
    "empty-open3d": ("target", lambda: dict(target=o3d_cloud(np.zeros((0, 3)))), "target [xyz]: too few points"),
    "5-points": ("source", lambda: dict(source=G[:5]), "source [xyz]: too few points"),
    "rgb-length": ("source", lambda: dict(source=PointCloud(G[:, :3], G[:10, 3:])),
                   "source [rgb]: colors do not match the positions"),
    "strings": ("source", lambda: dict(source=G[:, :3].astype(str)), "source [xyz]: positions are not numbers"),
    "kilometres": ("source", lambda: dict(source=_with(G, 0, 0, 1e6)), "source [xyz]: coordinates out of range"),
    "list": ("source", lambda: dict(source=G.tolist()), "source: unsupported type"),
    "pair": ("target", lambda: dict(target=Pair(PointCloud(G[:, :3]), PointCloud(G[:, :3]))),
             "target: a gegs.Pair is two clouds"),
    "missing-file": ("target", lambda: dict(target="no/such/cloud.ply"), "target 'no/such/cloud.ply': file not found"),
    "init-3x3": ("init", lambda: dict(init=np.eye(3)), "init: transform has the wrong shape"),
    "init-scaled": ("init", lambda: dict(init=np.diag([2.0, 2.0, 2.0, 1.0])), "init: transform is not rigid"),
    "distance": ("max_correspondence_distance", lambda: dict(max_correspondence_distance=0.0),
                 "max_correspondence_distance: not a positive distance"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_inputs_raise_input_error_naming_the_argument_before_any_work(case):
    argument, make, message = BAD[case]
    events = []
    args = {"source": _good(seed=1), "target": _good(seed=2)} | make()
    source, target = args.pop("source"), args.pop("target")
    with pytest.raises(InputError) as err:
        gegs.register(source, target, observers=[events.append], **args)
    text = str(err.value)
    assert text.startswith(message) and text.startswith(argument) and "\n" not in text, text
    assert events == []  # refused before the pipeline started


def test_color_scale_rule():
    import torch

    from gegs.api import as_cloud

    xyz, rgb = G[:, :3], np.round(G[:, 3:] * 255)
    unit = as_cloud(np.hstack([xyz, rgb / 255]), "source")
    assert unit.warnings == []
    np.testing.assert_allclose(unit.rgb, rgb / 255, atol=1e-7)
    for a in (np.hstack([xyz, rgb]), PointCloud(xyz, rgb)):  # floats above 1: the whole array is 0-255
        c = as_cloud(a, "source")
        np.testing.assert_allclose(c.rgb, rgb / 255, atol=1e-7)
        assert "0-255" in c.warnings[-1]
    ints = as_cloud(np.hstack([np.round(xyz * 100), rgb]).astype(np.int64), "source")  # integers: 0-255
    np.testing.assert_allclose(ints.rgb, rgb / 255, atol=1e-7)
    overshoot = as_cloud(_with(np.hstack([xyz, rgb / 255]), 0, 3, 1 + 1e-7), "source")  # float noise: [0, 1]
    assert overshoot.rgb.max() == 1.0 and overshoot.warnings == []
    assert len(as_cloud(_tensor(G).to(dtype=torch.bfloat16), "source")) == len(G)  # numpy has no bfloat16
    with pytest.raises(InputError, match=r"^source \[rgb\]: colors out of range \(expected 0..255"):
        as_cloud(_with(np.hstack([xyz, rgb]), 0, 3, 256).astype(np.int64), "source")


def test_config_matcher_device_and_init_keywords(small, coarse_only):
    before = coarse_only.to_dict()
    src, tgt = small.src, small.tgt
    with pytest.raises(ConfigError, match="matcher"):
        gegs.register(src, tgt, config=coarse_only, matcher="no-such-matcher")
    with pytest.raises(ConfigError, match="device"):
        gegs.register(src, tgt, config=coarse_only, device="no-such-device")
    with pytest.raises(ConfigError, match="config"):
        gegs.register(src, tgt, config=["fine"])
    with pytest.raises(ConfigError, match="unknown key"):
        gegs.register(src, tgt, config={"no_such_block": {}})
    # init: the coarse stage is skipped and the fine stage (off here) starts from it
    res = gegs.register(src, tgt, config={"fine": {"enabled": False}}, init=small.T_gt,
                        matcher=coarse_only.matcher, device="cpu")
    assert res.method == "init"
    np.testing.assert_array_equal(res.transform, small.T_gt)
    assert coarse_only.to_dict() == before  # the caller's config is never changed
    with pytest.raises(ConfigError, match="init"):
        gegs.Pipeline(coarse_only).register(src, tgt, init=small.T_gt)


def test_register_pair_on_a_pair_and_a_path(small, coarse_only, reference, tmp_path):
    from gegs.data.pairs import save_pair

    path = save_pair(tmp_path / "p.npz", small)
    for pair in (small, path, str(path)):
        res = gegs.register_pair(pair, config=coarse_only)
        np.testing.assert_allclose(res.transform, reference.transform, atol=1e-6)
        assert res.metrics["rre_deg"] < 15 and res.fitness == pytest.approx(reference.fitness, abs=1e-6)
    with pytest.raises(InputError, match="^pair: not a gegs.Pair"):
        gegs.register_pair(np.zeros((4, 3)))


def test_point_cloud_from_and_to_open3d():
    import open3d as o3d

    g = _good()
    pc = PointCloud.from_open3d(o3d_cloud(g[:, :3], g[:, 3:]), name="a")
    assert pc.name == "a" and pc.xyz.dtype == np.float32 and pc.rgb.dtype == np.float32
    np.testing.assert_allclose(pc.rgb, g[:, 3:], atol=1e-7)
    back = pc.to_open3d()
    assert isinstance(back, o3d.geometry.PointCloud) and back.has_colors()
    np.testing.assert_array_equal(np.asarray(back.points), pc.xyz.astype(np.float64))
    assert PointCloud.from_open3d(o3d_cloud(g[:, :3])).rgb is None
    assert not PointCloud(g[:, :3].astype(np.float32)).to_open3d().has_colors()
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(g[:, :3].astype(np.float32)))
    t.point.colors = o3d.core.Tensor(np.full((len(g), 3), 255, np.uint8))
    assert np.all(PointCloud.from_open3d(t).rgb == 1.0)
    with pytest.raises(InputError, match=r"^pc: not an Open3D point cloud"):
        PointCloud.from_open3d(g)
    with pytest.raises(InputError, match=r"^pc \[xyz\]: positions contain NaN"):
        PointCloud.from_open3d(o3d_cloud(_with(g, 0, 0, np.nan)[:, :3]))


def _python_api_blocks() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text[text.index("\n## Python API\n"):]
    section = section[: section.index("\n## ", 5)]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) >= 3
    return blocks


@pytest.mark.slow  # > 30 s: make test-slow (CI runs it)
def test_readme_python_api_examples_run_as_printed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # they write target.ply and pair.npz
    ns: dict = {"__name__": "readme"}
    for k, block in enumerate(_python_api_blocks()):
        exec(compile(block, f"README.md (Python API block {k + 1})", "exec"), ns)
    assert ns["result"].metrics["rre_deg"] < 15 and ns["pose"].method == "init"
    assert (tmp_path / "pair.npz").is_file()


def test_example_script_registers_two_open3d_clouds_and_draws_them(shared_data, tmp_path):
    import open3d as o3d
    from PIL import Image

    feature = shared_data / "open3d_testdata" / "Feature"  # Open3D's tutorial pair, already aligned
    src = o3d.io.read_point_cloud(str(feature / "cloud_bin_0.pcd"))
    a = np.deg2rad(25.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [0.3, -0.2, 0.1]
    src.transform(T)
    o3d.io.write_point_cloud(str(tmp_path / "moved.ply"), src)
    png = tmp_path / "aligned.png"
    out = subprocess.run([sys.executable, str(REPO / "examples" / "register_open3d.py"), str(tmp_path / "moved.ply"),
                          str(feature / "cloud_bin_1.pcd"), "--out", str(png), "--no-fine"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    rows = [[float(v) for v in re.sub(r"[\[\]]", " ", ln).split()] for ln in out.stdout.splitlines()[:4]]
    est = np.array(rows)
    err = est @ T  # ~ identity: the estimate undoes the move
    angle = np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 5 and np.linalg.norm(err[:3, 3]) < 0.1, (angle, err)
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    right = img[:, img.shape[1] // 2:]
    orange = (right[..., 0] > 150) & (right[..., 1] > 70) & (right[..., 2] < 60)
    blue = (right[..., 0] < 60) & (right[..., 2] > 120)
    assert orange.sum() > 500 and blue.sum() > 500
