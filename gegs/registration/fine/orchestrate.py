"""The fine stage end to end: :func:`refine` runs the levels coarse to fine and keeps the start unless
the result is better by the stage's own loss.

Per level: the render views (on the overlap at the level's start) and the target render when the level
has L_photo, the source render set cropped to the target (:func:`.render._near_target`), the level's
objective (eq. 11, :mod:`.objective`) and one solver run (:mod:`.solvers`) from the previous level's
best pose. The first level's correspondence gate is at least ``first_gate`` m, mutual neighbours are
kept on the levels ``mutual_levels`` says.

Keep-the-start rule: the result is the last level's best pose, and never one whose loss, summed over
every level's objective (the photometric levels included: on a flat wall only they can tell), is above
the start's; the start is kept then.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from gegs.config import FineConfig
from gegs.geometry.gaussians import GaussianSet
from gegs.geometry.se3 import apply
from gegs.registration.fine.conditioning import degeneracy
from gegs.registration.fine.levels import build_levels
from gegs.registration.fine.objective import _evaluate, _memo
from gegs.registration.fine.render import _near_target, target_render
from gegs.registration.fine.solvers import adam_level, lm_level
from gegs.registration.fine.view_renderer import ViewRenderer
from gegs.registration.fine_records import FineIteration, FineResult
from gegs.render.cameras import overlap_points, overlap_views


def _judge(evaluate, T_eval: np.ndarray) -> float:
    e = evaluate(T_eval)
    return e["loss_total"] if e["n_geo"] else float("inf")


def refine(
    src_xyz: np.ndarray, src_rgb: np.ndarray, tgt_xyz: np.ndarray, tgt_rgb: np.ndarray, T0: np.ndarray,
    settings: FineConfig | None = None, *, superpoints: tuple[GaussianSet, GaussianSet] | None = None,
    on_step: Callable[[FineIteration, dict | None], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_views: Callable[[Any], None] | None = None,
) -> FineResult:
    """Refine ``T0`` (src -> tgt) coarse to fine over ``settings.levels`` (:mod:`gegs.registration.fine`)."""
    s = settings or FineConfig()
    T = np.asarray(T0, dtype=np.float64).copy()
    res = FineResult(T.copy())
    photo = s.photometric == "on"
    if s.photometric == "auto":
        res.degeneracy = degeneracy(src_xyz, tgt_xyz, T, s)
        photo = res.degeneracy < s.degenerate_ratio
    res.photometric = photo
    levels = build_levels(src_xyz, src_rgb, tgt_xyz, tgt_rgb, s, superpoints, photo=photo)
    renderer = ViewRenderer(src_xyz, src_rgb, tgt_xyz, tgt_rgb, T, s) if s.record_renders and on_step else None
    if renderer is not None and on_views is not None:
        on_views(renderer.views)  # the fixed cameras of the renders attached to every step
    it_global = 0
    judges: list[Callable[[np.ndarray], float]] = []
    for li, (lv, n_it) in enumerate(zip(levels, s.iterations, strict=True)):
        views, tgt_render = None, None
        last = li == len(levels) - 1
        gate = max(s.gate * lv.voxel, s.first_gate) if li == 0 else s.gate * lv.voxel
        mutual = s.mutual_levels == "all" or (s.mutual_levels == "last" and last)
        if lv.gs_src is not None:
            x = apply(T, lv.src_xyz)
            ov = overlap_points(x, lv.tgt_xyz, s.gate * lv.voxel, lv.tgt_tree)
            if len(ov) >= 50:
                nrm = lv.tgt_normals[lv.tgt_tree.query(ov, k=1, workers=-1)[1]]
                views = overlap_views(ov, nrm, n_views=s.n_views, sigma=lv.render_sigma, max_size=s.max_image)
                tgt_render = target_render(lv, views, s)
                lv = dataclasses.replace(lv, gs_src=_near_target(lv, T, s.render_margin * lv.voxel))

        evaluate = _memo(functools.partial(_evaluate, lv, views, tgt_render, gate, mutual, s))
        judges.append(functools.partial(_judge, evaluate))

        def record(T_it: np.ndarray, e: dict[str, Any], accepted: bool, step: float, li=li, voxel=lv.voxel) -> None:
            nonlocal it_global
            it_global += 1
            rec = FineIteration(iteration=it_global, level=li, voxel=voxel, accepted=accepted, T=T_it.tolist(),
                                loss_photo=e["loss_photo"], loss_geo=e["loss_geo"], loss_total=e["loss_total"],
                                n_geo=int(e["n_geo"]), n_pix=int(e.get("n_pix", 0)), step=step)
            res.iterations.append(rec)
            if on_step is not None:
                on_step(rec, renderer(T_it) if renderer is not None else None)

        if s.solver == "adam":
            out = adam_level(lv, views, tgt_render, gate, mutual, s, T, n_it * s.adam_steps_per_iteration, evaluate,
                             record, should_stop)
        else:
            out = lm_level(evaluate, T, n_it, lv.voxel, s, record, should_stop)
        if out.reason:
            res.reason = out.reason
        if out.converged:
            res.converged = True
        T = out.T
    # the keep-the-start rule (module docstring)
    if judges:
        l0 = sum(j(np.asarray(T0, float)) for j in judges)
        l1 = sum(j(T) for j in judges)
        res.loss_start, res.loss_final = l0, l1
        if not l1 <= l0:
            res.reason = (res.reason + "; " if res.reason else "") + "refinement did not lower the loss: start kept"
            T = np.asarray(T0, float).copy()
    res.T = T
    return res


class FineRefiner:
    """Stage 5 of Fig. 2 (eq. 10-17), built once from the ``fine`` block (its ``device`` set to the run's):
    ``stage(pair, T0, superpoints=..., on_step=..., should_stop=..., on_views=...)`` -> :class:`FineResult`
    (:func:`refine` on the pair's full clouds)."""

    def __init__(self, cfg: FineConfig) -> None:
        self.cfg = cfg

    def __call__(self, pair, T0: np.ndarray, **kw) -> FineResult:
        return refine(pair.src.xyz, pair.src.colors_or_grey(), pair.tgt.xyz, pair.tgt.colors_or_grey(), T0,
                      self.cfg, **kw)
