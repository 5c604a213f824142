"""Robust pose hypotheses from point correspondences: LGR and RANSAC.

- :func:`lgr`: local-to-global registration (GeoTransformer). Every superpoint match gives a local
  hypothesis (weighted SVD on the point correspondences of its patch pair); each is scored globally
  by the correspondences it explains; the best is refined on its inliers for a few rounds.
- :func:`ransac`: minimal 3-point samples weighted by score, an edge-length pre-check as in Open3D,
  hypotheses scored in vectorized batches (the paper's RANSAC-50k row).

Both return an :class:`Estimate` whose ``n_inliers`` / ``inlier_ratio`` feed the success test.

Global ranking (both estimators). Correspondence agreement alone picks the wrong hypothesis at low
overlap; the overlap a hypothesis creates (:mod:`gegs.registration.verify`) is far better there.
On repetitive structure the reverse holds: in 7-Scenes redkitchen, poses slid by one cabinet width
overlap the target more than the ground truth does (0.50-0.63 against 0.42-0.51, five 3DMatch-bin
pairs). The rank is therefore ``overlap * agreement ** agreement_weight`` (0.3: it recovered two of
those five without losing a low-overlap pair on a 64-pair sample; 0 = overlap alone).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gegs.geometry.rigid import kabsch, kabsch_batched
from gegs.geometry.se3 import apply, displacement_rms


@dataclass
class Estimate:
    T: np.ndarray  # (4, 4)
    inliers: np.ndarray  # (C,) bool over the correspondences
    n_inliers: int
    inlier_ratio: float
    method: str
    n_hypotheses: int
    overlap: float | None = None  # the verifier's score of T, when one was used
    # the best rank among hypotheses that are a *different* pose (points moved > DISTINCT_M apart), over
    # the chosen one's rank: near 1 = two poses explain the data about equally (an ambiguity), near 0 = one
    # pose stands out. None when there was nothing to compare (fewer than two hypotheses).
    runner_up: float | None = None


DISTINCT_M = 0.3  # two poses are "different" when they move the source's matched points this far apart (RMS)


def runner_up(Ts: np.ndarray, rank: np.ndarray, best: np.ndarray, best_rank: float, P: np.ndarray) -> float | None:
    """The best ``rank`` among hypotheses ``Ts`` (H, 4, 4) whose pose differs from ``best`` (the source's
    matched points ``P`` moved more than :data:`DISTINCT_M` apart, RMS), over ``best_rank``; 0 when every
    hypothesis agrees with the best, None without hypotheses."""
    if len(Ts) == 0 or best_rank <= 0:
        return None
    distinct = displacement_rms(Ts, best, P[:: max(1, len(P) // 64)][:64]) > DISTINCT_M
    return float(np.clip(rank[distinct].max() / best_rank, 0.0, 1.0)) if distinct.any() else 0.0


def residuals(T: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """||T P - Q|| for hypotheses T (B, 4, 4) -> (B, N); or T (4, 4) -> (N,)."""
    if T.ndim == 2:
        return np.linalg.norm(apply(T, P) - Q, axis=1)
    X = P[None] @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3] - Q[None]
    return np.sqrt((X * X).sum(2))


def refine_on_inliers(T: np.ndarray, P: np.ndarray, Q: np.ndarray, w: np.ndarray, tau: float, rounds: int) -> np.ndarray:
    """Iteratively re-fit T on the correspondences within ``tau`` (GeoTransformer's LGR refinement)."""
    for _ in range(rounds):
        inl = residuals(T, P, Q) < tau
        if inl.sum() < 3:
            break
        T_new = kabsch(P[inl], Q[inl], w[inl])
        if np.allclose(T_new, T, atol=1e-9):
            break
        T = T_new
    return T


def _scored_estimate(T, P, Q, tau, method, n_hyp) -> Estimate:
    """The :class:`Estimate` of the chosen ``T``: its inliers among the correspondences."""
    inl = residuals(T, P, Q) < tau
    n = int(inl.sum())
    return Estimate(T, inl, n, n / max(len(P), 1), method, n_hyp)


def lgr(
    P: np.ndarray, Q: np.ndarray, scores: np.ndarray, group: np.ndarray, *, tau: float = 0.1, rounds: int = 5,
    seeds: int = 100, verify: Callable[[np.ndarray], np.ndarray] | None = None, agreement_weight: float = 0.3,
) -> Estimate:
    """Local-to-global registration.

    Args:
        P, Q (C, 3): corresponding points (source, target); scores (C,); group (C,): the superpoint
            match of each correspondence (-1: none). tau: inlier distance (m). seeds: extra local
            hypotheses from spatially compatible neighbourhoods (see :func:`compatibility_hypotheses`).
        verify: optional ``(H, 4, 4) -> (H,)`` overlap score (:class:`gegs.registration.verify.OverlapVerifier`);
            when given it ranks the hypotheses (correspondence agreement breaks ties), because at low
            overlap it is the far better judge.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.asarray(scores, dtype=np.float64)
    if len(P) < 3:
        return Estimate(np.eye(4), np.zeros(len(P), bool), 0, 0.0, "lgr", 0)
    groups, inv, counts = np.unique(group, return_inverse=True, return_counts=True)
    keep = (counts >= 3) & (groups >= 0)  # group -1: correspondences that belong to no patch pair
    if not keep.any() and seeds == 0:
        T = kabsch(P, Q, w)
        return _scored_estimate(refine_on_inliers(T, P, Q, w, tau, rounds), P, Q, tau, "lgr", 1)
    # pad local correspondence sets to (G, L) and solve them all at once
    G, L = len(groups), int(counts.max())
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(order)) - starts[inv[order]]
    Pl = np.zeros((G, L, 3))
    Ql = np.zeros((G, L, 3))
    Wl = np.zeros((G, L))
    Pl[inv[order], rank] = P[order]
    Ql[inv[order], rank] = Q[order]
    Wl[inv[order], rank] = w[order] + 1e-9
    Ts = kabsch_batched(Pl[keep], Ql[keep], Wl[keep])
    if seeds > 0:
        Ts = np.concatenate([Ts, compatibility_hypotheses(P, Q, w, tau=tau, seeds=seeds)], 0)
    return _select(Ts, P, Q, w, tau, rounds, verify, "lgr", agreement_weight)


def _select(Ts, P, Q, w, tau, rounds, verify, method, agreement_weight: float = 0.3) -> Estimate:
    """Rank hypotheses globally, refine the best few on their inliers, keep the best after refinement."""
    agree = ((residuals(Ts, P, Q) < tau) * w[None]).sum(1)
    agree_n = agree / max(float(agree.max()), 1e-12)

    def score(T, a):
        # overlap is the better judge at low overlap; on repetitive structure (a row of cabinets) a pose
        # slid by one unit can overlap *more* than the true one, and there the correspondences' vote
        # decides: overlap * agreement^0.3 (measured on 7-Scenes; see the module docstring)
        return a if verify is None else verify(T) * np.maximum(a, 1e-6) ** agreement_weight

    rank = score(Ts, agree_n)
    cand = np.argsort(-rank)[: min(8, len(Ts))]
    refined = np.stack([refine_on_inliers(Ts[c], P, Q, w, tau, rounds) for c in cand])
    r_agree = ((residuals(refined, P, Q) < tau) * w[None]).sum(1) / max(float(agree.max()), 1e-12)
    if verify is None:
        r_rank = r_agree
    else:
        # refinement on correspondences may slide a pose off the surface: keep whichever scores more
        r_rank = score(refined, r_agree)
        keep_seed = rank[cand] > r_rank
        refined[keep_seed] = Ts[cand[keep_seed]]
        r_rank = np.maximum(r_rank, rank[cand])
    b = int(np.argmax(r_rank))
    best = refined[b]
    est = _scored_estimate(best, P, Q, tau, method, len(Ts))
    if verify is not None:
        est.overlap = float(verify(best))
    est.runner_up = runner_up(np.concatenate([Ts, refined]), np.concatenate([rank, r_rank]), best,
                              float(r_rank[b]), P)
    return est


def ransac(
    P: np.ndarray, Q: np.ndarray, scores: np.ndarray, *, tau: float = 0.1, iterations: int = 50_000,
    rounds: int = 5, seed: int = 0, batch: int = 2048, edge_ratio: float = 0.9, confidence: float = 0.999,
    verify: Callable[[np.ndarray], np.ndarray] | None = None, keep: int = 200, agreement_weight: float = 0.3,
) -> Estimate:
    """RANSAC over correspondences, 3-point samples drawn by score, vectorized in batches. The ``keep``
    hypotheses with the most inliers are ranked at the end like LGR's (by ``verify`` when given)."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.asarray(scores, dtype=np.float64)
    n = len(P)
    if n < 3:
        return Estimate(np.eye(4), np.zeros(n, bool), 0, 0.0, "ransac", 0)
    rng = np.random.default_rng(seed)
    prob = (w + 1e-6) / (w + 1e-6).sum()
    best_n, done, needed = 0, 0, iterations
    pool_T, pool_n = np.zeros((0, 4, 4)), np.zeros(0)
    while done < min(iterations, needed):
        b = min(batch, iterations - done)
        idx = rng.choice(n, size=(b, 3), p=prob)
        done += b
        ps, qs = P[idx], Q[idx]
        # Open3D's edge-length checker: pairwise distances must agree within edge_ratio
        dp = np.linalg.norm(ps[:, [0, 1, 2]] - ps[:, [1, 2, 0]], axis=2)
        dq = np.linalg.norm(qs[:, [0, 1, 2]] - qs[:, [1, 2, 0]], axis=2)
        ok = np.all((np.minimum(dp, dq) >= edge_ratio * np.maximum(dp, dq)) & (dp > 1e-6), axis=1)
        if not ok.any():
            continue
        Ts = kabsch_batched(ps[ok], qs[ok])
        counts = (residuals(Ts, P, Q) < tau).sum(1)
        pool_T = np.concatenate([pool_T, Ts])
        pool_n = np.concatenate([pool_n, counts])
        top = np.argsort(-pool_n, kind="stable")[:keep]
        pool_T, pool_n = pool_T[top], pool_n[top]
        if pool_n[0] > best_n:
            best_n = int(pool_n[0])
            needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1 - (best_n / n) ** 3, 1e-12))))
    if len(pool_T) == 0:
        return Estimate(np.eye(4), np.zeros(n, bool), 0, 0.0, "ransac", done)
    est = _select(pool_T, P, Q, w, tau, rounds, verify, "ransac", agreement_weight)
    est.n_hypotheses = done
    return est

