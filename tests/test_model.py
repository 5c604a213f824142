"""The learned GeGS-PCR network: shapes, SE(3) invariance, LoRA, ablation switches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gegs.config import ModelConfig, RegistrationConfig
from gegs.geometry.se3 import make_T, random_rotation
from gegs.model.gegs_pcr import build_model
from gegs.model.inputs import prepare_side
from gegs.model.lora import LoRALinear, enable_lora, merge_lora
from gegs.model.losses import circle_loss, patch_overlaps, point_labels, point_loss
from gegs.registration.superpoints import build_superpoints

SMALL = dict(dim=32, point_dim=16, color_dim=8, embed_dim=8, heads=2, blocks=("self", "cross"))


@pytest.fixture(scope="module")
def sides():
    """A small real-looking pair: the synthetic demo room, cropped, preprocessed as inference does."""
    from gegs.data.synthetic import make_pair

    p = make_pair(overlap=0.5, seed=3, width=96, height=72, voxel=0.04)
    reg = RegistrationConfig()
    scs = [build_superpoints(c, reg.preprocess, reg.superpoints) for c in (p.src, p.tgt)]
    mc = ModelConfig(**SMALL)
    (fs, s), (ft, t) = (prepare_side(sc, mc, reg.superpoints.voxel) for sc in scs)
    return p, scs, s, t


def _net(**kw):
    torch.manual_seed(0)
    return build_model(ModelConfig(**{**SMALL, **kw})).eval()


def test_output_shapes(sides):
    _, _, s, t = sides
    net = _net()
    out = net(s, t, record_top_k=4)
    Ks, Kt = len(s.sp_xyz), len(t.sp_xyz)
    sp_dim = 32 + 51  # the learned head, then the patch-mean descriptor prior (descriptor_prior)
    assert out.sp_src.shape == (Ks, sp_dim) and out.sp_tgt.shape == (Kt, sp_dim)
    assert out.pt_src.shape == (len(s.points), 16) and out.pt_tgt.shape == (len(t.points), 16)
    assert torch.allclose(out.sp_src.norm(dim=1), torch.ones(Ks), atol=1e-5)
    # one map per layer and query side, top-4 keys each
    assert [(a.layer, a.kind, a.side) for a in out.attention] == [(0, "self", "src"), (0, "self", "tgt"),
                                                                   (1, "cross", "src"), (1, "cross", "tgt")]
    assert out.attention[0].key_idx.shape == (Ks, 4) and out.attention[3].key_idx.shape == (Kt, 4)
    assert (out.attention[2].key_idx < Kt).all()  # cross: src queries look at tgt keys
    mo = net.match(out, s, t, top_k=2, max_matches=50, threshold=0.0)
    assert 0 < len(mo.sp_src) <= 50 and mo.score_matrix.shape == (Ks, Kt)
    assert len(mo.src_idx) == len(mo.tgt_idx) == len(mo.scores) == len(mo.group)
    assert (mo.src_idx < len(s.points)).all() and (mo.tgt_idx < len(t.points)).all()


def test_rigid_motion_leaves_matches_unchanged(sides):
    _, _, s, t = sides
    net = _net()
    rng = np.random.default_rng(1)
    A = make_T(random_rotation(rng, 2.0), rng.normal(size=3))
    B = make_T(random_rotation(rng, 1.0), rng.normal(size=3))
    with torch.no_grad():
        o1 = net(s, t)
        o2 = net(s.transformed(A), t.transformed(B))
        m1 = net.match(o1, s, t, threshold=0.0)
        m2 = net.match(o2, s.transformed(A), t.transformed(B), threshold=0.0)
    assert torch.allclose(o1.sp_src, o2.sp_src, atol=1e-3)
    assert torch.allclose(o1.pt_tgt, o2.pt_tgt, atol=1e-3)
    agree = np.mean(m1.sp_src.numpy() == m2.sp_src.numpy()) if len(m1.sp_src) == len(m2.sp_src) else 0
    assert agree > 0.95
    pairs1 = set(zip(m1.src_idx.tolist(), m1.tgt_idx.tolist()))
    pairs2 = set(zip(m2.src_idx.tolist(), m2.tgt_idx.tolist()))
    assert len(pairs1 & pairs2) >= 0.95 * max(len(pairs1), 1)
    # and the test can fail: a non-rigid change of the source (a squash) does change the features
    S = np.diag([1.0, 1.0, 0.5, 1.0])
    with torch.no_grad():
        o3 = net(s.transformed(S), t)
    assert not torch.allclose(o1.sp_src, o3.sp_src, atol=1e-3)


def test_lora_adds_exactly_the_expected_parameters_and_trains_only_them(sides):
    _, _, s, t = sides
    net = _net()
    layers = [m for m in net.modules() if isinstance(m, LoRALinear)]
    assert layers, "the embedding and attention projections are LoRA layers"
    before = {k: v.clone() for k, v in net.state_dict().items()}
    n_base = sum(p.numel() for p in net.parameters())
    r = 4
    n = enable_lora(net, r)
    assert n == sum(r * (m.in_features + m.out_features) for m in layers)
    assert sum(p.numel() for p in net.parameters()) == n_base + n
    trainable = [name for name, p in net.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in name for name in trainable)
    assert sum(p.numel() for p in net.parameters() if p.requires_grad) == n
    # B = 0 at start: the adapted network computes exactly what the base did
    with torch.no_grad():
        base_out = build_model(ModelConfig(**SMALL)).eval()
        base_out.load_state_dict(before)
        assert torch.allclose(net(s, t).sp_src, base_out(s, t).sp_src, atol=1e-6)
    net.train()
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-2)
    out = net(s, t)
    (out.sp_src.sum() + out.pt_tgt.pow(2).sum()).backward()
    opt.step()
    after = net.state_dict()
    for k, v in before.items():
        assert torch.equal(v, after[k]), f"base weight {k} changed under LoRA"
    assert any(not torch.equal(layer.lora_B, torch.zeros_like(layer.lora_B)) for layer in layers)
    # merging folds the adapters in: same outputs, no adapter parameters left
    net.eval()
    with torch.no_grad():
        y = net(s, t).sp_src
        merge_lora(net)
        assert torch.allclose(net(s, t).sp_src, y, atol=1e-5)
    assert not any("lora_" in k for k in net.state_dict())


@pytest.mark.parametrize("switch", [{}, {"use_color": False}, {"use_color_encoder": False}, {"use_3dgs": False},
                                    {"use_geo_3dgs": False}, {"lora_rank": 2}, {"geo_bias": "linear"},
                                    {"gs_embedding": "sum"}, {"gs_encoder": "raw"}, {"last_color": "encoded"},
                                    {"color_space": "lab"}])
def test_every_ablation_switch_runs_and_trains(sides, switch):
    p, scs, _, _ = sides
    reg = RegistrationConfig()
    mc = ModelConfig(**{**SMALL, **switch})
    s = prepare_side(scs[0], mc, reg.superpoints.voxel)[1]
    t = prepare_side(scs[1], mc, reg.superpoints.voxel)[1]
    torch.manual_seed(0)
    net = build_model(mc).train()
    out = net(s, t)
    ov = torch.from_numpy(patch_overlaps(scs[0].xyz, scs[0].partition.assign, len(scs[0].superpoints), scs[1].xyz,
                                         scs[1].partition.assign, len(scs[1].superpoints), p.T_gt, 0.0375))
    assert (ov > 0.1).any()
    loss = circle_loss(out.sp_src, out.sp_tgt, ov)
    idx = (ov > 0.1).nonzero()[:16]
    la = net.match_patches(out, s.patches[idx[:, 0]], t.patches[idx[:, 1]])
    lab = point_labels(s.points, t.points, s.patches[idx[:, 0]], t.patches[idx[:, 1]],
                       torch.as_tensor(p.T_gt, dtype=torch.float32), 0.06)
    loss = loss + point_loss(la, lab)
    assert torch.isfinite(loss)
    loss.backward()
    grads = [q.grad for q in net.parameters() if q.requires_grad]
    assert sum(g is not None and bool(g.abs().sum() > 0) for g in grads) >= 0.8 * len(grads)
    if not mc.use_color:  # w/o color: the colors cannot matter
        with torch.no_grad():
            t2 = dataclasses.replace(t, color=torch.rand_like(t.color), sp_color=torch.rand_like(t.sp_color),
                                     sp_hue=torch.rand_like(t.sp_hue))
            assert torch.allclose(net(s, t).sp_tgt, net(s, t2).sp_tgt, atol=1e-6)


def test_sinkhorn_rows_and_columns_are_normalized():
    from gegs.model.matching import log_sinkhorn

    g = torch.Generator().manual_seed(0)
    scores = torch.randn(3, 5, 4, generator=g)
    ms = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], dtype=torch.bool)
    mt = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 0]], dtype=torch.bool)
    P = log_sinkhorn(scores, ms, mt, torch.tensor(0.5), 200).exp()
    for b in range(3):
        m, n = int(ms[b].sum()), int(mt[b].sum())
        real = P[b, :5][ms[b]][:, torch.cat([mt[b], torch.tensor([True])])]
        # every real point's row (with the dustbin) sums to 1 after the (m+n) normalization is undone
        assert torch.allclose(real.sum(1), torch.ones(m), atol=1e-3)
        assert P[b, :5][~ms[b]].sum() < 1e-3  # padded rows carry no mass
        cols = P[b, :, :4][:, mt[b]]
        cols = torch.cat([cols[:5][ms[b]], cols[5:]], 0)
        assert torch.allclose(cols.sum(0), torch.ones(n), atol=1e-3)


def test_sinkhorn_without_gradients_equals_the_log_domain_iterations():
    """Inference's matrix-scaling Sinkhorn is the training's log-domain one, to 1e-5 in probability."""
    from gegs.model.matching import log_sinkhorn

    g = torch.Generator().manual_seed(1)
    scores = torch.randn(16, 12, 9, generator=g) * 4  # scores of a trained matcher span ~+-15
    ms = torch.rand(16, 12, generator=g) > 0.3
    mt = torch.rand(16, 9, generator=g) > 0.3
    ms[3] = False  # an empty patch too
    with torch.enable_grad():
        ref = log_sinkhorn(scores, ms, mt, torch.tensor(1.0), 20)
    with torch.no_grad():
        fast = log_sinkhorn(scores, ms, mt, torch.tensor(1.0), 20)
    assert (ref.exp() - fast.exp()).abs().max() < 1e-5
    keep = ref > -30
    assert (ref - fast)[keep].abs().max() < 1e-3 and keep.sum() > 100


def test_patch_overlaps_hand_case():
    # two patches per side; under T the source patch 0 lands exactly on target patch 1, patch 1 nowhere
    src = np.array([[0, 0, 0], [0.01, 0, 0], [5, 5, 5]], np.float64)
    tgt = np.array([[1, 0, 0], [1.01, 0, 0], [9, 9, 9], [1.005, 0, 0]], np.float64)
    T = make_T(np.eye(3), np.array([1.0, 0, 0]))
    o = patch_overlaps(src, np.array([0, 0, 1]), 2, tgt, np.array([1, 1, 0, 1]), 2, T, 0.004)
    # src patch 0: both points match in tgt patch 1 (1.0); tgt patch 1: 2 of its 3 points match in src 0
    assert o[0, 1] == pytest.approx((1.0 + 2 / 3) / 2)
    assert o[0, 0] == 0 and o[1, 0] == 0 and o[1, 1] == 0


def test_descriptor_point_matching_is_mutual_nearest_neighbours_inside_each_patch_pair():
    """ModelConfig.point_matching='descriptor' (the default at inference): inside each matched patch pair,
    points pair up as mutual nearest neighbours of the training-free descriptor; padding never matches."""
    import torch

    from gegs.model.matching import descriptor_point_matches

    g = torch.Generator().manual_seed(0)
    ds = torch.nn.functional.normalize(torch.rand(12, 8, generator=g), dim=1)
    perm = torch.tensor([3, 0, 2, 1, 5, 4, 7, 6, 9, 8, 11, 10])
    dt = ds[perm] + 1e-3 * torch.randn(12, 8, generator=g)  # target point j is source point perm[j]
    dt = torch.nn.functional.normalize(dt, dim=1)
    inv = torch.argsort(perm)  # source i <-> target inv[i]
    ps = torch.tensor([[0, 1, 2, 3, -1], [4, 5, 6, 7, 8]])
    pt = torch.tensor([[int(inv[0]), int(inv[1]), int(inv[2]), int(inv[3]), -1],
                       [int(inv[4]), int(inv[5]), int(inv[6]), -1, -1]])  # points 7, 8 lack a counterpart
    grp, a, b, sim = descriptor_point_matches(ds, dt, ps, pt)
    pairs = set(zip(a.tolist(), b.tolist()))
    assert {(i, int(inv[i])) for i in range(7)} <= pairs  # every point with its counterpart in the patch
    assert all(int(inv[i]) == j for i, j in pairs)  # and nothing else (point 7, 8 have none: no match)
    assert (sim > 0.99).all() and set(grp.tolist()) == {0, 1}


def test_the_inference_embedding_sums_in_place_to_the_training_path_s_values():
    """Issue #22: at inference the tabulated embeddings are accumulated in place (no K x K x e
    temporaries); the values are the training path's (interpolate PE, then project)."""
    from gegs.model.embedding import GSEmbedding

    torch.manual_seed(0)
    emb = GSEmbedding(16, table=1024)
    mu = torch.rand(60, 3) * 2
    cov = torch.eye(3).expand(60, 3, 3) * 0.01 + torch.rand(60, 1, 1) * 1e-3
    hue = torch.rand(60)
    with torch.no_grad():
        fast = emb(mu, cov, hue, 0.1)
    slow = emb(mu, cov, hue, 0.1)
    assert slow.requires_grad and not fast.requires_grad
    assert torch.allclose(fast, slow.detach(), atol=1e-5), (fast - slow).abs().max()


def test_both_point_matchings_give_the_union_of_the_two_sets_once(sides):
    """``model.point_matching='both'``: every match of the Sinkhorn and of the descriptor set, each once."""
    _, _, s, t = sides
    net = _net()
    out = net(s, t)
    sets = {m: net.match(out, s, t, top_k=2, max_matches=50, threshold=0.0, points=m)
            for m in ("sinkhorn", "descriptor", "both")}

    def keys(mo):
        return [(int(g), int(a), int(b)) for g, a, b in zip(mo.group, mo.src_idx, mo.tgt_idx)]

    both = keys(sets["both"])
    assert len(both) == len(set(both))
    assert set(both) == set(keys(sets["sinkhorn"])) | set(keys(sets["descriptor"]))
    assert len(set(keys(sets["sinkhorn"])) & set(keys(sets["descriptor"]))) < len(both)
