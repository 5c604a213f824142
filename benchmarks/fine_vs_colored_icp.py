"""The fine stage against Open3D colored ICP after a real coarse stage (issue #10's table), one run.

Pairs: the five shared pairs with dataset ground truth (ICL-NUIM 0->4 clean and noisy, 7-Scenes 8->18,
8->57, 150->199) and ten synthetic pairs (seeds 9000-9009, overlaps 0.30-0.60, exact ground truth).

Per pair, RRE (deg) / RTE (cm) of:
- ``coarse``: GeGS's coarse stage (defaults, fine off), the start of every fine variant;
- ``default``: ``gegs register`` with its defaults (what a user gets);
- ``photo off`` / ``photo on``: the fine stage with the photometric term (eq. 10) forced off / on;
- ``cicp``: Open3D FPFH + RANSAC, then Open3D multi-scale colored ICP (the tutorial's pipeline);
- ``cicp@coarse``: colored ICP from GeGS's coarse pose (the same start as the fine variants).
Fine seconds (``timings.fine``) of each variant and colored ICP's seconds from the same start.

    python benchmarks/fine_vs_colored_icp.py [--json out/fine_vs_cicp.json] [--only real|synth]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gegs.baselines import colored_icp, fpfh_ransac
from gegs.config import RegistrationConfig
from gegs.data import shared_data_dir
from gegs.data.pairs import load_pair
from gegs.geometry.neighbors import voxel_downsample
from gegs.metrics import rre, rte
from gegs.pipeline import Pipeline
from gegs.registration.verify import SurfaceResidual

REAL = ["icl_lr1_f0000_f0004_clean", "icl_lr1_f0000_f0004_noisy", "7scenes_redkitchen_f0008_f0018",
        "7scenes_redkitchen_f0008_f0057", "7scenes_redkitchen_f0150_f0199"]


def pairs(root: Path, only: str):
    from gegs.data.synthetic import make_pair

    if only in ("", "real"):
        for name in REAL:
            yield load_pair(root / "pairs" / f"{name}.npz")
    if only in ("", "synth"):
        for k in range(10):
            yield make_pair(overlap=0.3 + 0.3 * k / 9, seed=9000 + k)


def worse_than_coarse(row: dict, variant: str) -> bool:
    return row[variant][0] > row["coarse"][0] or row[variant][1] > row["coarse"][1]


def err(T, T_gt) -> tuple[float, float]:
    return float(rre(T, T_gt)), float(rte(T, T_gt) * 100)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default="out/fine_vs_cicp.json")
    ap.add_argument("--only", default="", choices=["", "real", "synth"])
    ap.add_argument("--variants", default="",
                    help='JSON {"name": {fine overrides}, ...} in place of default / photo off / photo on')
    args = ap.parse_args()
    root = shared_data_dir()
    if root is None:
        print("the shared data folder was not found (GEGS_SHARED_DATA)", file=sys.stderr)
        return 2
    variants = (json.loads(args.variants) if args.variants else
                {"default": {}, "photo off": {"photometric": "off"}, "photo on": {"photometric": "on"}})
    pipes = {name: Pipeline(RegistrationConfig.from_dict({"fine": over})) for name, over in variants.items()}
    coarse_cfg = RegistrationConfig()
    coarse_cfg.fine.enabled = False
    coarse_pipe = Pipeline(coarse_cfg)
    rows = []
    by_name = {}  # the pairs, for the ground-truth check at the end (a synthetic one takes seconds to make)
    for pair in pairs(root, args.only):
        by_name[pair.name] = pair
        row: dict = {"pair": pair.name}
        c = coarse_pipe.run(pair)
        row["coarse"] = err(c.transform, pair.T_gt)
        row["coarse_success"] = bool(c.success)
        for name, pipe in pipes.items():
            r = pipe.run(pair)
            assert np.allclose(r.coarse_transform, c.transform), "the fine variants must start from the same pose"
            row[name] = err(r.transform, pair.T_gt)
            row[f"{name} T"] = np.asarray(r.transform).tolist()
            row[f"{name} s"] = float(r.timings.get("fine", 0.0))
            row[f"{name} photometric"] = bool(r.details.get("fine", {}).get("photometric", False))
        t0 = time.perf_counter()
        ra = fpfh_ransac(pair.src, pair.tgt)
        ci = colored_icp(pair.src, pair.tgt, ra.T)
        row["cicp"] = err(ci.T, pair.T_gt)
        row["cicp total s"] = time.perf_counter() - t0
        cc = colored_icp(pair.src, pair.tgt, c.transform)
        row["cicp@coarse"] = err(cc.T, pair.T_gt)
        row["cicp@coarse s"] = cc.seconds
        rows.append(row)
        print(f"{pair.name}: " + ", ".join(f"{k} {row[k][0]:.3f}/{row[k][1]:.3f}" for k in
                                           ("coarse", *variants, "cicp", "cicp@coarse")), file=sys.stderr)
    cols = ("coarse", *variants, "cicp", "cicp@coarse")
    print("| pair | " + " | ".join(cols) + f" | fine s ({' / '.join(variants)}) | cicp s (same start) |")
    print("|---" * (len(cols) + 3) + "|")
    for r in rows:
        print(f"| {r['pair']} | " + " | ".join(f"{r[k][0]:.3f} / {r[k][1]:.3f}" for k in cols)
              + " | " + " / ".join(f"{r[v + ' s']:.2f}" for v in variants) + f" | {r['cicp@coarse s']:.2f} |")
    for name in variants:
        worse = [r["pair"] for r in rows if r[name][0] > r["cicp"][0] + 0.01 or r[name][1] > r["cicp"][1] + 0.05]
        print(f"\n{name}: worse than RANSAC + colored ICP (tolerance 0.01 deg / 0.05 cm) on {len(worse)} of "
              f"{len(rows)}: {', '.join(worse) or '-'}; median RTE {np.median([r[name][1] for r in rows]):.3f} cm; "
              f"worse than its coarse start on {sum(worse_than_coarse(r, name) for r in rows)}; "
              f"fine s median {np.median([r[f'{name} s'] for r in rows]):.2f} (colored ICP from the same start "
              f"{np.median([r['cicp@coarse s'] for r in rows]):.2f}), slower than it on "
              f"{sum(r[f'{name} s'] > r['cicp@coarse s'] for r in rows)} of {len(rows)}")
    # where a variant ends worse than its coarse start: is the ground truth itself the better fit?
    # (how tightly each pose lays the source on the target, 1 cm grid, the polish's GT-free judge)
    for r in rows:
        for v in variants:
            if worse_than_coarse(r, v):
                p = by_name[r["pair"]]
                sx, sc = voxel_downsample(p.src.xyz, p.src.colors_or_grey(), 0.01)
                tx, tc = voxel_downsample(p.tgt.xyz, p.tgt.colors_or_grey(), 0.01)
                g, col = SurfaceResidual(sx, sc, tx, tc, tau=0.02, n_samples=50_000)(
                    np.stack([np.asarray(r[f"{v} T"]), p.T_gt]))
                r[f"{v} fit vs gt"] = [float(g[0]), float(g[1]), float(col[0]), float(col[1])]
                print(f"\n{r['pair']}: {v} ends worse than its coarse start against T_gt; data fit (1 cm, lower is "
                      f"better) at its pose vs at T_gt: point-to-plane {g[0]:.4f} vs {g[1]:.4f}, color "
                      f"{col[0]:.4f} vs {col[1]:.4f}" + (" (its pose fits the data better than T_gt does)"
                                                         if g[0] < g[1] and col[0] < col[1] else ""))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