def compatibility_hypotheses(
    P: np.ndarray, Q: np.ndarray, w: np.ndarray, *, tau: float = 0.1, seeds: int = 100, k: int = 24,
    max_corr: int = 1000,
) -> np.ndarray:
    """Local hypotheses from spatial compatibility (rigid motions preserve distances, SC^2-PCR style).

    Two correspondences are compatible when ``| ||p_i - p_j|| - ||q_i - q_j|| | < tau``. The ``seeds``
    correspondences with the most (second-order) compatible partners each take their ``k`` most
    compatible partners as a local set and fit a weighted Kabsch transform. These local sets need no
    superpoint structure, so a hypothesis survives even when superpoint matching is weak (low overlap,
    geometry-only clouds). Returns (H, 4, 4).
    """
    n = len(P)
    if n < 3:
        return np.zeros((0, 4, 4))
    sel = np.argsort(-w, kind="stable")[:max_corr]
    p, q, ww = P[sel], Q[sel], w[sel]
    dp = _pdist(p)
    dq = _pdist(q)
    diff = np.abs(dp - dq)
    C = np.clip(1.0 - (diff / tau) ** 2, 0.0, None)
    C *= (dp > tau)  # pairs too close together constrain nothing
    Cb = (C > 0).astype(np.float32)
    sc2 = (Cb @ Cb) * Cb  # second-order compatibility
    degree = sc2.sum(1)
    s = np.argsort(-degree, kind="stable")[: min(seeds, len(sel))]
    kk = min(k, len(sel))
    nb = np.argpartition(-sc2[s], kk - 1, axis=1)[:, :kk]
    nb[:, 0] = s  # the seed itself is always in its set
    Ws = (C[s[:, None], nb] + (nb == s[:, None])) * ww[nb]
    return kabsch_batched(p[nb], q[nb], Ws + 1e-9)


