"""The orchestrator: the stages of the paper's Fig. 2 in order, each emitting a typed event.

    pair -> superpoints + Gaussians (eq. 4)          SuperpointGaussians x2
         -> superpoint / point matching               Correspondences, Attention
         -> robust hypothesis (LGR | RANSAC)          CoarsePose(method='lgr'|'ransac')
            (success gate; learned evidence too thin -> the FPFH matcher tries, ``matcher_fallback``)
         -> Gaussian superpoint registration (6-9)    CoarsePose(method='gaussian', kept=...)
         -> fine refinement (eq. 10-17, optional)     RenderViews (with record_renders), RefineStep x iterations
            (then the 1 cm colored-ICP polish, ``fine.polish``, kept or not: details.fine.polish)
         -> RegistrationResult                        Finished | Failed

Inference never reads ``pair.T_gt``; when it is known, the result carries metrics and the
correspondence events carry inlier masks (for the viewers), computed after the fact.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gegs import metrics
from gegs.config import RegistrationConfig
from gegs.errors import ConfigError, GegsError
from gegs.events import (
    Attention,
    CoarsePose,
    Correspondences,
    Dispatcher,
    Failed,
    Finished,
    Observer,
    PairLoaded,
    RefineStep,
    RenderViews,
    SuperpointGaussians,
)
from gegs.geometry.se3 import apply
from gegs.registration.estimators import Estimate, lgr, ransac
from gegs.registration.fine_records import FineIteration
from gegs.registration.gaussian_reg import gaussian_registration
from gegs.registration.matching import FPFHMatcher
from gegs.registration.superpoints import SuperpointCloud, build_superpoints
from gegs.registration.verify import OverlapVerifier, SurfaceResidual
from gegs.types import Pair


class Cancelled(GegsError):
    """The run was cancelled by its caller."""


@dataclass
class RegistrationResult:
    """What a run produced. ``transform`` maps src into tgt's frame."""

    transform: np.ndarray
    coarse_transform: np.ndarray
    success: bool
    reason: str
    n_inliers: int
    inlier_ratio: float
    method: str
    timings: dict[str, float] = field(default_factory=dict)
    iterations: list[FineIteration] = field(default_factory=list)  # the fine stage's, in order
    metrics: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["transform"] = np.asarray(self.transform).tolist()
        d["coarse_transform"] = np.asarray(self.coarse_transform).tolist()
        return d


