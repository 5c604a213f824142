"""Synthetic training pairs closer to real scans: a sensor and a room drawn per seed, ambiguous pairs
rejected, and the seed split that keeps selection and evaluation apart.

Part of :mod:`gegs.data.synthetic`. :func:`make_pair` with default settings is the evaluation
generator (seeds >= 9000, unchanged); training pairs come from :func:`training_pair`, which draws per
seed what a fixed config keeps constant and a learned matcher must not get used to:

- the camera: resolution 256x192 .. 400x300, horizontal field of view 50-70 deg (``fx_scale``);
- the cloud density: voxel 1.0-2.5 cm;
- a Kinect-like sensor (Khoshelham & Elberink 2012; Nguyen et al. 2012): depth noise
  ``a + b z^2`` with a in 0.5-2 mm and b in 0.5-3 mm/m^2, disparity quantization (depth steps of
  ``q z^2``, q in 0-0.003 /m), missing returns at grazing incidence and on dark surfaces;
- colors: per-pixel noise, the target's exposure change and the source's own white balance;
- the room: floor sides 3-8 m, ceiling 2.3-3.2 m, 2-12 pieces of furniture.

A pair whose geometry leaves a direction free (a wall and a floor seen alone: every method slides
there, the bench found seeds 9100-9102 ending ~1 m off) is ambiguous by construction and is rejected:
:func:`ambiguity` measures it from the ground truth with the fine stage's own degeneracy test.

Seed split (issue #20's evaluation hygiene): seeds < 5000 train; 5000-5999 choose checkpoints and
thresholds (:data:`SELECTION_SEEDS`); >= 9000 (``EVAL_SEED_START``) are reported on. Nothing trains on
the last two.
"""

from __future__ import annotations

import numpy as np

from gegs.data.synthetic.config import EVAL_SEED_START, SynthConfig, is_eval_seed
from gegs.errors import ConfigError

SELECTION_SEEDS = range(5000, 6000)
AMBIGUOUS_BELOW = 1e-4  # fine.degeneracy: a plane ~1e-6, rooms here >= 8e-4


def seed_split(seed: int) -> str:
    """'train' (< 5000), 'select' (5000-5999), 'report' (>= 9000) or 'unused' (6000-8999)."""
    seed = int(seed)
    if is_eval_seed(seed):
        return "report"
    if seed in SELECTION_SEEDS:
        return "select"
    return "train" if 0 <= seed < SELECTION_SEEDS.start else "unused"


def sensor_config(seed: int, overlap: float) -> SynthConfig:
    """The per-seed camera, sensor and room (module docstring), as a SynthConfig."""
    r = np.random.default_rng([int(seed), 20])
    w = int(r.choice([256, 320, 400]))
    rx = float(r.uniform(3.0, 8.0))
    ry = float(r.uniform(3.0, min(8.0, rx + 1.0)))
    n_lo = int(r.integers(2, 7))
    return SynthConfig(
        overlap=float(overlap), seed=int(seed), width=w, height=w * 3 // 4,
        fx_scale=float(r.uniform(0.71, 1.07)), voxel=float(r.uniform(0.01, 0.025)),
        depth_noise=float(r.uniform(0.0005, 0.002)), depth_noise_quad=float(r.uniform(0.0005, 0.003)),
        depth_quantization=float(r.choice([0.0, r.uniform(0.001, 0.003)])),
        grazing_dropout=float(r.uniform(0.3, 1.0)), dark_dropout=float(r.uniform(0.0, 0.8)),
        color_noise=float(r.uniform(0.005, 0.04)), exposure_change=float(r.uniform(0.3, 1.0)),
        white_balance=float(r.uniform(0.0, 1.0)), lighting=float(r.uniform(0.4, 1.0)),
        room_x=(rx, rx), room_y=(ry, ry), room_height=(2.3, 3.2), n_furniture=(n_lo, n_lo + int(r.integers(0, 7))),
    )


def ambiguity(pair) -> float:
    """How well the pair's own overlap constrains the pose at the ground truth (the fine stage's
    degeneracy ratio; below :data:`AMBIGUOUS_BELOW` geometry leaves a direction free)."""
    from gegs.config import FineConfig
    from gegs.registration.fine import degeneracy

    return degeneracy(pair.src.xyz, pair.tgt.xyz, pair.T_gt, FineConfig())


def training_pair(seed: int, overlap: float):
    """The training pair of seed ``seed`` (not an evaluation seed) at ``overlap`` with the per-seed
    sensor, or None when it is rejected: ambiguous (``meta['ambiguity']`` < :data:`AMBIGUOUS_BELOW`)
    or the overlap is out of this room's reach. Callers take the next seed."""
    from gegs.data.synthetic.pairs import make_pair

    if is_eval_seed(seed):
        raise ConfigError(f"seed {seed} is reserved for evaluation (>= {EVAL_SEED_START})")
    try:
        p = make_pair(sensor_config(seed, overlap))
    except ConfigError:
        return None
    p.meta["ambiguity"] = a = ambiguity(p)
    return p if a >= AMBIGUOUS_BELOW else None
