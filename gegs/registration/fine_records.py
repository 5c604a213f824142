"""The fine stage's typed records (no torch here: the pipeline imports them on the FPFH-only path)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FineIteration:
    """One iteration of the fine stage (an LM step, or one Adam step): the pose after it (src -> tgt, as
    nested lists so the record is plain JSON) and eq. 11's terms at that pose."""

    iteration: int  # 1-based over all levels
    level: int
    voxel: float  # the level's voxel (m); its losses are normalized by it, so levels differ in scale
    accepted: bool  # LM: whether the step lowered the loss (a rejected step leaves T unchanged)
    T: list
    loss_photo: float
    loss_geo: float
    loss_total: float
    n_geo: int  # point-to-plane correspondences
    n_pix: int  # pixels in L_photo (0 when the term is off)
    step: float  # |xi| of the step tried


@dataclass
class FineResult:
    T: np.ndarray
    iterations: list[FineIteration] = field(default_factory=list)
    converged: bool = False
    reason: str = ""
    loss_start: float = float("nan")
    loss_final: float = float("nan")
    photometric: bool = False  # whether L_photo was used
    degeneracy: float | None = None  # the 'auto' test's eigenvalue ratio, when it ran
