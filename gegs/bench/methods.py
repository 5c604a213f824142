"""The methods a benchmark compares, each a function ``pair -> MethodRun`` on the same pair.

GeGS methods are the pipeline under a config (the defaults, or one switch of an ablation over them);
the baselines are the field's tools with their tutorials' settings (:mod:`gegs.baselines`).

- ``gegs``: ``gegs register`` as shipped (learned matcher with its training-free fallback, LGR, eq. 6-9,
  the fine stage with photometric 'auto' and the colored-ICP polish).
- ``gegs_fpfh``: the training-free matcher (FPFH + color) instead of the learned one.
- ``gegs_coarse``: the coarse stage alone (fine stage off).
- ``gegs_no_gaussian``: without Gaussian superpoint registration (eq. 6-9).
- ``gegs_ransac``: RANSAC instead of LGR.
- ``gegs_photo`` / ``gegs_no_photo``: the photometric term (eq. 10) forced on / off.
- ``gegs_no_polish``: without the final colored-ICP polish.
- ``fpfh_ransac``: Open3D FPFH + RANSAC (global-registration tutorial).
- ``ransac_cicp``: that, then Open3D multi-scale colored ICP (colored-registration tutorial).
- ``ransac_gicp``: that, then GICP (small_gicp when installed, else Open3D's generalized ICP; the row's
  ``extra["gicp"]`` says which ran).
- ``kiss_matcher``: KISS-Matcher's global registration (FasterPFH, ROBIN, GNC-TLS) at the same 5 cm voxel
  (:mod:`gegs.bench.kiss`); ``kiss_cicp`` / ``kiss_gicp``: that, then the same colored ICP / GICP as
  above. Their ``reported_success`` is KISS-Matcher's ``valid`` (False: it found no pose, the row's pose
  is the identity); a pair on which KISS-Matcher crashes gets its rows with ``error`` set.
  ``small_gicp`` and ``kiss_matcher`` install with ``pip install 'gegs[bench]'`` (or ``[dev]``).

Seconds per stage (Table 2's split): ``model`` (features / network: GeGS's superpoints + matching,
FPFH's voxelization + features, KISS-Matcher's voxelization + FasterPFH by its own clocks), ``pose``
(the estimator: LGR or RANSAC, and eq. 6-9; KISS-Matcher's matching, ROBIN and solver), ``fine`` (GeGS's
fine stage, or the ICP after the global registration) and ``total``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gegs.types import Pair

GEGS_SWITCHES: dict[str, dict[str, Any]] = {
    "gegs": {},
    "gegs_fpfh": {"matcher": "fpfh"},
    "gegs_coarse": {"fine": {"enabled": False}},
    "gegs_no_gaussian": {"gaussian_registration": {"enabled": False}},
    "gegs_ransac": {"coarse": "ransac"},
    "gegs_photo": {"fine": {"photometric": "on"}},
    "gegs_no_photo": {"fine": {"photometric": "off"}},
    "gegs_no_polish": {"fine": {"polish": "none"}},
}
BASELINES = ("fpfh_ransac", "ransac_cicp", "ransac_gicp", "kiss_matcher", "kiss_cicp", "kiss_gicp")
METHODS = (*GEGS_SWITCHES, *BASELINES)
DEFAULT_METHODS = ("gegs", "gegs_fpfh", "gegs_coarse", "gegs_no_gaussian", "fpfh_ransac", "ransac_cicp", "ransac_gicp",
                   "kiss_matcher", "kiss_gicp")
SWEEP_SAMPLES = (5000, 2500, 1000, 500, 250)  # Table 1's sample counts


@dataclass
class MethodRun:
    """One method on one pair.

    Attributes:
        T: (4, 4) estimated src -> tgt.
        seconds: {"model", "pose", "fine", "total"}.
        reported_success: the method's own verdict (GeGS: ``result.success``), None when it has none.
        correspondences: putative (src (K, 3), tgt (K, 3)) best first, for IR, FMR and the RANSAC sweep.
        pir: PIR (eq. 29) of its superpoint matches (GeGS only; needs the ground truth, computed after).
        extra: method-specific facts (matcher used, whether eq. 6-9 / the polish were kept, ...).
    """

    T: np.ndarray
    seconds: dict[str, float]
    reported_success: bool | None = None
    correspondences: tuple[np.ndarray, np.ndarray] | None = None
    pir: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def method_config(method: str, config: dict | None = None) -> dict[str, Any]:
    """The full RegistrationConfig (as a dict) a GeGS method runs with: the user's overrides, then the
    method's switch. What the debugger's "open" uses to rerun the pair exactly."""
    from gegs.config import resolve

    if method not in GEGS_SWITCHES:
        raise ValueError(f"{method!r} is not a GeGS method")
    return resolve(config, GEGS_SWITCHES[method]).to_dict()


class _Points:
    """Observer keeping the pipeline's point correspondences (the Correspondences event)."""

    def __init__(self) -> None:
        self.src = self.tgt = self.scores = None

    def __call__(self, ev) -> None:
        from gegs.events import Correspondences

        if isinstance(ev, Correspondences) and ev.kind == "point":
            self.src, self.tgt, self.scores = ev.src_xyz, ev.tgt_xyz, ev.scores


