"""``L_total = L_geo + lambda_p L_photo`` (eq. 11) and its Gauss-Newton normal equations at a pose.

One level's objective: its gate and mutual-neighbour rule for L_geo, and, where the level renders, its
views and target render for L_photo. ``lambda_p`` drops to 0 where no pixel is in the overlap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from gegs.config import FineConfig
from gegs.registration.fine.geometric import geometric_terms
from gegs.registration.fine.levels import Level
from gegs.registration.fine.photometric import photometric_terms
from gegs.render.cameras import Views


def _evaluate(lv: Level, views: Views | None, tgt_render, gate: float, mutual: bool, s: FineConfig,
              T_eval: np.ndarray) -> dict[str, Any]:
    """L_total and its normal equations at ``T_eval`` on one level (eq. 11)."""
    lg, Hg, gg, ng = geometric_terms(lv, T_eval, s, gate, mutual)
    lp, Hp, gp, npix = (0.0, np.zeros((6, 6)), np.zeros(6), 0)
    if views is not None:
        lp, Hp, gp, npix = photometric_terms(lv, T_eval, views, tgt_render, s)
    lam = s.lambda_p if npix > 0 else 0.0
    return {"loss_geo": lg, "loss_photo": lp, "loss_total": lg + lam * lp, "H": Hg + lam * Hp,
            "g": gg + lam * gp, "n_geo": ng, "n_pix": npix}


def _memo(evaluate: Callable[[np.ndarray], dict[str, Any]]) -> Callable[[np.ndarray], dict[str, Any]]:
    """``evaluate`` remembered per pose: the final judge re-asks poses the levels already evaluated
    (the first level's start, the last level's best), each a render per view when L_photo is on."""
    seen: dict[bytes, dict[str, Any]] = {}

    def cached(T_eval: np.ndarray) -> dict[str, Any]:
        key = np.asarray(T_eval, dtype=np.float64).tobytes()
        if key not in seen:
            seen[key] = evaluate(T_eval)
        return seen[key]

    return cached
