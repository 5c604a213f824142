"""Pick the best validated checkpoint among training runs and export it as the shipped weights.

    python scripts/ship_checkpoint.py runs/generalize [runs/other ...] [--dry-run]

"Best": the highest validation registration recall, then inlier ratio, with every candidate *and the
checkpoint shipped now* validated again here on the same pairs: the first run's validation split
(``val_first..val_last`` 7-Scenes frames and the synthetic selection seeds; never the report split).
Scores stored in older checkpoints were measured on other pairs, so they are not compared. The shipped
file is replaced only when a candidate beats it (issue #9: commit a checkpoint only when it wins).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from gegs.model import checkpoint


def main(runs: list[str], dry_run: bool = False) -> int:
    from gegs.config import RegistrationConfig, TrainConfig
    from gegs.train.loop import load_sources, val_subset, validate

    cands = [Path(r) / "best.pt" for r in runs if (Path(r) / "best.pt").is_file()]
    if not cands:
        print("no best.pt found", file=sys.stderr)
        return 2
    cfg = TrainConfig.from_dict(checkpoint.load(cands[0])["meta"]["train_config"])
    reg = RegistrationConfig.from_dict(cfg.registration)
    reg.model = cfg.model
    _, _, val = load_sources(dataclasses.replace(cfg, synthetic_pairs=0), reg)
    keep = val_subset(val, cfg.val_pairs)
    print(f"validation: {len(keep)} pairs of frames {cfg.val_first}-{cfg.val_last} + {cfg.val_synthetic} selection seeds")

    def score(path: Path) -> tuple[float, float]:
        net, mcfg, _ = checkpoint.load_model(path)
        v = validate(net, val, keep, dataclasses.replace(cfg, model=mcfg), reg)
        print(f"{path}: RR {v.rr:.3f} (10-30%: {v.rr_lo:.3f} n={v.n_lo}, >=30%: {v.rr_hi:.3f}), IR {v.ir:.3f}")
        return v.rr, v.ir

    scored = [(score(p), p) for p in cands]
    best_score, best = max(scored)
    if checkpoint.SHIPPED.is_file() and score(checkpoint.SHIPPED) >= best_score:
        print("the shipped checkpoint is at least as good on these pairs; not replaced")
        return 0
    if dry_run:
        print(f"would ship {best} (--dry-run: nothing written)")
        return 0
    checkpoint.export(best, checkpoint.SHIPPED)
    print(f"shipped {best} -> {checkpoint.SHIPPED} ({checkpoint.SHIPPED.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    sys.exit(main([a for a in args if a != "--dry-run"], dry_run="--dry-run" in args))
