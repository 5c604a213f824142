"""Does the rendering term make the fine stage more precise? Paired differences with intervals (issue #23).

The 15-pair table of ``fine_vs_colored_icp.py`` cannot settle a sub-millimetre question: five of its pairs
have ground truth looser than the differences measured. Here every pair has exact ground truth, and every
method starts from the same pose, so a difference per pair is the method's alone:

- pairs: synthetic scans (``gegs.data.synthetic``: the Kinect-like depth noise, dropouts, exposure and
  white-balance changes of its defaults; evaluation seeds >= 9000) at overlaps 0.3 / 0.5 / 0.7, and the
  ICL-NUIM frames with the dataset's ground truth (``icl_nuim_livingroom1/sample5_noisy``, frames 0-4,
  every pair: noisy depth; and the clean 0 -> 4 pair);
- starts: the real coarse stage (GeGS's defaults; the fine variants then run the whole pipeline, so the
  fine stage's keep-the-matches guard acts as for a user) and a fixed perturbation of the truth
  (``--perturb-deg`` / ``--perturb-cm``, default 2 deg and 5 cm, one seeded direction per pair; the fine
  stage alone, as with ``--init``);
- methods from each start: the fine stage with the photometric term off, on, and as the default decides
  ('auto'), Open3D multi-scale colored ICP, and GICP (small_gicp where installed, else Open3D's).

Reported per group and start: median RTE (mm) and RRE (deg) of each method, and paired differences with a
bootstrap 95% interval on the median (2,000 resamples of the pairs): photometric on minus off, and the
default's RTE over colored ICP's and over GICP's (a ratio per pair). "Helps" means the interval excludes
zero (one, for ratios). Most pairs tie to the micrometre (both end at the same colored-ICP polish), so the
median can hide a term that matters on a few pairs: the count of pairs where it wins / loses by more than
0.5 mm and a sign test on them are printed beside. Fine-stage and colored-ICP seconds (median) beside.

    python benchmarks/fine_precision.py [--seeds 20] [--overlaps 0.3,0.5,0.7] [--json out/fine_precision.json]
    python benchmarks/fine_precision.py --table out/fine_precision.json     # the tables again, no runs
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np

from gegs._malloc import tune_allocator
from gegs.baselines import colored_icp, generalized_icp
from gegs.config import RegistrationConfig
from gegs.data import shared_data_dir
from gegs.data.pairs import load_pair
from gegs.geometry.se3 import make_T
from gegs.metrics import rre, rte
from gegs.pipeline import Pipeline

METHODS = ("photo off", "photo on", "default", "cicp", "gicp")


def pairs(root: Path | None, seeds: int, overlaps: list[float], first_seed: int = 9000):
    """(group, pair) with exact ground truth (``first_seed`` < 9000: the selection seeds, synthetic only)."""
    from gegs.data.synthetic import make_pair
    from gegs.errors import ConfigError

    if root is not None and first_seed >= 9000:
        sys.path.insert(0, str(Path(__file__).parent))
        from learned_vs_fpfh import rgbd_pairs

        yield from rgbd_pairs(root / "icl_nuim_livingroom1" / "sample5_noisy", "ICL-NUIM noisy", min_overlap=0.0)
        clean = root / "pairs" / "icl_lr1_f0000_f0004_clean.npz"
        if clean.is_file():
            yield "ICL-NUIM clean", load_pair(clean)
    for s in range(first_seed, first_seed + seeds):
        for ov in overlaps:
            try:
                yield "synthetic", make_pair(overlap=ov, seed=s)
            except ConfigError:  # this seed cannot reach the overlap
                continue


def perturbation(name: str, deg: float, cm: float) -> np.ndarray:
    """A fixed error of ``deg`` degrees and ``cm`` centimetres in one seeded direction per pair."""
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t = rng.normal(size=3)
    t *= cm / 100 / np.linalg.norm(t)
    a = np.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    return make_T(R, t)


def run(args) -> list[dict]:
    tune_allocator()
    root = shared_data_dir()
    fine = {"photo off": {"photometric": "off"}, "photo on": {"photometric": "on"}, "default": {}}
    # from a given pose: the fine stage alone (a user's --init); from the coarse stage: the whole pipeline,
    # so the fine stage's guard (keep the coarse pose when refinement slides off the matches) acts as it
    # does for a user; its coarse stage is deterministic, so every variant starts from the same pose
    given = {k: Pipeline(RegistrationConfig.from_dict({"coarse": "none", "fine": v})) for k, v in fine.items()}
    whole = {k: Pipeline(RegistrationConfig.from_dict({"fine": v})) for k, v in fine.items()}
    coarse = Pipeline(RegistrationConfig.from_dict({"fine": {"enabled": False}}))
    rows = []
    t_all = time.perf_counter()
    for group, pair in pairs(root, args.seeds, [float(x) for x in args.overlaps.split(",")], args.first_seed):
        T_gt = pair.T_gt
        c = coarse.run(pair)
        starts = {"coarse stage": np.asarray(c.transform),
                  "perturbed": perturbation(pair.name, args.perturb_deg, args.perturb_cm) @ T_gt}
        for start, T0 in starts.items():
            row = {"pair": pair.name, "group": group, "start": start, "start_err": [rre(T0, T_gt), rte(T0, T_gt)]}
            for name in fine:
                if start == "coarse stage":
                    r = whole[name].run(pair)
                    assert np.allclose(r.coarse_transform, T0), "the fine variants must start from the same pose"
                else:
                    r = given[name].run(pair, init=T0)
                fd = r.details.get("fine", {})
                row[name] = [rre(r.transform, T_gt), rte(r.transform, T_gt), float(r.timings.get("fine", 0.0)),
                             bool(fd.get("photometric", False))]
                if fd.get("degeneracy") is not None:  # what 'auto' reads (fine.degenerate_ratio)
                    row["degeneracy"] = float(fd["degeneracy"])
            ci = colored_icp(pair.src, pair.tgt, T0)
            row["cicp"] = [rre(ci.T, T_gt), rte(ci.T, T_gt), ci.seconds]
            gi = generalized_icp(pair.src, pair.tgt, T0)
            row["gicp"] = [rre(gi.T, T_gt), rte(gi.T, T_gt), gi.seconds, gi.method]
            rows.append(row)
            print(f"{pair.name} ({start}): " + ", ".join(f"{m} {row[m][1] * 1000:.2f} mm" for m in METHODS)
                  + f"  [{time.perf_counter() - t_all:.0f} s]", file=sys.stderr)
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows))
    return rows


def median_ci(x: np.ndarray, n: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """The median and a percentile-bootstrap 95% interval for it."""
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    boots = np.median(x[rng.integers(0, len(x), (n, len(x)))], axis=1)
    return float(np.median(x)), float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def sign_test(k: int, j: int) -> float:
    """Two-sided sign test: P(a split at least this uneven | each pair equally likely to go either way)."""
    from math import comb

    n = k + j
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(0, min(k, j) + 1)) / 2**n
    return float(min(1.0, 2 * tail))


def verdict(m: float, lo: float, hi: float, null: float) -> str:
    return "helps" if hi < null else "hurts" if lo > null else "no difference shown"


def tables(rows: list[dict]) -> str:
    out = []
    for start in dict.fromkeys(r["start"] for r in rows):
        for group in [*dict.fromkeys(r["group"] for r in rows), "all"]:
            rs = [r for r in rows if r["start"] == start and (group == "all" or r["group"] == group)]
            if len(rs) < 3:
                continue
            med = {m: (np.median([r[m][1] for r in rs]) * 1000, np.median([r[m][0] for r in rs])) for m in METHODS}
            out.append(f"\n### {group}, from the {start} ({len(rs)} pairs; start median "
                       f"{np.median([r['start_err'][1] for r in rs]) * 100:.1f} cm / "
                       f"{np.median([r['start_err'][0] for r in rs]):.2f} deg)\n")
            out.append("| method | median RTE (mm) | median RRE (deg) | median s |\n|---|---|---|---|")
            for m in METHODS:
                out.append(f"| {m} | {med[m][0]:.2f} | {med[m][1]:.3f} | {np.median([r[m][2] for r in rs]):.2f} |")
            d = np.array([r["photo on"][1] - r["photo off"][1] for r in rs]) * 1000
            out.append("\n| paired difference (per pair) | median [95% CI] | verdict |\n|---|---|---|")
            m_, lo, hi = median_ci(d)
            out.append(f"| RTE photo on - off (mm) | {m_:+.3f} [{lo:+.3f}, {hi:+.3f}] | rendering "
                       f"{verdict(m_, lo, hi, 0.0)} |")
            better, worse = int((d < -0.5).sum()), int((d > 0.5).sum())
            out.append(f"| pairs where on beats off by > 0.5 mm / loses by > 0.5 mm | {better} / {worse} | sign test "
                       f"p = {sign_test(better, worse):.3f} |")
            for base in ("cicp", "gicp"):
                ratio = np.array([r["default"][1] / max(r[base][1], 1e-6) for r in rs])
                m_, lo, hi = median_ci(ratio)
                out.append(f"| RTE default / {base} | {m_:.2f} [{lo:.2f}, {hi:.2f}] | "
                           f"{'below' if hi < 1 else 'above' if lo > 1 else 'not different from'} 1 |")
            on = sum(r["default"][3] for r in rs)
            out.append(f"\n(the default rendered on {on} of {len(rs)} pairs)")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="synthetic seeds from --first-seed (x each overlap)")
    ap.add_argument("--first-seed", type=int, default=9000,
                    help="9000: the evaluation seeds and ICL-NUIM (reports); 5000: the selection seeds alone (choices)")
    ap.add_argument("--overlaps", default="0.3,0.5,0.7")
    ap.add_argument("--perturb-deg", type=float, default=2.0)
    ap.add_argument("--perturb-cm", type=float, default=5.0)
    ap.add_argument("--json", default="out/fine_precision.json")
    ap.add_argument("--table", default="", help="print the tables of a saved run")
    args = ap.parse_args()
    rows = json.loads(Path(args.table).read_text()) if args.table else run(args)
    print(tables(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
