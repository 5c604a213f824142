"""One level of the pose optimization: Levenberg-Marquardt (default) or Adam (``solver``).

Both move the pose by left-perturbation twists ``T <- exp(xi^) T`` (eq. 12, 17), report every
iteration through ``on_iteration(T, terms, accepted, step)`` (the orchestrator makes the
:class:`~gegs.registration.fine_records.FineIteration` of it) and return the level's best pose.

- LM (:func:`lm_level`) on the 6 twist parameters with the Gauss-Newton normal equations of eq. 11
  (:mod:`.objective`). A level ends when the step is below ``tolerance`` level voxels or after its
  iterations (a "stop after two rejections in a row" rule was measured too: no visible time gain, one
  pair lost); a step that raises the loss is rejected (the damping grows to at least 1, so the next
  try is about half as long).
- Adam (:func:`adam_level`): the paper's reading (A.1), gradient descent on the twist through the
  rasterizer's backward; slower, kept for comparison.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from gegs.config import FineConfig
from gegs.geometry.se3 import rotation_angle, se3_exp
from gegs.registration.fine.conditioning import constrained_directions
from gegs.registration.fine.geometric import nearest_pairs
from gegs.registration.fine.levels import Level
from gegs.registration.fine.photometric import _photo_loss_torch, _photo_weights, _twist_matrix
from gegs.render.cameras import Views

# (pose after the iteration, its terms as _evaluate / adam_steps give them, accepted, |xi| of the step)
OnIteration = Callable[[np.ndarray, dict[str, Any], bool, float], None]


@dataclass
class LevelOutcome:
    T: np.ndarray  # the level's best pose (the next level's start)
    converged: bool = False  # LM: a step fell below the tolerance
    reason: str = ""  # LM: why the level ended early ("" when it did not)


def lm_level(evaluate: Callable[[np.ndarray], dict[str, Any]], T: np.ndarray, n_it: int, voxel: float,
             s: FineConfig, on_iteration: OnIteration, should_stop: Callable[[], bool] | None = None) -> LevelOutcome:
    """Up to ``n_it`` damped Gauss-Newton steps from ``T`` on the level objective ``evaluate``; the best
    pose seen (lowest loss among the accepted ones, the start included)."""
    out = LevelOutcome(T)
    cur = evaluate(T)
    best_T, best = T.copy(), cur
    mu = 1e-3
    for _ in range(n_it):
        if should_stop is not None and should_stop():
            out.reason = "stopped"
            break
        H, g = cur["H"], cur["g"]
        if not np.any(H):
            out.reason = "no geometric or photometric terms (clouds too far apart?)"
            break
        step = -np.linalg.solve(H + mu * (np.diag(np.diag(H)) + 1e-9 * np.eye(6)), g)
        T_new = se3_exp(step) @ T
        new = evaluate(T_new)
        accepted = new["loss_total"] <= cur["loss_total"] or new["n_geo"] > 1.2 * cur["n_geo"]
        if accepted:
            T, cur = T_new, new
            mu = max(mu / 3, 1e-7)
            if cur["loss_total"] <= best["loss_total"]:
                best_T, best = T.copy(), cur
        else:  # at least 1: the next try is about half as long (1e-3 -> 1e-2 barely shortens it: one
            mu = min(max(mu * 10, 1.0), 1e6)  # more render and KD-tree pass for the same rejected step)
        on_iteration(T, cur, bool(accepted), float(np.linalg.norm(step)))
        dT = float(rotation_angle(se3_exp(step)[:3, :3]) + np.linalg.norm(step[3:]))
        if dT < s.tolerance * voxel:  # accepted or not: a step this small changes nothing at this level
            out.converged = True
            break
    out.T = best_T
    return out


def adam_level(lv: Level, views: Views | None, tgt_render, gate: float, mutual: bool, s: FineConfig,
               T: np.ndarray, steps: int, evaluate: Callable[[np.ndarray], dict[str, Any]],
               on_iteration: OnIteration, should_stop: Callable[[], bool] | None = None) -> LevelOutcome:
    """``steps`` Adam steps from ``T`` (:func:`adam_steps`); the pose of lowest loss seen, measured
    against the start's loss by ``evaluate``. Every step is reported as accepted, with step 0.

    Steps are confined to the directions the level's objective constrains at its start
    (:func:`constrained_directions`): Adam divides each gradient component by its own running scale, so
    along a direction the loss does not see (a flat wall's slide on a level without L_photo) it turns
    noise-sized gradients into full-size steps and walks off. Measured on the flat wall: the color levels
    took the pose to 0.008 deg / 0.1 mm and the geometry-only last level walked it to 0.88 deg / 1.0 cm;
    LM does not (its step along such a direction is its gradient's, ~0)."""
    start = evaluate(T)
    best_T, best_l = T.copy(), start["loss_total"]
    P = constrained_directions(start["H"], lv.src_xyz, T, s.degenerate_ratio)
    for T_step, info in adam_steps(lv, views, tgt_render, gate, mutual, s, T, steps, should_stop, P):
        if info["loss_total"] < best_l:
            best_T, best_l = T_step.copy(), info["loss_total"]
        on_iteration(T_step, info, True, 0.0)
    return LevelOutcome(best_T)


def adam_steps(lv: Level, views: Views | None, tgt_render, gate: float, mutual: bool, s: FineConfig,
               T: np.ndarray, steps: int, should_stop=None, project: np.ndarray | None = None
               ) -> Iterator[tuple[np.ndarray, dict[str, Any]]]:
    """The paper's reading (A.1): gradient descent (Adam) on the twist through the rasterizer's
    backward for L_photo and through torch for L_geo; correspondences, masks and weights are refreshed
    every step and held fixed within it (no exposure correction: :func:`._photo_loss_torch`). Yields
    (T, info) per step, T the pose the step's loss was taken at. ``project`` (6, 6): each step is
    projected by it (:func:`.conditioning.constrained_directions`)."""
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    lr = s.adam_lr * lv.voxel
    opt = torch.optim.Adam([xi], lr=lr)
    T_base = torch.from_numpy(np.asarray(T, dtype=np.float64))
    for _ in range(steps):
        if should_stop is not None and should_stop():
            return
        with torch.no_grad():
            T_cur = (torch.linalg.matrix_exp(_twist_matrix(xi)) @ T_base).numpy()
        _, i, j = nearest_pairs(lv, T_cur, gate, mutual)  # fixed correspondences for this step
        opt.zero_grad()
        Tt = torch.linalg.matrix_exp(_twist_matrix(xi)) @ T_base
        lg = torch.zeros((), dtype=torch.float64)
        if len(i) >= 10:
            p = torch.from_numpy(lv.src_xyz[i])
            q = torch.from_numpy(lv.tgt_xyz[j])
            n = torch.from_numpy(lv.tgt_normals[j])
            r = ((p @ Tt[:3, :3].T + Tt[:3, 3] - q) * n).sum(1) / lv.voxel
            lg = torch.nn.functional.huber_loss(r, torch.zeros_like(r), delta=s.huber, reduction="mean")
        lp = torch.zeros((), dtype=torch.float64)
        if views is not None:
            omega = _photo_weights(lv, T_cur, views, tgt_render, s)
            if float(omega.sum()) > 10:
                lp = _photo_loss_torch(lv, Tt, views, tgt_render[0], omega, s)
        loss = lg + s.lambda_p * lp
        if not loss.requires_grad:
            return
        loss.backward()
        if project is None:
            opt.step()
        else:
            before = xi.detach().clone()
            opt.step()
            with torch.no_grad():
                xi.copy_(before + torch.from_numpy(project) @ (xi - before))
        yield T_cur, {"loss_geo": lg.item(), "loss_photo": lp.item(), "loss_total": loss.item(), "n_geo": int(len(i))}
