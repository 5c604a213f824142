"""gegs train: exact resume, the 3DMatch-layout reader, and the shipped checkpoint."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from gegs.config import TrainConfig


def _cfg(tmp_path, shared_data, out: str, **kw) -> TrainConfig:
    d = {"out": str(tmp_path / out), "cache": str(tmp_path / "cache"),
         "seven_scenes": str(shared_data / "7scenes_redkitchen" / "seq_0_499"),
         "train_first": 0, "train_last": 6, "val_first": 400, "val_last": 410, "val_stride": 10, "val_pairs": 1,
         "synthetic_pairs": 0, "val_synthetic": 0, "real_variants": 1, "threads": 1, "val_minutes": 1000, "checkpoint_minutes": 1000, "min_overlap": 0.1,
         "max_overlap": 1.0,
         "model": {"dim": 32, "point_dim": 16, "color_dim": 8, "embed_dim": 8, "heads": 2, "blocks": ["self", "cross"]},
         **kw}
    return TrainConfig.from_dict(d)


def _losses(path) -> list[float]:
    with open(path / "metrics.csv") as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


@pytest.mark.shared_data
def test_resume_gives_the_same_next_loss(tmp_path, shared_data):
    from gegs.train.loop import train

    a = train(_cfg(tmp_path, shared_data, "straight", iterations=4), progress=False, log=lambda m: None)
    assert a["iteration"] == 4
    train(_cfg(tmp_path, shared_data, "split", iterations=2), progress=False, log=lambda m: None)
    b = train(_cfg(tmp_path, shared_data, "split", iterations=2), resume=True, progress=False, log=lambda m: None,
              resume_overrides={"iterations": 4})
    assert b["iteration"] == 4
    la, lb = _losses(tmp_path / "straight"), _losses(tmp_path / "split")
    assert len(la) == len(lb) == 4
    assert np.allclose(la, lb, rtol=1e-5, atol=1e-6), (la, lb)
    assert len(set(np.round(la, 6))) > 1  # the losses move: the comparison can fail
    # the best checkpoint carries its model config and validation figures
    from gegs.model.checkpoint import load

    ck = load(tmp_path / "straight" / "best.pt")
    assert ck["model_config"]["dim"] == 32 and "rr" in ck["meta"]["val"]


@pytest.mark.shared_data
def test_train_reads_the_3dmatch_layout(tmp_path, shared_data):
    """A Color3DMatch-style folder (cloud_bin_k.npy, N x 6, + gt.log) is a training source as is."""
    from gegs.data.pairs import load_pair
    from gegs.data.threedmatch import LogEntry, write_gt_log
    from gegs.geometry.se3 import invert
    from gegs.train import sources

    p = load_pair(shared_data / "pairs" / "7scenes_redkitchen_f0008_f0057.npz")
    scene = tmp_path / "c3dm" / "kitchen"
    scene.mkdir(parents=True)
    for k, c in enumerate((p.tgt, p.src)):
        np.save(scene / f"cloud_bin_{k}.npy", np.concatenate([c.xyz, c.rgb], 1).astype(np.float32))
    # gt.log "i j n": the matrix maps cloud_bin_j into cloud_bin_i's frame
    write_gt_log(scene / "gt.log", [LogEntry(0, 1, 2, p.T_gt)])
    from gegs.config import RegistrationConfig

    ss = sources.threedmatch(tmp_path / "c3dm", RegistrationConfig(), cache=str(tmp_path / "cache"), workers=1)
    assert len(ss.scans) == 2 and ss.pairs.tolist() == [[0, 1]]
    assert np.allclose(ss.T[0], p.T_gt, atol=1e-5)
    assert ss.overlap[0] > 0.5  # the pair overlaps ~79% under its ground truth
    assert not np.allclose(ss.T[0], invert(p.T_gt), atol=1e-3)


@pytest.mark.shared_data
def test_shipped_checkpoint_registers_a_shared_pair(shared_data, tmp_path):
    from gegs.config import RegistrationConfig
    from gegs.data.pairs import load_pair
    from gegs.model.checkpoint import SHIPPED, load
    from gegs.pipeline import Pipeline

    assert SHIPPED.is_file() and SHIPPED.stat().st_size < 25e6
    ck = load(SHIPPED)
    assert "val" in ck["meta"] and ck["model_config"]["lora_rank"] == 0
    # a room the network never saw (ICL-NUIM: rendered, another camera), the training-free fallback off:
    # the pose is the learned matcher's own
    cfg = RegistrationConfig.from_dict({"matcher": "learned", "matcher_fallback": False, "fine": {"enabled": False}})
    events = []
    res = Pipeline(cfg, observers=[events.append]).run(load_pair(shared_data / "pairs" / "icl_lr1_f0000_f0060_clean_pseudogt.npz"))
    assert res.details["matcher"] == "learned"
    assert res.success and res.metrics["rre_deg"] < 5 and res.metrics["rte_m"] < 0.1
    att = [e for e in events if type(e).__name__ == "Attention"]
    assert {(a.kind, a.side) for a in att} >= {("self", "src"), ("self", "tgt"), ("cross", "src"), ("cross", "tgt")}
    # the debugger's attention dropdown lists every layer of both sides, plus the match scores
    from app.viser_scene import JobScene

    sc = JobScene("learned")
    try:
        for e in events:
            sc(e)
        opts = list(sc.att_sel.options)
        assert len(opts) == len(att) and "superpoint match scores" in opts[0]
        assert any(o.startswith("cross attention, layer 1") for o in opts)
    finally:
        sc.close()
    # the CLI takes it too, on a fresh process
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "gegs.cli", "register",
                        str(shared_data / "pairs" / "icl_lr1_f0000_f0004_clean.npz"), "--matcher", "learned",
                        "--no-fine", "--json", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["metrics"]["rre_deg"] < 5


@pytest.mark.shared_data
@pytest.mark.slow  # > 30 s: make test-slow (CI runs it)
def test_two_process_torchrun_equals_one_process_with_the_same_batch(tmp_path, shared_data):
    """``torchrun --nproc_per_node 2`` (gloo, CPU) with batch_size 2 splits each step's two pairs over the
    processes and sums their gradients: the same losses and the same weights as one process with
    batch_size 2 and the same seed. (batch_size 1 in one process is a different run: the check can fail.)"""
    import torch
    from conftest import free_port

    def cfg_file(name: str, batch: int):
        c = _cfg(tmp_path, shared_data, name, iterations=3, batch_size=batch)
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps(c.to_dict()))
        return f

    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}
    one = subprocess.run([sys.executable, "-m", "gegs.cli", "train", str(cfg_file("one", 2)), "--quiet"],
                         capture_output=True, text=True, timeout=600, env=env)
    assert one.returncode == 0, one.stderr[-3000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                          "--master_port", str(free_port()), "-m", "gegs.cli", "train", str(cfg_file("two", 2)), "--quiet"],
                         capture_output=True, text=True, timeout=600, env=env)
    assert two.returncode == 0, two.stderr[-3000:]
    assert two.stdout.count('"iteration": 3') == 1  # one summary: rank 0's
    single = subprocess.run([sys.executable, "-m", "gegs.cli", "train", str(cfg_file("b1", 1)), "--quiet"],
                            capture_output=True, text=True, timeout=600, env=env)
    assert single.returncode == 0, single.stderr[-3000:]
    la, lb, l1 = _losses(tmp_path / "one"), _losses(tmp_path / "two"), _losses(tmp_path / "b1")
    assert len(la) == len(lb) == 3 and np.allclose(la, lb, rtol=1e-5, atol=1e-6), (la, lb)
    wa = torch.load(tmp_path / "one" / "last.pt", weights_only=False)["model"]
    wb = torch.load(tmp_path / "two" / "last.pt", weights_only=False)["model"]
    w1 = torch.load(tmp_path / "b1" / "last.pt", weights_only=False)["model"]
    assert wa.keys() == wb.keys()
    worst = max(float((wa[k] - wb[k]).abs().max()) for k in wa)
    assert worst < 1e-5, worst
    assert max(float((wa[k] - w1[k]).abs().max()) for k in wa) > 1e-4 or not np.allclose(la, l1)  # batch matters


def test_the_shipped_weights_match_the_same_superpoints_with_the_embedding_table(shared_data):
    """``model.embedding_table`` is an evaluation choice, not part of the weights: the shipped network
    (trained with exact sinusoids) picks the same superpoint pairs from the table (its default now, the
    cheaper path) as from the exact sinusoids, on a kitchen pair and on a room it never saw."""
    from gegs.config import RegistrationConfig
    from gegs.data.pairs import load_pair
    from gegs.registration.learned import LearnedMatcher
    from gegs.registration.superpoints import build_superpoints

    for name in ("7scenes_redkitchen_f0008_f0057.npz", "icl_lr1_f0000_f0030_clean_pseudogt.npz"):
        pair = load_pair(shared_data / "pairs" / name)
        cfg = RegistrationConfig()
        src, tgt = (build_superpoints(c, cfg.preprocess, cfg.superpoints) for c in (pair.src, pair.tgt))
        got = {}
        for n in (0, 8192):
            cfg.model.embedding_table = n
            lm = LearnedMatcher(cfg.model, cfg.superpoints.voxel)
            assert lm.net.embedding.table == n
            m = lm(src, tgt)
            got[n] = set(zip(m.sp_src.tolist(), m.sp_tgt.tolist()))
        assert len(got[0]) > 100 and len(got[0] & got[8192]) >= 0.97 * len(got[0]), (name, len(got[0] & got[8192]))


def test_a_fine_tune_keeps_the_checkpoint_s_architecture_and_takes_the_config_s_embedding_table(tmp_path, shared_data):
    """``gegs train --init CK``: the network is the checkpoint's (its dim, not the config's), the
    embedding's evaluation (a parameter-free choice) is the config's, and the log counts the checkpoint's
    parameters."""
    import torch

    from gegs.train.loop import train

    small = {"dim": 32, "point_dim": 16, "color_dim": 8, "embed_dim": 8, "heads": 2, "blocks": ["self", "cross"]}
    train(_cfg(tmp_path, shared_data, "base", iterations=1, model={**small, "embedding_table": 0}), progress=False,
          log=lambda m: None)
    lines = []
    train(_cfg(tmp_path, shared_data, "ft", iterations=1, init=str(tmp_path / "base" / "last.pt"),
               model={"dim": 64, "embedding_table": 1024}), progress=False, log=lines.append)
    ck = torch.load(tmp_path / "ft" / "last.pt", map_location="cpu", weights_only=True)
    assert ck["model_config"]["dim"] == 32 and ck["model_config"]["embedding_table"] == 1024
    n = sum(v.numel() for v in ck["model"].values())
    assert any(f"{n} trainable parameters" in m for m in lines), lines[:3]
