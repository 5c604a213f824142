"""Pick the best validated checkpoint among training runs and export it as the shipped weights.

    python scripts/ship_checkpoint.py runs/pretrain runs/lora runs/finetune

"Best": the highest validation registration recall, then inlier ratio (the figures ``gegs train``
stores in each ``best.pt``, measured on the same validation pairs). Only replaces the shipped file
when the winner beats it (issue #9: commit a checkpoint only when it beats the committed one).
"""

from __future__ import annotations

import sys
from pathlib import Path

from gegs.train import checkpoint


def score(ck: dict) -> tuple[float, float]:
    v = ck.get("meta", {}).get("val", {})
    return float(v.get("rr", -1)), float(v.get("ir", -1))


def main(runs: list[str]) -> int:
    cands = []
    for r in runs:
        p = Path(r) / "best.pt"
        if p.is_file():
            ck = checkpoint.load(p)
            cands.append((score(ck), p))
            print(f"{p}: val RR {score(ck)[0]:.3f}, IR {score(ck)[1]:.3f}")
    if not cands:
        print("no best.pt found", file=sys.stderr)
        return 2
    best_score, best = max(cands)
    if checkpoint.SHIPPED.is_file():
        cur = score(checkpoint.load(checkpoint.SHIPPED))
        if cur >= best_score:
            print(f"the shipped checkpoint ({cur[0]:.3f}, {cur[1]:.3f}) is at least as good; not replaced")
            return 0
    checkpoint.export(best, checkpoint.SHIPPED)
    print(f"shipped {best} -> {checkpoint.SHIPPED} ({checkpoint.SHIPPED.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