def _gegs_runner(method: str, config: dict | None) -> Callable[[Pair], MethodRun]:
    from gegs.config import RegistrationConfig
    from gegs.pipeline import Pipeline

    points = _Points()
    pipe = Pipeline(RegistrationConfig.from_dict(method_config(method, config)), observers=[points])

    def run(pair: Pair) -> MethodRun:
        points.src = points.tgt = points.scores = None
        r = pipe.run(pair)
        t = r.timings
        corr = None
        if points.src is not None:
            order = np.argsort(-np.asarray(points.scores), kind="stable")
            corr = (np.asarray(points.src, np.float64)[order], np.asarray(points.tgt, np.float64)[order])
        polish = r.details.get("fine", {}).get("polish", {})
        extra = {"matcher": r.details.get("matcher"), "reason": r.reason, "n_inliers": r.n_inliers,
                 "confidence": r.confidence, "outcome": r.outcome,
                 "gaussian_kept": r.details.get("gaussian_registration", {}).get("kept"),
                 "photometric": r.details.get("fine", {}).get("photometric"), "polish_kept": polish.get("kept")}
        return MethodRun(np.asarray(r.transform), {
            "model": t.get("superpoints", 0.0) + t.get("matching", 0.0),
            "pose": t.get("estimator", 0.0) + t.get("gaussian_registration", 0.0),
            "fine": t.get("fine", 0.0), "total": t.get("total", 0.0)},
            bool(r.success), corr, r.metrics.get("patch_inlier_ratio"), extra)

    return run


_LAST_RANSAC: list = [None, None]  # [weakref to the pair, its FPFH + RANSAC result]


def _fpfh_ransac_once(pair: Pair):
    """Open3D FPFH + RANSAC of ``pair``, computed once for the baselines that start from it (the ICPs
    refine the very pose ``fpfh_ransac`` reports, and each costs its own RANSAC no second time)."""
    import weakref

    from gegs.baselines import fpfh_ransac

    ref, res = _LAST_RANSAC
    if ref is None or ref() is not pair:
        res = fpfh_ransac(pair.src, pair.tgt, with_correspondences=True)
        _LAST_RANSAC[:] = [weakref.ref(pair), res]
    return res


_LAST_KISS: list = [None, None]  # [weakref to the pair, its KISS-Matcher result or the exception it raised]


def _kiss_once(pair: Pair):
    """KISS-Matcher of ``pair``, once for the three methods that start from it (a crash, once too)."""
    import weakref

    from gegs.bench.kiss import kiss_matcher

    ref, res = _LAST_KISS
    if ref is None or ref() is not pair:
        try:
            res = kiss_matcher(pair.src, pair.tgt)
        except Exception as e:
            res = e.with_traceback(None)  # (its frames would keep this pair's clouds alive)
        _LAST_KISS[:] = [weakref.ref(pair), res]
    if isinstance(res, Exception):
        raise res
    return res


