"""Event JSON: packed arrays, and rebuilding events from their JSON (the app replays stored runs)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gegs.events import (
    Attention,
    CoarsePose,
    Correspondences,
    Failed,
    PairLoaded,
    RefineStep,
    RenderViews,
    SuperpointGaussians,
    event_from_json,
    pack_array,
    unpack_array,
)


def test_pack_roundtrip():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 3))
    a[3, 1] = np.nan
    a[4, 2] = np.inf
    b = unpack_array(json.loads(json.dumps(pack_array(a))))
    assert b.dtype == np.float32 and b.shape == a.shape
    assert np.isnan(b[3, 1]) and np.isinf(b[4, 2])
    assert np.allclose(b[np.isfinite(a)], a[np.isfinite(a)], atol=1e-6)
    i = np.array([0, 5, 2**31 + 7])
    assert unpack_array(pack_array(i)).tolist() == i.tolist()
    assert unpack_array(pack_array(np.array([True, False]))).tolist() == [1, 0]


def _events():
    rng = np.random.default_rng(1)
    n = 5000
    return [
        PairLoaded(run_id="r", name="p", src_xyz=rng.random((n, 3)), src_rgb=rng.random((n, 3)),
                   tgt_xyz=rng.random((n, 3)), tgt_rgb=rng.random((n, 3)), T_gt=np.eye(4)),
        SuperpointGaussians(side="src", means=rng.random((7, 3)), covariances=np.tile(np.eye(3), (7, 1, 1)),
                            rgb=rng.random((7, 3)), opacity=rng.random(7)),
        Correspondences(kind="point", src_idx=np.arange(4), tgt_idx=np.arange(4)[::-1], scores=rng.random(4),
                        src_xyz=rng.random((4, 3)), tgt_xyz=rng.random((4, 3)),
                        inlier_mask=np.array([True, False, True, True])),
        Attention(layer=0, kind="descriptor", side="src", query_idx=np.arange(3), key_idx=np.zeros((3, 2), int),
                  weights=rng.random((3, 2))),
        CoarsePose(T=np.eye(4), method="lgr", n_inliers=9, inlier_ratio=0.5),
        RenderViews(names=("view0",), viewmats=np.eye(4)[None], Ks=np.eye(3)[None], width=8, height=6),
        RefineStep(iteration=1, T=np.eye(4), loss_photo=float("nan"), loss_geo=0.5, loss_total=0.5),
        Failed(error="boom", kind="internal"),
    ]


@pytest.mark.parametrize("pack_min", [None, 16])
def test_event_from_json_roundtrip(pack_min):
    for ev in _events():
        d = json.loads(json.dumps(ev.to_json(pack_min=pack_min), allow_nan=False))
        back = event_from_json(d)
        assert type(back) is type(ev)
        for name in ("src_xyz", "means", "covariances", "src_idx", "key_idx", "T", "viewmats", "weights"):
            if hasattr(ev, name):
                a, b = np.asarray(getattr(ev, name)), np.asarray(getattr(back, name))
                assert a.shape == b.shape and np.allclose(a, b, atol=1e-6), (ev.type, name)
        if isinstance(ev, Correspondences):
            assert back.inlier_mask.dtype == bool and back.inlier_mask.tolist() == ev.inlier_mask.tolist()
            assert back.src_idx.dtype.kind == "i"
        if isinstance(ev, RefineStep):
            assert np.isnan(back.loss_photo) and back.loss_geo == 0.5
        if isinstance(ev, RenderViews):
            assert back.names == ("view0",) and back.width == 8


def test_packed_cloud_is_small():
    ev = _events()[0]
    plain, packed = json.dumps(ev.to_json()), json.dumps(ev.to_json(pack_min=4096))
    assert len(packed) * 3 < len(plain)  # ~4x for these random doubles


def test_unknown_event_type():
    with pytest.raises(ValueError, match="unknown event type 'Nope'"):
        event_from_json({"type": "Nope"})