def check_device(device: str) -> None:
    """A clear error for a device this machine does not have (instead of a failure mid-run)."""
    if device == "cpu":  # always there; and importing torch (1.3 s) is not needed for the fpfh coarse stage
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise ConfigError(f"config device: {device!r} is not a torch device ({e})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config device: {device!r} requested but this machine has no CUDA device "
                          f"(torch {torch.__version__}); use --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"config device: {device!r}: only cpu and cuda are supported")


def check_config(config: RegistrationConfig) -> RegistrationConfig:
    """Everything that can be said about ``config`` without running anything: field values, the
    device, a named weights file. Cheap (no imports, no warm-up), so a server can answer a bad
    request at once; :class:`Pipeline` calls it too. Raises ``ConfigError``."""
    cfg = config.validate()
    check_device(cfg.device)
    if cfg.matcher == "learned" and cfg.model.weights and not Path(cfg.model.weights).is_file():
        raise ConfigError(f"config model.weights: {cfg.model.weights!r}: no such checkpoint file")
    return cfg


def make_matcher(cfg: RegistrationConfig):
    if cfg.matcher == "fpfh":
        return FPFHMatcher(cfg.fpfh)
    if cfg.matcher == "learned":
        from gegs.registration.learned import LearnedMatcher

        return LearnedMatcher(cfg.model, cfg.superpoints.voxel, cfg.device)
    raise ConfigError(f"unknown matcher {cfg.matcher!r} (expected fpfh or learned)")


class Pipeline:
    """Runs registrations with one config. Built once (weights, warm-up), then ``run`` as often as
    needed, from several threads at once: a run's state lives in the run, and observers can be given
    per run (``run(pair, observers=[...])``) on top of the pipeline's own, so a server keeps one
    pipeline per config instead of building one per job."""

    def __init__(self, config: RegistrationConfig | None = None, observers: list[Observer] | tuple = ()) -> None:
        self.config = check_config(config or RegistrationConfig())
        self.emit = Dispatcher(observers)  # the pipeline's own observers (every run); add() more
        from gegs.warmup import warm_up

        t0 = time.perf_counter()
        self.matcher = make_matcher(self.config)  # a learned matcher loads its weights here
        self.fallback = (FPFHMatcher(self.config.fpfh) if self.config.matcher == "learned"
                         and self.config.matcher_fallback else None)
        self._startup = time.perf_counter() - t0 + warm_up(self.config.fine.enabled, self.config.device)
        self._startup_lock = threading.Lock()

    def run(self, pair: Pair, *, init: np.ndarray | None = None, run_id: str | None = None,
            cancel: threading.Event | None = None, observers: list[Observer] | tuple = ()) -> RegistrationResult:
        """Register ``pair.src`` onto ``pair.tgt``. Emits Finished on a result (even an unsuccessful
        one) and Failed (then re-raises) on bad input, cancellation or a bug, to the pipeline's
        observers and to this run's ``observers``."""
        rid = run_id or uuid.uuid4().hex[:12]
        emit = self.emit if not observers else _Both(self.emit, Dispatcher(observers))
        try:
            result = self._run(pair, init, rid, cancel, emit)
        except Cancelled as e:
            emit(Failed(run_id=rid, error=str(e) or "cancelled", kind="cancelled"))
            raise
        except GegsError as e:
            emit(Failed(run_id=rid, error=str(e), kind="input"))
            raise
        except Exception as e:
            emit(Failed(run_id=rid, error=f"{type(e).__name__}: {e}", kind="internal"))
            raise
        emit(Finished(run_id=rid, result=result))
        return result

    # -------------------------------------------------------------------------------------------
    def _run(self, pair: Pair, init, rid: str, cancel, emit) -> RegistrationResult:
        cfg = self.config
        timings: dict[str, float] = {}
        t_start = time.perf_counter()

        def check():
            if cancel is not None and cancel.is_set():
                raise Cancelled(getattr(cancel, "reason", None) or "cancelled")

        def lap(name: str, t0: float) -> float:
            t1 = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + (t1 - t0)
            return t1

        emit(PairLoaded(run_id=rid, name=pair.name, src_xyz=pair.src.xyz, src_rgb=pair.src.colors_or_grey(),
                             tgt_xyz=pair.tgt.xyz, tgt_rgb=pair.tgt.colors_or_grey(), T_gt=pair.T_gt))
        if cfg.coarse == "none":
            if init is None:
                raise ConfigError("coarse 'none' needs a start pose (init)")
            T = np.asarray(init, dtype=np.float64)
            result = RegistrationResult(T, T, True, "coarse stage skipped; start pose given", 0, 0.0, "init")
            self._fine(pair, result, None, rid, cancel, timings, emit)
            timings["total"] = time.perf_counter() - t_start
            self._startup_timing(timings)
            result.timings = timings
            return self._with_metrics(result, pair)

        # 1. superpoints and their Gaussians (eq. 4)
        t = time.perf_counter()
        sides: dict[str, SuperpointCloud] = {}
        for side, cloud in (("src", pair.src), ("tgt", pair.tgt)):
            sc = build_superpoints(cloud, cfg.preprocess, cfg.superpoints)
            sides[side] = sc
            g = sc.gaussians
            emit(SuperpointGaussians(run_id=rid, side=side, means=g.means, covariances=g.covariances,
                                          rgb=g.rgb, opacity=g.opacity))
            check()
        t = lap("superpoints", t)
        src, tgt = sides["src"], sides["tgt"]

        # 2. superpoint matching, then point matching inside matched patches
        # 3. robust hypothesis (LGR | RANSAC), ranked by the overlap it creates
        e = cfg.estimator
        verify = OverlapVerifier(src.xyz, tgt.xyz, cell=e.verify_cell) if e.verify_cell > 0 else None
        m, est, patches, t = self._match(self.matcher, src, tgt, verify, lap, t)
        ok, reason = self._success(est, patches)
        used = cfg.matcher
        if not ok and self.fallback is not None:  # the learned evidence is too thin: the training-free matcher tries
            check()
            m2, est2, patches2, t = self._match(self.fallback, src, tgt, verify, lap, t)
            ok2, reason2 = self._success(est2, patches2)
            if ok2:
                m, est, patches, used = m2, est2, patches2, "fpfh"
                ok, reason = ok2, f"{reason2} (training-free matcher; the learned one: {reason})"
        self._emit_matches(emit, rid, pair, src, tgt, m)
        emit(CoarsePose(run_id=rid, T=est.T, method=est.method, n_inliers=est.n_inliers,
                             inlier_ratio=est.inlier_ratio))
        check()

        # 4. Gaussian superpoint registration (eq. 6-9)
        details: dict[str, Any] = {"matcher": used, "n_superpoints": [len(src.superpoints), len(tgt.superpoints)],
                                   "n_superpoint_matches": len(m.sp_src), "n_point_matches": len(m),
                                   "n_hypotheses": est.n_hypotheses, "overlap_score": est.overlap,
                                   "inlier_patches": patches}
        T_coarse = est.T
        if cfg.gaussian_registration.enabled and est.n_inliers >= 3:
            T_coarse, kept = self._gaussian_registration(src, tgt, est, details)
            emit(CoarsePose(run_id=rid, T=T_coarse, method="gaussian", n_inliers=est.n_inliers,
                                 inlier_ratio=est.inlier_ratio, kept=kept))
            t = lap("gaussian_registration", t)

        result = RegistrationResult(T_coarse, T_coarse, ok, reason, est.n_inliers, est.inlier_ratio,
                                    est.method, timings, [], {}, details)
        if cfg.fine.enabled and ok:  # 5. fine refinement (eq. 10-17) from a trusted coarse pose only
            self._fine(pair, result, (src.gaussians, tgt.gaussians), rid, cancel, timings, emit)
        timings["total"] = time.perf_counter() - t_start
        self._startup_timing(timings)
        self._with_metrics(result, pair)
        if pair.T_gt is not None:  # after the timings: metrics are not the pipeline's work
            result.metrics.update(self._match_metrics(pair, src, tgt, m))
        return result

    def _match(self, matcher, src: SuperpointCloud, tgt: SuperpointCloud, verify, lap, t: float):
        """One matcher's correspondences and the estimator's pose on them: (matches, estimate, inlier
        patch pairs, lap time)."""
        m = matcher(src, tgt)
        t = lap("matching", t)
        est = self._estimate(m, verify)
        t = lap("estimator", t)
        return m, est, _inlier_patches(m.group, est.inliers), t

    def _startup_timing(self, timings: dict[str, float]) -> None:
        """``timings["startup"]``: the one-time set-up (imports, weights, kernel loads) this pipeline did
        before its first run, outside ``total``; 0 on later runs."""
        with self._startup_lock:  # exactly one run reports it, also when runs start together
            timings["startup"], self._startup = self._startup, 0.0

    def _emit_matches(self, emit, rid: str, pair: Pair, src: SuperpointCloud, tgt: SuperpointCloud, m) -> None:
        """Correspondences (superpoint, point) and the descriptor-similarity Attention event. With
        ground truth, inlier masks for the viewers; nothing in the pipeline reads them."""
        gt = pair.T_gt
        sp_inl = pt_inl = None
        if gt is not None:
            sp_inl = _residual(gt, src.superpoints[m.sp_src], tgt.superpoints[m.sp_tgt]) < self.config.superpoints.voxel
            pt_inl = _residual(gt, m.src_xyz, m.tgt_xyz) < metrics.IR_THRESHOLD
        emit(Correspondences(run_id=rid, kind="superpoint", src_idx=m.sp_src, tgt_idx=m.sp_tgt,
                                  scores=m.sp_scores, src_xyz=src.superpoints[m.sp_src],
                                  tgt_xyz=tgt.superpoints[m.sp_tgt], inlier_mask=sp_inl))
        emit(Attention(run_id=rid, layer=0, kind="match" if m.attention else "descriptor", side="src",
                            query_idx=np.arange(len(m.sim_topk_idx)), key_idx=m.sim_topk_idx, weights=m.sim_topk))
        for layer, kind, side, key_idx, weights in m.attention:  # the learned network's self/cross layers
            emit(Attention(run_id=rid, layer=layer, kind=kind, side=side, query_idx=np.arange(len(key_idx)),
                                key_idx=key_idx, weights=weights))
        emit(Correspondences(run_id=rid, kind="point", src_idx=m.src_idx, tgt_idx=m.tgt_idx, scores=m.scores,
                                  src_xyz=m.src_xyz, tgt_xyz=m.tgt_xyz, inlier_mask=pt_inl))

    def _gaussian_registration(self, src: SuperpointCloud, tgt: SuperpointCloud, est: Estimate,
                               details: dict[str, Any]) -> tuple[np.ndarray, bool]:
        """Eq. 6-9 from the estimator's pose; the refined pose is kept when it lays the source on the
        target's surface at least as tightly and its colors agree about as well (:class:`SurfaceResidual`,
        a precision-sensitive judge: the hypothesis ranking's overlap score saturates for any good pose).
        Returns (pose, kept)."""
        cfg = self.config
        gr = cfg.gaussian_registration
        g = gaussian_registration(src.gaussians, tgt.gaussians, est.T, voxel=cfg.superpoints.voxel,
                                  lambda_d=gr.lambda_d, gamma=gr.gamma, distance_scale=gr.distance_scale,
                                  weighting=gr.weighting, candidates=gr.candidates,
                                  max_iterations=gr.max_iterations, tolerance=gr.tolerance,
                                  max_correction_deg=gr.max_correction_deg)
        judge = SurfaceResidual(src.xyz, src.rgb, tgt.xyz, tgt.rgb, tau=gr.judge_tau * cfg.preprocess.voxel)
        (r_seed, r_g), (c_seed, c_g) = judge(np.stack([est.T, g.T]))
        kept = bool(g.rejected is None and r_g <= r_seed and c_g <= c_seed * (1 + gr.judge_color_tolerance))
        details["gaussian_registration"] = {"iterations": g.iterations, "converged": g.converged,
                                            "residual_seed": float(r_seed), "residual": float(r_g),
                                            "color_residual_seed": float(c_seed), "color_residual": float(c_g),
                                            "kept": kept, "rejected": g.rejected}
        return (g.T if kept else est.T), kept

    def _fine(self, pair: Pair, result: RegistrationResult, superpoints, rid: str, cancel, timings, emit) -> None:
        """Run the fine stage from ``result.transform``, emitting one RefineStep per iteration."""
        from gegs.registration.fine import refine

        fc = dataclasses.replace(self.config.fine, device=self.config.device)
        t0 = time.perf_counter()

        def on_step(it: FineIteration, images):
            emit(RefineStep(run_id=rid, iteration=it.iteration, T=np.asarray(it.T), loss_photo=it.loss_photo,
                                 loss_geo=it.loss_geo, loss_total=it.loss_total, renders=images, level=it.level,
                                 voxel=it.voxel, photometric=bool(it.n_pix)))

        def on_views(v) -> None:
            emit(RenderViews(run_id=rid, names=tuple(f"view{k}" for k in range(len(v.viewmats))),
                                  viewmats=np.asarray(v.viewmats), Ks=np.asarray(v.Ks), width=int(v.width),
                                  height=int(v.height)))

        fr = refine(pair.src.xyz, pair.src.colors_or_grey(), pair.tgt.xyz, pair.tgt.colors_or_grey(),
                    result.transform, fc, superpoints=superpoints, on_step=on_step,
                    should_stop=(lambda: cancel.is_set()) if cancel is not None else None, on_views=on_views)
        if cancel is not None and cancel.is_set():
            raise Cancelled(getattr(cancel, "reason", None) or "cancelled")
        result.transform = fr.T
        result.iterations = fr.iterations
        result.details["fine"] = {"converged": fr.converged, "reason": fr.reason, "loss_start": fr.loss_start,
                                  "loss_final": fr.loss_final, "n_iterations": len(fr.iterations),
                                  "photometric": fr.photometric, "degeneracy": fr.degeneracy}
        if fc.polish == "colored_icp" and pair.src.rgb is not None and pair.tgt.rgb is not None:
            from gegs.registration.polish import colored_icp_polish

            po = colored_icp_polish(pair.src.xyz, pair.src.rgb, pair.tgt.xyz, pair.tgt.rgb, fr.T, voxel=fc.polish_voxel,
                                    iterations=fc.polish_iterations, geo_tolerance=fc.polish_geo_tolerance,
                                    color_tolerance=fc.polish_color_tolerance)
            result.transform = po.T
            result.details["fine"]["polish"] = {k: v for k, v in asdict(po).items() if k not in ("T", "T_candidate")}
        timings["fine"] = time.perf_counter() - t0

    def _estimate(self, m, verify) -> Estimate:
        e = self.config.estimator
        method = self.config.coarse
        if method == "ransac":
            return ransac(m.src_xyz, m.tgt_xyz, m.scores, tau=e.inlier_threshold, iterations=e.ransac_iterations,
                          rounds=e.refine_iterations, seed=e.seed, verify=verify,
                          agreement_weight=e.agreement_weight)
        return lgr(m.src_xyz, m.tgt_xyz, m.scores, m.group, tau=e.inlier_threshold, rounds=e.refine_iterations,
                   seeds=e.compatibility_seeds, verify=verify, agreement_weight=e.agreement_weight)

    def _success(self, est: Estimate, patches: int) -> tuple[bool, str]:
        """Whether the coarse pose can be trusted, read from the match evidence alone (no ground truth);
        the thresholds' calibration: ``benchmarks/success_gate.py``."""
        e = self.config.estimator
        if est.n_inliers < e.min_inliers:
            return False, (f"too few inliers: {est.n_inliers} correspondences agree with the best pose "
                           f"(need {e.min_inliers}); the clouds may not overlap")
        if est.inlier_ratio < e.min_inlier_ratio:
            return False, (f"too few inliers: {est.inlier_ratio:.1%} of correspondences agree with the best "
                           f"pose (need {e.min_inlier_ratio:.0%}); the clouds may not overlap")
        if patches < e.min_inlier_patches:
            return False, (f"inliers from too few places: the {est.n_inliers} inlier correspondences lie in "
                           f"{patches} superpoint patch pairs (need {e.min_inlier_patches}); the clouds may "
                           f"not overlap")
        if est.overlap is not None and est.overlap < e.min_overlap:
            return False, (f"too little overlap: the best pose puts {est.overlap:.0%} of the source on the "
                           f"target's surface (need {e.min_overlap:.0%}); the clouds may not overlap")
        return True, (f"{est.n_inliers} inlier correspondences ({est.inlier_ratio:.1%}) in {patches} patch pairs"
                      + (f", {est.overlap:.0%} of the source on the target" if est.overlap is not None else ""))

    @staticmethod
    def _match_metrics(pair: Pair, src: SuperpointCloud, tgt: SuperpointCloud, m) -> dict[str, float]:
        """With ground truth: IR (eq. 25) of the point correspondences and PIR (eq. 29) of the superpoint
        matches, on the method's own correspondences (computed after the fact; nothing reads them)."""
        pa, pb = src.partition, tgt.partition
        patches = ([row[k] for row, k in zip(pa.patches, pa.mask)], [row[k] for row, k in zip(pb.patches, pb.mask)])
        return {"inlier_ratio": metrics.inlier_ratio(m.src_xyz, m.tgt_xyz, pair.T_gt),
                "patch_inlier_ratio": metrics.patch_inlier_ratio(src.xyz, tgt.xyz, *patches,
                                                                 np.stack([m.sp_src, m.sp_tgt], 1), pair.T_gt),
                "n_correspondences": int(len(m.src_xyz)), "n_superpoint_matches": int(len(m.sp_src))}

    @staticmethod
    def _with_metrics(result: RegistrationResult, pair: Pair) -> RegistrationResult:
        if pair.T_gt is not None:
            result.metrics = metrics.evaluate_pose(result.transform, pair.T_gt, pair.src.xyz, pair.tgt.xyz).to_dict()
            result.metrics["coarse"] = metrics.evaluate_pose(result.coarse_transform, pair.T_gt).to_dict()
        return result


def register(pair: Pair, config: RegistrationConfig | None = None, observers=(), **kw) -> RegistrationResult:
    """One-shot convenience: ``Pipeline(config, observers).run(pair, **kw)``."""
    return Pipeline(config, observers).run(pair, **kw)


class _Both:
    """The pipeline's observers, then a run's own."""

    def __init__(self, *dispatchers: Dispatcher) -> None:
        self.dispatchers = dispatchers

    def __call__(self, event) -> None:
        for d in self.dispatchers:
            d(event)


def _inlier_patches(group: np.ndarray, inliers: np.ndarray) -> int:
    """How many superpoint matches (patch pairs) the inlier correspondences come from. Matches inside
    one patch pair agree with *some* pose almost always; agreement across many patches is evidence."""
    g = np.asarray(group)[np.asarray(inliers, dtype=bool)]
    return int(len(np.unique(g[g >= 0])))


def _residual(T, P, Q):
    T = np.asarray(T, dtype=np.float64)
    return np.linalg.norm(apply(T, np.asarray(P, dtype=np.float64)) - Q, axis=1)
