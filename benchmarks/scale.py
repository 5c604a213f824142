"""Scaling of one pair: time and peak memory per stage at 60k / 250k / 1M points per cloud (issue #11).

The pairs are the shipped real demo pair (ICL-NUIM living room 0->4, ~58k points a side) upsampled:
every point is copied k times with a jitter of 2.5 mm (a quarter of its 1 cm voxel), so the scene,
its overlap and its ground truth stay those of the real pair while the clouds grow. Each size runs in a
fresh process (peak memory is that process's), the pipeline at its defaults, twice: the first run pays
the one-time start-up; the second is reported. Peak memory per stage: a thread samples the process's
resident memory every 5 ms, tagged with the stage the pipeline's events say is running.

    python benchmarks/scale.py [--sizes 60000,250000,1000000] [--json out/scale.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

STAGES = ("superpoints", "matching", "estimator", "gaussian_registration", "fine")
# memory is tagged by the pipeline's events, and matching + the estimator run between the same two
# (SuperpointGaussians of the target, then Correspondences): one memory column for both
MEM_STAGES = ("superpoints", "matching+estimator", "gaussian_registration", "fine")


def upsampled_pair(n: int):
    from gegs.data.demo import demo_pair
    from gegs.types import Pair, PointCloud

    base = demo_pair("real")
    rng = np.random.default_rng(0)

    def grow(c: PointCloud) -> PointCloud:
        k = int(np.ceil(n / len(c)))
        idx = np.tile(np.arange(len(c)), k)[:n]
        jitter = rng.normal(scale=0.0025, size=(n, 3)).astype(np.float32) if k > 1 else 0.0
        return PointCloud(c.xyz[idx] + jitter, c.rgb[idx], name=f"{c.name} x{n}")

    return Pair(grow(base.src), grow(base.tgt), base.T_gt, dict(base.meta), name=f"{base.name}_{n}")


def child(n: int) -> dict:
    import psutil

    from gegs.metrics import rre, rte
    from gegs.pipeline import Pipeline

    proc = psutil.Process()
    pair = upsampled_pair(n)
    stage = {"now": "load"}
    peaks: dict[str, int] = {}
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            r = proc.memory_info().rss
            s = stage["now"]
            peaks[s] = max(peaks.get(s, 0), r)
            time.sleep(0.005)

    def observer(ev) -> None:
        t = type(ev).__name__
        if t == "PairLoaded":
            stage["now"] = "superpoints"
        elif t == "SuperpointGaussians" and ev.side == "tgt":
            stage["now"] = "matching+estimator"
        elif t == "CoarsePose" and ev.method != "gaussian":
            stage["now"] = "gaussian_registration"
        elif t == "CoarsePose":
            stage["now"] = "fine"
        elif t in ("Finished", "Failed"):
            stage["now"] = "done"

    pipe = Pipeline(observers=[observer])
    pipe.run(pair)  # start-up and first-run costs
    rss0 = proc.memory_info().rss
    peaks.clear()
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    r = pipe.run(pair)
    wall = time.perf_counter() - t0
    stop.set()
    th.join()
    return {"points": n, "src": len(pair.src), "tgt": len(pair.tgt), "wall_s": wall,
            "timings": {k: float(v) for k, v in r.timings.items()}, "rss_before_mb": rss0 / 2**20,
            "peak_mb": {k: v / 2**20 for k, v in peaks.items()}, "peak_total_mb": max(peaks.values()) / 2**20,
            "rre_deg": rre(r.transform, pair.T_gt), "rte_cm": 100 * rte(r.transform, pair.T_gt),
            "success": bool(r.success)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="60000,250000,1000000")
    ap.add_argument("--json", default="out/scale.json")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child)))
        return 0
    rows = []
    for n in (int(x) for x in a.sizes.split(",")):
        out = subprocess.run([sys.executable, __file__, "--child", str(n)], capture_output=True, text=True)
        if out.returncode:
            print(out.stderr[-3000:], file=sys.stderr)
            return 1
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"{n}: {rows[-1]['wall_s']:.1f} s, peak {rows[-1]['peak_total_mb']:.0f} MB", file=sys.stderr)
    base = rows[0]
    print("| points / cloud | " + " | ".join(f"{s} s" for s in STAGES) + " | total s | total / points (vs first) "
          "| peak MB per stage (" + ", ".join(MEM_STAGES) + ") | peak MB | RRE ° / RTE cm |")
    print("|---" * (len(STAGES) + 6) + "|")
    # (the resident memory of the process, start-up included: the first row's is mostly torch, Open3D,
    # numba and the network, loaded before any point)
    for r in rows:
        t = r["timings"]
        per = (t["total"] / r["points"]) / (base["timings"]["total"] / base["points"])
        print(f"| {r['points']:,} | " + " | ".join(f"{t.get(s, 0.0):.2f}" for s in STAGES)
              + f" | {t['total']:.2f} | {per:.2f} | " + " / ".join(f"{r['peak_mb'].get(s, 0):.0f}" for s in MEM_STAGES)
              + f" | {r['peak_total_mb']:.0f} | {r['rre_deg']:.3f} / {r['rte_cm']:.3f} |")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
