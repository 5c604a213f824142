"""Cold-start and first-run timings (issue #14): this checkout vs an earlier revision, interleaved.

For each variant, from a cold process (3 repetitions, median wall time): ``gegs --help``,
``gegs register PAIR --no-fine``, ``gegs register PAIR``; and, in one process, the stage timings of
the first and the second registration of the same pair.

    python benchmarks/startup.py [--before REV] [--pair PAIR.npz]

``--before`` (default a8b7353, the revision before the fix) is checked out into a temporary git
worktree and put first on PYTHONPATH, so both variants run with the same interpreter and packages.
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

STAGES = r"""
import json, sys
from gegs.data.pairs import load_pair
from gegs.pipeline import Pipeline
pair = load_pair(sys.argv[1])
pipe = Pipeline()
out = [pipe.run(pair).timings for _ in range(2)]
print(json.dumps(out))
"""


def run(cmd: list[str], env: dict) -> float:
    t = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=env["PYTHONPATH"])
    if r.returncode not in (0, 3):
        raise RuntimeError(f"{cmd}: {r.stderr[-500:]}")
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", default="a8b7353")
    ap.add_argument("--pair", default=str(ROOT.parent / "shared" / "data" / "pairs" / "7scenes_redkitchen_f0008_f0057.npz"))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp()) / "before"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tmp), args.before], check=True,
                   capture_output=True)
    for v, path in (("before", tmp), ("after", ROOT)):  # which code each variant really imports
        r = subprocess.run([sys.executable, "-c", "import gegs; print(gegs.__file__)"], capture_output=True,
                           text=True, cwd=path, env=dict(os.environ, PYTHONPATH=str(path)))
        print(f"{v}: {r.stdout.strip()}")
    try:
        variants = {"before": dict(os.environ, PYTHONPATH=str(tmp)), "after": dict(os.environ, PYTHONPATH=str(ROOT))}
        cli = [sys.executable, "-c", "import sys; from gegs.cli import main; sys.exit(main())"]
        cmds = {"gegs --help": ["--help"], "register --no-fine": ["register", args.pair, "--no-fine", "--quiet"],
                "register": ["register", args.pair, "--quiet"]}
        walls: dict = {v: {c: [] for c in cmds} for v in variants}
        for _ in range(args.repeats):
            for c, a in cmds.items():
                for v, env in variants.items():
                    walls[v][c].append(run(cli + a, env))
        stages = {}
        for v, env in variants.items():
            r = subprocess.run([sys.executable, "-c", STAGES, args.pair], env=env, capture_output=True, text=True,
                               cwd=env["PYTHONPATH"])  # python -c puts the cwd first on sys.path
            stages[v] = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"| command (cold process, median of {args.repeats}) | before s | after s |")
        print("|---|---|---|")
        for c in cmds:
            print(f"| `{c}` | {statistics.median(walls['before'][c]):.2f} | {statistics.median(walls['after'][c]):.2f} |")
        keys = ["superpoints", "matching", "estimator", "gaussian_registration", "fine", "total", "startup"]
        print("\n| variant | run | " + " | ".join(keys) + " |")
        print("|---|---|" + "---|" * len(keys))
        for v in variants:
            for k, t in enumerate(stages[v]):
                print(f"| {v} | {k + 1} | " + " | ".join(f"{t.get(s, float('nan')):.2f}" for s in keys) + " |")
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp)], capture_output=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