def _refine(method: str, pair: Pair, T: np.ndarray, sec: dict[str, float], extra: dict[str, Any]) -> np.ndarray:
    """The refinement a baseline's name ends in (``_cicp``, ``_gicp``, none) from ``T``; its time under
    ``fine``, which ICP ran in ``extra``."""
    from gegs.baselines import colored_icp, generalized_icp

    if method.endswith("_cicp"):
        b = colored_icp(pair.src, pair.tgt, T)
    elif method.endswith("_gicp"):
        b = generalized_icp(pair.src, pair.tgt, T)
        extra["gicp"] = "small_gicp" if b.method == "small_gicp" else "open3d"
    else:
        return T
    sec["fine"], extra["icp"], extra["icp_fitness"] = b.seconds, b.method, b.fitness
    return b.T


def _baseline_runner(method: str) -> Callable[[Pair], MethodRun]:
    def run(pair: Pair) -> MethodRun:
        if method.startswith("kiss_"):
            k = _kiss_once(pair)
            sec = {"model": k.seconds_features, "pose": k.seconds - k.seconds_features, "fine": 0.0}
            extra = {"kiss_valid": k.valid, "kiss_inliers": k.n_inliers, "kiss_rotation_inliers": k.n_rotation_inliers,
                     "kiss_pruned": k.n_pruned,
                     "kiss_clocks": k.clocks, "kiss_ipc_seconds": k.ipc_seconds, "kiss_threads": k.threads}
            T = _refine(method, pair, k.T, sec, extra)
            sec["total"] = sec["model"] + sec["pose"] + sec["fine"]
            return MethodRun(T, sec, k.valid, k.correspondences, None, extra)
        ra = _fpfh_ransac_once(pair)
        sec = {"model": ra.seconds_features, "pose": ra.seconds - ra.seconds_features, "fine": 0.0}
        extra = {"ransac_fitness": ra.fitness}
        T = _refine(method, pair, ra.T, sec, extra)
        sec["total"] = sec["model"] + sec["pose"] + sec["fine"]
        return MethodRun(T, sec, None, ra.correspondences, None, extra)

    return run


def runner(method: str, config: dict | None = None) -> Callable[[Pair], MethodRun]:
    if method in GEGS_SWITCHES:
        return _gegs_runner(method, config)
    if method in BASELINES:
        return _baseline_runner(method)
    raise ValueError(f"unknown method {method!r} (expected some of {', '.join(METHODS)})")


_CACHE: dict[str, Callable[[Pair], MethodRun]] = {}


def cached_runner(method: str, config: dict | None = None) -> Callable[[Pair], MethodRun]:
    """One runner per (method, config) per process: a worker builds its pipelines (weights, warm-up)
    once, not once per pair."""
    key = method + json.dumps(config or {}, sort_keys=True)
    if key not in _CACHE:
        _CACHE[key] = runner(method, config)
    return _CACHE[key]


def sweep(corr: tuple[np.ndarray, np.ndarray], samples: tuple[int, ...], seed: int = 0,
          tau: float = 0.05) -> dict[int, tuple[np.ndarray, float]]:
    """Table 1: RANSAC (50k iterations, 5 cm inlier distance, Open3D's edge-length check) on the best
    ``n`` correspondences, for each n in ``samples``. Returns n -> (T, seconds).

    The estimator is GeGS's own seeded, vectorized RANSAC (``registration.estimators.ransac``), not
    Open3D's: Open3D's parallel RANSAC stops at a data-dependent iteration that depends on thread
    timing, so two runs of one pair differ (measured: another process, another pose), and a benchmark
    must give the same numbers whichever executor ran it."""
    from gegs.registration.estimators import ransac

    out = {}
    for n in samples:
        t0 = time.perf_counter()
        P, Q = corr[0][:n], corr[1][:n]
        e = ransac(P, Q, np.ones(len(P)), tau=tau, iterations=50_000, seed=seed)
        out[int(n)] = (np.asarray(e.T), time.perf_counter() - t0)
    return out
