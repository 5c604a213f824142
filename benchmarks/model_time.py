"""Model time and peak memory of the learned matcher on a 2.5 cm-voxel 7-Scenes pair (issue #9).

Times, warm (5 runs, median), the three parts of ``LearnedMatcher``: the network's inputs (point level +
FPFH, per cloud), the network (backbone, 3DGS encoder and embeddings, attention) and the matching
(superpoints + Sinkhorn point matching); next to it the training-free matcher on the same superpoints.
Peak memory: this process's maximum RSS after the runs.

    python benchmarks/model_time.py [PAIR.npz] [--threads 2]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time

import torch

from gegs.config import RegistrationConfig
from gegs.data import shared_data_dir
from gegs.data.pairs import load_pair
from gegs.model.inputs import prepare_side
from gegs.registration.learned import LearnedMatcher
from gegs.registration.matching import FPFHMatcher
from gegs.registration.superpoints import build_superpoints


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("pair", nargs="?", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--weights", default="")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    path = args.pair or str(shared_data_dir() / "pairs" / "7scenes_redkitchen_f0008_f0057.npz")
    pair = load_pair(path)
    cfg = RegistrationConfig()
    cfg.model.weights = args.weights
    src, tgt = (build_superpoints(c, cfg.preprocess, cfg.superpoints) for c in (pair.src, pair.tgt))
    lm = LearnedMatcher(cfg.model, cfg.superpoints.voxel)
    fm = FPFHMatcher(cfg.fpfh)
    parts: dict[str, list[float]] = {"inputs": [], "network": [], "matching": [], "learned total": [], "fpfh total": []}
    for _ in range(6):
        t0 = time.perf_counter()
        (_, s), (_, t) = prepare_side(src, lm.mcfg, cfg.superpoints.voxel), prepare_side(tgt, lm.mcfg, cfg.superpoints.voxel)
        t1 = time.perf_counter()
        with torch.inference_mode():
            out = lm.net(s, t, record_top_k=lm.mcfg.attention_top_k)
            t2 = time.perf_counter()
            lm.net.match(out, s, t, top_k=lm.mcfg.superpoint_top_k, max_matches=lm.mcfg.max_superpoint_matches,
                         threshold=lm.mcfg.point_threshold)
        t3 = time.perf_counter()
        lm(src, tgt)
        t4 = time.perf_counter()
        fm(src, tgt)
        t5 = time.perf_counter()
        for k, v in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            parts[k].append(v)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"pair {pair.name}: dense points {len(src.xyz)} / {len(tgt.xyz)}, superpoints {len(src.superpoints)} / "
          f"{len(tgt.superpoints)}, torch threads {torch.get_num_threads()}")
    for k, v in parts.items():
        print(f"  {k:14s} {statistics.median(v[1:]):.3f} s (median of {len(v) - 1} warm runs)")
    print(f"  peak RSS       {rss:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
