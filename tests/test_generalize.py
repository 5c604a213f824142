"""Issue #20: what the learned matcher needs to generalize. The color inputs, the rotation-invariant
point geometry, the training data's split and re-captures, and a network that can learn (it overfits
one pair)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gegs.config import ModelConfig, RegistrationConfig
from gegs.geometry.se3 import make_T, random_rotation
from gegs.model.inputs import color_vector, prepare_side

SMALL = dict(dim=32, point_dim=16, color_dim=8, embed_dim=8, heads=2, blocks=("self", "cross"))


@pytest.fixture(scope="module")
def pair_sides():
    from gegs.data.synthetic import make_pair
    from gegs.registration.superpoints import build_superpoints

    p = make_pair(overlap=0.6, seed=5, width=128, height=96, voxel=0.03)
    reg = RegistrationConfig()
    scs = [build_superpoints(c, reg.preprocess, reg.superpoints) for c in (p.src, p.tgt)]
    return p, scs, reg


# ----------------------------------------------------------------------------------------- color
def test_hue_is_an_angle_weighted_by_saturation():
    reds = np.array([[1.0, 0.0, 0.02], [1.0, 0.02, 0.0]], np.float32)  # hue just below 1 and just above 0
    c = color_vector(reds, "hsv")
    assert c.shape == (2, 4)
    assert np.abs(c[0] - c[1]).max() < 0.15  # neighbours on the color wheel stay neighbours
    legacy = color_vector(reds, "hsv", hue_encoding="scalar")
    assert abs(legacy[0, 0] - legacy[1, 0]) > 0.9  # the scalar hue jumps across red
    grey = color_vector(np.array([[0.5, 0.5, 0.5]], np.float32), "hsv")
    assert np.allclose(grey[0, :3], 0.0)  # no saturation, no hue


def test_lab_white_reaches_the_network_at_full_lightness():
    c = color_vector(np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], np.float32), "lab")
    assert c[0, 0] == pytest.approx(1.0, abs=0.01) and c[1, 0] == pytest.approx(0.0, abs=0.01)
    assert np.all((c >= -0.01) & (c <= 1.01))


@pytest.mark.parametrize("space", ["hsv", "lab", "rgb"])
def test_each_color_space_changes_the_network_output(pair_sides, space):
    from gegs.model.gegs_pcr import build_model

    _, scs, reg = pair_sides
    mc = ModelConfig(**SMALL, color_space=space)
    torch.manual_seed(0)
    net = build_model(mc).eval()
    _, s = prepare_side(scs[0], mc, reg.superpoints.voxel)
    _, t = prepare_side(scs[1], mc, reg.superpoints.voxel)
    with torch.no_grad():
        a = net(s, t)
        grey = [prepare_side(sc, mc, reg.superpoints.voxel)[1] for sc in scs]
        for g in grey:  # the same clouds with their colors rotated: other colors, same geometry
            g.color = g.color.roll(1, dims=1)
            g.sp_color = g.sp_color.roll(1, dims=1)
        b = net(*grey)
    assert (a.pt_src - b.pt_src).abs().max() > 1e-3
    assert (a.sp_src - b.sp_src).abs().max() > 1e-4


# ------------------------------------------------------------------------------- point geometry
def test_point_pair_features_do_not_change_under_a_rigid_motion(pair_sides):
    from gegs.model.backbone import LiteBackbone

    _, scs, reg = pair_sides
    mc = ModelConfig(**SMALL)
    _, s = prepare_side(scs[0], mc, reg.superpoints.voxel)
    bb = LiteBackbone(16, 8, 32, color_in=4, point_inputs="fpfh_hist", point_geometry="ppf")
    rng = np.random.default_rng(3)
    A = make_T(random_rotation(rng, 2.5), rng.normal(size=3))
    idx = torch.arange(len(s.points))
    f0 = bb.local_geometry(s, idx, s.assign)
    f1 = bb.local_geometry(s.transformed(A), idx, s.assign)
    assert f0.shape == (len(s.points), 4)
    assert (f0 - f1).abs().max() < 2e-3, (f0 - f1).abs().max()  # float32 eigenvectors
    # flipping every normal's sign changes nothing either (a scan cannot orient them)
    s.normals = -s.normals
    assert torch.allclose(f0, bb.local_geometry(s, idx, s.assign), atol=1e-5)
    # and they can fail: squashing the cloud changes them
    sq = s.transformed(np.eye(4))
    sq.points = sq.points * torch.tensor([1.0, 1.0, 0.3])
    sq.sp_xyz = sq.sp_xyz * torch.tensor([1.0, 1.0, 0.3])
    assert not torch.allclose(f0, bb.local_geometry(sq, idx, s.assign), atol=1e-2)


# ------------------------------------------------------------------------------------- learning
@pytest.mark.slow
def test_the_network_can_fit_one_pair(pair_sides):
    """250 steps on one pair take its point matching from chance to near perfect: the losses
    reach the parameters that decide matching (a broken gradient path would leave it at chance)."""
    from gegs.model.gegs_pcr import build_model
    from gegs.model.inputs import scan_features, side_inputs, side_kwargs
    from gegs.model.losses import circle_loss, patch_overlaps, point_labels, point_loss
    from gegs.train.samples import OVERLAP_RADIUS, crop_pair

    p, scs, reg = pair_sides
    mc = ModelConfig(**SMALL, descriptor_prior=False)  # the network alone, no handcrafted head start
    torch.manual_seed(0)
    net = build_model(mc).train()
    full = [scan_features(sc, point_voxel=mc.point_voxel, patch_size=mc.patch_size) for sc in scs]
    fs, ft = crop_pair(full[0], full[1], p.T_gt, 64, np.random.default_rng(0))  # a small patch of the room
    s, t = (side_inputs(f, sp_voxel=reg.superpoints.voxel, **side_kwargs(mc)) for f in (fs, ft))
    T = torch.as_tensor(p.T_gt, dtype=torch.float32)
    ov = torch.from_numpy(patch_overlaps(fs.dense, fs.dense_assign, len(fs.sp_xyz), ft.dense, ft.dense_assign,
                                         len(ft.sp_xyz), p.T_gt, OVERLAP_RADIUS))
    idx = ((ov > 0.1) & s.mask.any(1)[:, None] & t.mask.any(1)[None, :]).nonzero()
    idx = idx[ov[idx[:, 0], idx[:, 1]].argsort(descending=True)[:32]]
    ps, pt = s.patches[idx[:, 0]], t.patches[idx[:, 1]]
    lab = point_labels(s.points, t.points, ps, pt, T, mc.point_voxel)
    real = lab[:, :-1, :-1].bool()

    def accuracy() -> float:
        with torch.no_grad():
            la = net.match_patches(net(s, t), ps, pt)[:, :-1, :-1]
            best = la.argmax(2)  # each source point's best target
            has = real.any(2)
            return float(real.gather(2, best[..., None])[..., 0][has].float().mean())

    # one thread: the float sums' order (and so the trajectory) is then the same on any machine; with 2
    # threads this pair reached 0.88 at 250 steps and 0.90 at 400, with 1 thread 0.98 at 250
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        before = accuracy()
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        for _ in range(250):
            out = net(s, t)
            loss = circle_loss(out.sp_src, out.sp_tgt, ov) + point_loss(net.match_patches(out, ps, pt), lab)
            opt.zero_grad()
            loss.backward()
            opt.step()
        after = accuracy()
    finally:
        torch.set_num_threads(threads)
    assert before < 0.5 and after > 0.9, (before, after)


# --------------------------------------------------------------------------------- data and split
def test_seed_split_keeps_selection_and_report_seeds_out_of_training(tmp_path):
    from gegs.data.synthetic import seed_split, training_pair
    from gegs.errors import ConfigError
    from gegs.train import sources

    assert [seed_split(s) for s in (0, 4999, 5000, 5999, 6000, 9000, 12345)] == \
        ["train", "train", "select", "select", "unused", "report", "report"]
    reg = RegistrationConfig()
    with pytest.raises(ValueError, match="5000"):
        sources.synthetic(10, reg, seed0=4995, cache=str(tmp_path))
    with pytest.raises(ValueError, match="select"):
        sources.synthetic(1000, reg, seed0=10, cache=str(tmp_path), split="select")
    with pytest.raises(ConfigError, match="evaluation"):
        training_pair(9003, 0.4)
    from gegs.config import TrainConfig

    cfg = TrainConfig()
    assert cfg.train_last < cfg.val_first and cfg.val_last < 450  # 7-Scenes 450-499 choose nothing


def test_training_pairs_vary_the_sensor_and_reject_ambiguous_rooms():
    from gegs.data.synthetic import sensor_config
    from gegs.data.synthetic.training import AMBIGUOUS_BELOW, ambiguity

    cs = [sensor_config(s, 0.5) for s in range(20)]
    assert len({c.width for c in cs}) > 1 and len({round(c.voxel, 4) for c in cs}) > 5
    assert len({round(c.fx_scale, 3) for c in cs}) > 5 and max(c.grazing_dropout for c in cs) > 0
    from gegs.data.synthetic import flat_wall_pair

    wall, _ = flat_wall_pair(n_points=8000)
    assert ambiguity(wall) < AMBIGUOUS_BELOW  # a flat wall leaves a slide free: rejected


def test_sensor_effects_are_off_by_default_and_change_the_scan_when_on():
    from gegs.data.synthetic import make_pair

    kw = dict(overlap=0.5, seed=11, width=64, height=48, voxel=0.005)  # voxels smaller than a pixel's footprint
    a, b = make_pair(**kw), make_pair(**kw)
    assert np.array_equal(a.src.xyz, b.src.xyz)  # deterministic; the new effects default off
    c = make_pair(**kw, grazing_dropout=1.0, dark_dropout=1.0, white_balance=1.0)
    assert len(c.src.xyz) < len(a.src.xyz)  # missing returns (grazing and dark surfaces are a few % of a room)
    assert not np.allclose(c.meta["white_balance_src"], 1.0)
    q = make_pair(**kw, depth_quantization=0.01)
    z = np.sort(np.unique(np.round(q.src.xyz[:, 2], 5)))
    assert len(z) < 0.5 * len(np.unique(np.round(a.src.xyz[:, 2], 5)))  # depth in steps


@pytest.mark.shared_data
def test_recaptured_frames_keep_their_ground_truth(tmp_path, shared_data):
    """Re-captures (fresh noise, random pose and grid offset, features recomputed) differ from the
    frame as captured, and the pair's transform follows each variant's motion."""
    from gegs.geometry.neighbors import overlap_ratio
    from gegs.train import sources

    ss = sources.rgbd_frames(shared_data / "7scenes_redkitchen" / "seq_0_499", 0, 2, RegistrationConfig(),
                             variants=2, cache=str(tmp_path), workers=1)
    assert len(ss.scans) == 6 and ss.variants == 2
    a0, b0, T0, _ = ss.view_pair(0)
    assert not np.allclose(ss.scans[0].fpfh.shape, ss.scans[1].fpfh.shape) or \
        not np.allclose(ss.scans[0].fpfh, ss.scans[1].fpfh)  # features recomputed, not copied
    rng = np.random.default_rng(0)
    for _ in range(4):
        a, b, T, name = ss.view_pair(0, rng)
        assert min(overlap_ratio(a.dense, b.dense, T, voxel=None)) == pytest.approx(ss.overlap[0], abs=0.05), name
