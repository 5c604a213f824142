"""Start-up, piece by piece, in a fresh clone and warm (issue #22).

Each variant runs one new Python process that imports and builds what ``gegs register`` needs, one
piece at a time, timing each (in this order, so each line is what that piece adds):

- ``python + gegs``: ``import gegs.cli`` (numpy and what the CLI itself needs);
- ``torch``, ``open3d`` (its geometry and registration modules), ``numba``;
- ``rasterizer kernels``: the fine stage's Numba kernels, loaded from their on-disk cache (compiled
  first, where there is none: a fresh clone before set-up);
- ``weights``: the learned matcher's checkpoint into its network;
- ``pipeline (rest)``: what building the default :class:`gegs.pipeline.Pipeline` still adds;
- the first registration of the pair in that process and the median of three more (``timings.total``:
  the warm pipeline's, issue #22's yardstick) and the first run's ``timings.startup`` (0 here: it was
  paid above). The process tunes the allocator as the ``gegs`` command does (``gegs/_malloc.py``).

Then the same as ``gegs register PAIR`` sees it: the wall time of a new process, against its own
``timings.total`` and against the warm pipeline's. (``gegs register`` with one pair builds its pipeline with
``warm=False``: it imports no Numba and loads no kernels unless a run renders.)

Variants: ``fresh``: a new git worktree of HEAD (no ``__pycache__``, so no Numba cache: what a fresh
clone has before ``scripts/setup.sh`` compiles the kernels); ``set-up``: the same worktree after
``gegs warmup`` (what ``make demo`` / set-up leave behind); ``warm``: this checkout, run twice first.

    python benchmarks/startup.py [--pair PAIR.npz] [--repeats 3] [--variants fresh,set-up,warm]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PIECES = r"""
import json, sys, time
t0 = time.perf_counter(); out = {}
def mark(k):
    global t0
    t = time.perf_counter(); out[k] = t - t0; t0 = t
import gegs.cli; from gegs._malloc import tune_allocator; tune_allocator(); mark("python + gegs")  # as the CLI
import torch; mark("torch")
import open3d, open3d.pipelines.registration; mark("open3d")
import numba; mark("numba")
from gegs.warmup import warm_up; warm_up(True); mark("rasterizer kernels")
from gegs.config import RegistrationConfig
from gegs.registration.learned import LearnedMatcher
cfg = RegistrationConfig(); LearnedMatcher(cfg.model, cfg.superpoints.voxel); mark("weights")
from gegs.data.pairs import load_pair
from gegs.pipeline import Pipeline
pipe = Pipeline(cfg); mark("pipeline (rest)")
pair = load_pair(sys.argv[1])
r1 = pipe.run(pair).timings; r2 = sorted(pipe.run(pair).timings["total"] for _ in range(3))[1]
out["first run total"], out["first run startup"], out["second run total"] = r1["total"], r1.get("startup", 0.0), r2
print(json.dumps(out))
"""

ORDER = ["python + gegs", "torch", "open3d", "numba", "rasterizer kernels", "weights", "pipeline (rest)",
         "first run startup", "first run total", "second run total"]


def pieces(tree: Path, pair: str) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-c", PIECES, pair], env=env, cwd=tree, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-800:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def register(tree: Path, pair: str) -> tuple[float, dict]:
    """Wall time of ``gegs register PAIR`` in a new process, and that run's timings."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    with tempfile.TemporaryDirectory() as d:
        js = Path(d) / "r.json"
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "gegs.cli", "register", pair, "--quiet", "--json", str(js)],
                           env=env, cwd=tree, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if r.returncode not in (0, 3, 4):
            raise RuntimeError(r.stderr[-800:])
        return wall, json.loads(js.read_text())["timings"]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pair", default=None, help="default: the built-in demo pair")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variants", default="fresh,set-up,warm")
    args = ap.parse_args()
    pair = args.pair or str(next((ROOT / "gegs" / "data" / "assets").glob("*.npz")))
    variants = args.variants.split(",")
    rows: dict[str, dict[str, float]] = {}
    walls: dict[str, list[tuple[float, dict]]] = {}
    tmp = Path(tempfile.mkdtemp()) / "clone"
    need_tree = any(v in ("fresh", "set-up") for v in variants)
    if need_tree:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tmp), "HEAD"], check=True,
                       capture_output=True)
    try:
        for v in variants:
            tree = ROOT if v == "warm" else tmp
            if v == "set-up":
                subprocess.run([sys.executable, "-m", "gegs.cli", "warmup"], cwd=tree, check=True, capture_output=True,
                               env=dict(os.environ, PYTHONPATH=str(tree)))
            if v == "warm":
                pieces(tree, pair)
            rows[v] = pieces(tree, pair)  # fresh: the first process compiles (this is the figure)
            walls[v] = [register(tree, pair) for _ in range(args.repeats)]
    finally:
        if need_tree:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp)], capture_output=True)
    print(f"pair {Path(pair).name}, {os.cpu_count()} cores\n")
    print("| piece (s) | " + " | ".join(variants) + " |")
    print("|---|" + "---|" * len(variants))
    for k in ORDER:
        print(f"| {k} | " + " | ".join(f"{rows[v].get(k, float('nan')):.2f}" for v in variants) + " |")
    print(f"\n`gegs register PAIR`, new process, median of {args.repeats} (the fresh variant's first process "
          "compiled above, so these load the cache it left):\n")
    print("| variant | wall s | timings.total s | timings.startup s | wall - total s | warm pipeline's total s "
          "| wall - warm total s |")
    print("|---|---|---|---|---|---|---|")
    for v in variants:
        w = statistics.median(x[0] for x in walls[v])
        tot = statistics.median(x[1]["total"] for x in walls[v])
        st = statistics.median(x[1].get("startup", 0.0) for x in walls[v])
        warm = rows[v]["second run total"]  # issue #22's yardstick: the same pair in a pipeline already run
        print(f"| {v} | {w:.2f} | {tot:.2f} | {st:.2f} | {w - tot:.2f} | {warm:.2f} | {w - warm:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