def _pdist(x: np.ndarray) -> np.ndarray:
    """All pairwise distances (N, N), via the Gram matrix (float32 is plenty at these scales)."""
    x = x.astype(np.float32)
    sq = (x * x).sum(1)
    return np.sqrt(np.maximum(sq[:, None] + sq[None] - 2 * x @ x.T, 0))


class Estimator:
    """Stage 3 of Fig. 2: the robust hypothesis, built once from the ``estimator`` block and the
    config's ``coarse`` choice (``'lgr'`` | ``'ransac'``). ``stage(matches, verify)`` -> :class:`Estimate`
    on the matches' positions (``verify``: the pair's :class:`~gegs.registration.verify.OverlapVerifier`
    or None)."""

    def __init__(self, cfg, method: str = "lgr") -> None:  # cfg: gegs.config.EstimatorConfig
        self.cfg, self.method = cfg, method

    def __call__(self, m, verify: Callable[[np.ndarray], np.ndarray] | None) -> Estimate:
        e = self.cfg
        if self.method == "ransac":
            return ransac(m.src_xyz, m.tgt_xyz, m.scores, tau=e.inlier_threshold, iterations=e.ransac_iterations,
                          rounds=e.refine_iterations, seed=e.seed, verify=verify,
                          agreement_weight=e.agreement_weight)
        return lgr(m.src_xyz, m.tgt_xyz, m.scores, m.group, tau=e.inlier_threshold, rounds=e.refine_iterations,
                   seeds=e.compatibility_seeds, verify=verify, agreement_weight=e.agreement_weight)
